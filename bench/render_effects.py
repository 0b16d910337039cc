"""What photo-like renders cost (not a test): time per pair of a render job with the plain
black background against photo backgrounds (Debian's photos) and every camera effect, against
a ground plane under every object (a Debian photo texture with its contact shadow), against
clutter in every pair (1-3 Debian-textured pieces), and the time of the effects alone per
640 x 480 view.

    .venv/bin/python bench/render_effects.py --meshes ../shared/meshes/ycb --objects 4 --pairs 3
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from render import subset  # noqa: E402

from synth.effects import CameraEffects  # noqa: E402
from synth.pipeline import normalise_render_conf, run_render  # noqa: E402

#: the photo-like settings measured: Debian photo backgrounds and every effect at these rates
PHOTO_LIKE = {
    "background": {"kind": "images", "image_dir": "debian"},
    "effects": {
        "exposure": {"prob": 0.5}, "white_balance": {"prob": 0.5}, "vignetting": {"prob": 0.5},
        "defocus": {"prob": 0.3}, "motion_blur": {"prob": 0.15}, "noise": {"prob": 0.7},
        "jpeg": {"prob": 0.5},
    },
}  # fmt: skip

#: a ground under every pair whose cameras look down on it
GROUND = {"ground": {"prob": 1.0, "texture": {"kind": "images", "image_dir": "debian"}}}

#: clutter in every pair
CLUTTER = {"clutter": {"prob": 1.0, "texture": {"kind": "images", "image_dir": "debian"}}}


def seconds_per_pair(meshes: Path, conf: dict, out: Path) -> float:
    start = time.perf_counter()
    summary = run_render(meshes, out, normalise_render_conf(conf), progress=False)
    return (time.perf_counter() - start) / max(1, summary.rendered)


def effects_ms(views: int = 50, seed: int = 0) -> dict[str, float]:
    """Median ms per 640 x 480 view of each effect alone and of all of them."""
    rng = np.random.default_rng(seed)
    image = (rng.uniform(0, 255, (480, 640, 3))).astype(np.uint8)
    out = {}
    for name in [*CameraEffects.default_conf, "all"]:
        names = list(CameraEffects.default_conf) if name == "all" else [name]
        fx = CameraEffects({n: {"prob": 1.0} for n in names})
        times = []
        for _ in range(views):
            t = time.perf_counter()
            fx.apply(rng, image)
            times.append(time.perf_counter() - t)
        out[name] = 1e3 * float(np.median(times))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--meshes", required=True)
    ap.add_argument("--objects", type=int, default=4)
    ap.add_argument("--pairs", type=int, default=3, help="pairs per object")
    args = ap.parse_args()
    for name, ms in effects_ms().items():
        print(f"effect {name}: {ms:.1f} ms per 640x480 view")
    with tempfile.TemporaryDirectory() as tmp:
        meshes = subset(Path(args.meshes), args.objects, Path(tmp) / "meshes")
        base = {"pairs_per_mesh": args.pairs, "camera": {"baseline": "easy"}}
        plain = seconds_per_pair(meshes, base, Path(tmp) / "plain")
        photo = seconds_per_pair(meshes, {**base, **PHOTO_LIKE}, Path(tmp) / "photo")
        ground = seconds_per_pair(meshes, {**base, **GROUND}, Path(tmp) / "ground")
        clutter = seconds_per_pair(meshes, {**base, **CLUTTER}, Path(tmp) / "clutter")
    print(f"render job, black background: {plain:.2f} s per pair")
    print(
        f"render job, photo backgrounds + effects: {photo:.2f} s per pair "
        f"({100 * (photo / plain - 1):+.0f} %)"
    )
    print(f"render job, a ground under the object: {ground:.2f} s per pair "
          f"({100 * (ground / plain - 1):+.0f} %)")  # fmt: skip
    print(f"render job, clutter beside and in front: {clutter:.2f} s per pair "
          f"({100 * (clutter / plain - 1):+.0f} %)")  # fmt: skip


if __name__ == "__main__":
    main()
