"""Peak memory of `adapt match` on a photo-sized pair (not a test).

Writes a synthetic 4000 x 3000 photo and a 640 x 480 view of it (a smaller, shifted crop), runs
`adapt match` on them in a subprocess and reports its peak resident memory (the child's
``ru_maxrss``), once with the default ``--resize`` and optionally at full size for comparison.

    .venv/bin/python bench/match_memory.py                 # default --resize (800)
    .venv/bin/python bench/match_memory.py --resize 800 1024 0  # and others; full size needs >22 GB
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def synthetic_pair(folder: Path, size: tuple[int, int] = (4000, 3000)) -> tuple[Path, Path]:
    """A textured ``size`` (W, H) photo and a 640 x 480 view of its centre (downscaled 2x)."""
    w, h = size
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 256, (h // 40, w // 40, 3), dtype=np.uint8)
    photo = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(400):  # corners and edges for the detector
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.rectangle(photo, (x, y), (x + int(rng.integers(20, 200)), y + 80), colour, -1)
    crop = photo[h // 2 - 480 : h // 2 + 480, w // 2 - 640 : w // 2 + 640]
    view = cv2.resize(crop, (640, 480), interpolation=cv2.INTER_AREA)
    a, b = folder / "photo_4000x3000.png", folder / "view_640x480.png"
    cv2.imwrite(str(a), photo)
    cv2.imwrite(str(b), view)
    return a, b


def peak_rss_mb(cmd: list[str]) -> tuple[float, float, str]:
    """Run ``cmd``; return its peak RSS (MB), its wall time (s) and its last output line."""
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "2")}
    t = time.perf_counter()
    # A fresh interpreter per run: RUSAGE_CHILDREN is the maximum over all waited-for children.
    probe = (
        "import resource, subprocess, sys; r = subprocess.run(sys.argv[1:], capture_output=True,"
        " text=True); print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss);"
        " print((r.stdout + r.stderr).strip().splitlines()[-1] if (r.stdout + r.stderr).strip()"
        " else ''); sys.exit(r.returncode)"
    )
    res = subprocess.run([sys.executable, "-c", probe, *cmd], capture_output=True, text=True,
                         env=env)  # fmt: skip
    wall = time.perf_counter() - t
    lines = res.stdout.strip().splitlines()
    if res.returncode != 0 or len(lines) < 1:
        return float("nan"), wall, (res.stdout + res.stderr).strip()[-300:]
    return int(lines[0]) / 1024.0, wall, lines[1] if len(lines) > 1 else ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", default=str(REPO / "checkpoints" / "base" / "omniglue"))
    ap.add_argument("--resize", type=int, nargs="+", default=[800])
    args = ap.parse_args()
    adapt = str(Path(sys.executable).with_name("adapt"))
    with tempfile.TemporaryDirectory() as tmp:
        a, b = synthetic_pair(Path(tmp))
        for long_side in args.resize:
            out = Path(tmp) / f"matches_{long_side}.png"
            cmd = [adapt, "match", str(a), str(b), "--ckpt", args.ckpt, "--out", str(out),
                   "--device", "cpu", "--resize", str(long_side)]  # fmt: skip
            mb, wall, last = peak_rss_mb(cmd)
            print(f"--resize {long_side}: peak RSS {mb:.0f} MB, {wall:.1f} s ({last})")


if __name__ == "__main__":
    main()
