"""Do two runs render the same views the same way? (not a test: a check of this machine)

Renders ``--views`` views of the procedural demo shapes under random lighting in each of
``--runs`` fresh Python processes (same meshes, cameras and lights) and counts the views whose
RGB or depth was not bit-identical across the runs. Fresh processes matter: state that differs
between runs (object ids, memory layout) is what once made renders differ.

Measured on this machine (Mesa 22.3.6 llvmpipe, 2026-12-20): before `synth.render` fixed the
order of the lights (pyrender iterates them in an order of object ids, and the shader's float
sum rounded differently in a few pixels), a view rendered again changed one pixel by one grey
level in about 1 of 80 views, under llvmpipe and softpipe alike (also with ``LP_NUM_THREADS=0``);
depth never changed. A fresh render cache could so differ from another, and two fresh clones'
``make demo`` ended at different validation scores. Choose the driver with the environment:

    .venv/bin/python bench/render_determinism.py --views 120 --runs 3
    GALLIUM_DRIVER=softpipe .venv/bin/python bench/render_determinism.py
    .venv/bin/python bench/render_determinism.py --platform egl     # a GPU machine
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys

import numpy as np

from synth.cameras import CameraSampler
from synth.procedural import KINDS, demo_mesh
from synth.render import LightingSampler, Renderer


def _digest(a: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(a).tobytes()).hexdigest()


def view_digests(views: int, platform: str, width: int, height: int, seed: int = 0) -> list:
    """``[rgb sha1, depth sha1, number of lights]`` of each of ``views`` seeded views."""
    rng = np.random.default_rng(seed)
    cameras = CameraSampler({"width": width, "height": height})
    lights = LightingSampler()
    rows = []
    with Renderer(width, height, platform=platform) as renderer:
        for v in range(views):
            kind = KINDS[v % len(KINDS)]
            mesh = demo_mesh(kind, rng)
            cam = cameras.sample(rng).cam0
            lighting = lights.sample(rng, cam)
            out = renderer.render(mesh, f"{kind}-{v}", cam, lighting)
            rows.append([_digest(out.rgb), _digest(out.depth), len(lighting.lights)])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--views", type=int, default=120)
    ap.add_argument("--runs", type=int, default=3, help="fresh processes that render every view")
    ap.add_argument("--platform", default="osmesa", help="osmesa (default) | egl")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--one-run", action="store_true", help=argparse.SUPPRESS)  # a child process
    args = ap.parse_args()
    if args.one_run:
        print(json.dumps(view_digests(args.views, args.platform, args.width, args.height)))
        return
    if args.views < 1 or args.runs < 2:
        ap.error("need --views >= 1 and --runs >= 2")
    child = [sys.executable, __file__, "--one-run", "--views", str(args.views)]
    child += ["--platform", args.platform, "--width", str(args.width), "--height", str(args.height)]
    runs = []
    for _ in range(args.runs):
        done = subprocess.run(child, capture_output=True, text=True, check=True)
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    rgb_off = [v for v in range(args.views) if len({r[v][0] for r in runs}) > 1]
    depth_off = [v for v in range(args.views) if len({r[v][1] for r in runs}) > 1]
    several = sum(1 for row in runs[0] if row[2] > 1)
    env = {k: os.environ.get(k) for k in ("GALLIUM_DRIVER", "LP_NUM_THREADS")}
    print(f"platform {args.platform}, {env}: {args.views} views ({several} with 2+ lights)")
    print(f"rendered in {args.runs} processes: RGB differed in {len(rgb_off)} views {rgb_off[:10]}")
    print(f"depth differed in {len(depth_off)} views {depth_off[:10]}")


if __name__ == "__main__":
    main()
