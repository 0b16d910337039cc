"""Time per rendered view of the pyrender renderer (not a test: a timing on a shared CPU).

Renders a procedural textured icosphere from random viewpoints under random lighting with one
:class:`synth.render.Renderer`; the first render (mesh upload, shader compilation) is excluded.
Was a unit test (``tests/test_render.py::test_render_time_per_view``, limit 1 s per view); about
40 ms per 640x480 view on an idle core.

    .venv/bin/python bench/render_time.py --width 640 --height 480 --views 20
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from synth.cameras import CameraSampler
from synth.procedural import textured_icosphere
from synth.render import LightingSampler, Renderer


def seconds_per_view(width: int, height: int, views: int, seed: int = 0) -> list[float]:
    """Wall-clock seconds of each of ``views`` colour+depth renders of a ``width`` x ``height``
    view, after one warm-up render of the same mesh."""
    rng = np.random.default_rng(seed)
    mesh = textured_icosphere(rng)
    sampler = CameraSampler({"width": width, "height": height})
    lights = LightingSampler()
    times = []
    with Renderer(width, height) as renderer:
        renderer.render(mesh, "sphere", sampler.sample(rng).cam0)  # upload and shader compilation
        for _ in range(views):
            cam = sampler.sample(rng).cam0
            start = time.perf_counter()
            renderer.render(mesh, "sphere", cam, lights.sample(rng, cam))
            times.append(time.perf_counter() - start)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--views", type=int, default=20, help="timed views (after one warm-up)")
    args = ap.parse_args()
    times = np.asarray(seconds_per_view(args.width, args.height, args.views)) * 1e3
    print(
        f"render {args.width}x{args.height}: median {np.median(times):.1f} ms per view "
        f"(min {times.min():.1f}, max {times.max():.1f}; {len(times)} views)"
    )


if __name__ == "__main__":
    main()
