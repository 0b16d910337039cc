"""How `adapt` answers unusual inputs (not a test: a battery of 300 cases that grades answers).

Each case gives the command line (or `adapt.load(...).match`, `adapt.api.as_rgb`) a wrong,
missing, empty, corrupt or odd path, mesh, image, COLMAP text model, checkpoint or card, run
folder or lock, `key=value` override, number or option, in a fresh temporary folder, hashes every
input file before and after, and grades the outcome: ok (a one-line `adapt CMD: error: ...`,
exit 2 or 1, naming what was given; or a correct success), traceback (one without --debug, or an
exit code other than 0/1/2), hang (no answer in 120 s), lost_file (an input changed or deleted),
wrong_result (success where an error was due, or a result that contradicts the input), unclear
(the message does not name the given path, key or value, or is an internal "This is a bug").
The issue's goal: 0 wrong results, 0 lost files, at most 5 unclear, 0 tracebacks, no hangs.

Cases run one at a time with one thread; most fail in argument or config checks (seconds, mostly
Python start-up), none renders, matches or trains more than a few tiny pairs. Small assets are
built once (2 demo meshes, a 4-pair render with COLMAP models, a 2-step fine-tune). About 15 min
on a loaded 2-core CPU:

    .venv/bin/python bench/bad_inputs_battery.py --out /tmp/battery.json
    .venv/bin/python bench/bad_inputs_battery.py --only photos --case 'photos-cameras-*' --keep
    .venv/bin/python bench/bad_inputs_battery.py --list
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 120
OUTCOMES = ("ok", "traceback", "hang", "lost_file", "wrong_result", "unclear")
#: most non-ok outcomes of each kind the issue's goal allows
GOAL = {"wrong_result": 0, "lost_file": 0, "unclear": 5, "traceback": 0, "hang": 0}
CATEGORIES = {
    "paths": "paths/outputs",
    "config": "config overrides",
    "meshes": "mesh files",
    "images": "images",
    "photos": "photos/COLMAP text models",
    "checkpoints": "checkpoints/cards",
    "resume": "resume/locks",
    "numbers": "numbers/ranges",
    "choices": "option choices",
    "api": "API forms",
}
#: setup files every command may rewrite (the run lock's holder record)
ALWAYS_MUTABLE = ("*.run.lock",)

#: A render of 1 small pair per object (~0.3 s per pair on a CPU).
TINY_RENDER = ["--quiet", "--pairs-per-mesh", "1", "render.camera.width=64",
               "render.camera.height=48", "render.min_correspondences=50"]  # fmt: skip
#: An evaluation of 1 small pair per object and subset.
TINY_EVAL = ["--quiet", "eval.pairs_per_object=1", "render.camera.width=64",
             "render.camera.height=48", "render.min_correspondences=50"]  # fmt: skip
#: A pretraining evaluation of 1 homography pair.
TINY_PRETRAIN_EVAL = ["data.test_images=1", "data.val_images=1", "data.test_pairs_per_image=1",
                      "data.val_pairs_per_image=1", "data.pairs_per_image=1"]  # fmt: skip
#: A fine-tune of seconds: 1 training + 1 validation object, 2 steps (tests/conftest.py).
TINY_FINETUNE = [
    "--quiet", "data.instances=1", "data.val_instances=1", "data.pairs.easy=1",
    "data.pairs.hard=1", "data.val_pairs.easy=1", "data.val_pairs.hard=0",
    "render.camera.width=192", "render.camera.height=144", "render.min_correspondences=300",
    "features.extractor.max_keypoints=96", "data.train_keypoints=64", "train.steps=2",
    "train.batch_size=2", "train.val_every=2", "train.num_workers=0",
]  # fmt: skip


# ----------------------------------------------------------------------------- cases
@dataclass
class Run:
    """What one case did: exit code, output, whether it timed out, the input files it changed
    (relative paths) and its folder."""

    rc: int | None
    stdout: str = ""
    stderr: str = ""
    timed_out: bool = False
    changed: list[str] = field(default_factory=list)
    folder: Path = Path(".")
    seconds: float = 0.0

    def result(self) -> dict[str, Any]:
        """The ``RESULT {json}`` line an API case printed (empty if none)."""
        for line in reversed(self.stdout.splitlines()):
            if line.startswith("RESULT "):
                return json.loads(line[len("RESULT ") :])
        return {}


#: A check of a result: None when it is right, else why it is wrong.
Check = Callable[[Run], "str | None"]


@dataclass
class Case:
    """One unusual input.

    ``argv`` (after ``adapt``, paths relative to the case folder) or ``api`` (Python run there
    after :data:`API_PRELUDE`); ``setup`` builds the inputs (it may return a cleanup callable);
    ``expect``: error | success | either; ``names``: what an error message must contain (a
    tuple entry: any one of its strings); ``check``: a per-case check of a success;
    ``mutable``: globs of setup files the command may change; ``anywhere``: ``names`` may be
    in any output line (a warning above the error); ``refusal``: a check of an error message
    (a reason makes it unclear).
    """

    name: str
    category: str
    argv: list[str] | None = None
    api: str | None = None
    setup: Callable[[Path, Assets], Any] | None = None
    expect: str = "error"
    names: tuple = ()
    check: Check | None = None
    mutable: tuple[str, ...] = ()
    anywhere: bool = False
    refusal: Check | None = None

    def command(self) -> str:
        if self.argv is not None:
            return "adapt " + " ".join(_quote(a) for a in self.argv)
        return "python: " + " ".join((self.api or "").split())


def _quote(arg: str) -> str:
    return arg if arg and all(c.isalnum() or c in "-_=./:,+[]{}" for c in arg) else repr(arg)


def message(run: Run) -> str:
    """The line a failed command ends with: its last ``: error:`` line on stderr, else the last
    line of stderr, else of stdout."""
    err = [ln.strip() for ln in run.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in err if ": error:" in ln]
    if errors:
        return errors[-1]
    if err:
        return err[-1]
    out = [ln.strip() for ln in run.stdout.splitlines() if ln.strip()]
    return out[-1] if out else ""


def classify(case: Case, run: Run) -> tuple[str, str]:
    """``(outcome, why)`` of ``run`` (see the module docstring)."""
    if run.timed_out:
        return "hang", f"no answer within {TIMEOUT_S} s"
    if run.changed:
        return "lost_file", "input changed or deleted: " + ", ".join(run.changed[:4])
    debug = "--debug" in (case.argv or [])
    if "Traceback (most recent call last)" in run.stderr and not debug:
        return "traceback", "a Python traceback on stderr"
    if run.rc not in (0, 1, 2):
        return "traceback", f"exit code {run.rc}"
    if run.rc == 0:
        if case.expect == "error":
            return "wrong_result", "succeeded (exit 0) where an error was due"
        why = _checked(case.check, run)
        return ("wrong_result", why) if why else ("ok", "succeeded")
    msg = message(run)
    if case.expect == "success":
        return "wrong_result", f"failed (exit {run.rc}) on a valid input"
    if "This is a bug" in msg or ": error: unexpected " in msg:
        return "unclear", "an internal error, not a message about the input"
    if not debug and ": error:" not in msg:
        return "unclear", "no one-line 'CMD: error: ...' message"
    missing = []
    said = run.stdout + run.stderr if case.anywhere else msg
    for want in case.names:
        alternatives = (want,) if isinstance(want, str) else tuple(want)
        if not any(w in said for w in alternatives):
            missing.append(" or ".join(repr(w) for w in alternatives))
    if missing:
        return "unclear", "the message does not name " + ", ".join(missing)
    why = _checked(case.refusal, run)
    if why:
        return "unclear", why
    return "ok", f"refused (exit {run.rc})"


def _checked(check: Check | None, run: Run) -> str | None:
    """``check(run)``; a check that cannot read what it looks for (a missing output) fails."""
    if check is None:
        return None
    try:
        return check(run)
    except (OSError, ValueError, KeyError) as e:
        return f"check failed: {e!r}"


# ----------------------------------------------------------------------------- assets
class AssetError(RuntimeError):
    """A shared asset could not be built (a battery or environment problem)."""


class Assets:
    """Small valid inputs built once per battery (lazily, by name) and copied into cases."""

    def __init__(self, root: Path, env: dict[str, str]) -> None:
        self.root, self.env = root, env
        self.built: dict[str, Path] = {}

    def adapt(self, *argv: str) -> None:
        done = subprocess.run(
            [*ADAPT, *argv],
            cwd=self.root,
            env=self.env,
            text=True,
            capture_output=True,
            timeout=600,
            check=False,
        )
        if done.returncode != 0:
            raise AssetError(f"asset: adapt {' '.join(argv)} failed:\n{done.stderr[-2000:]}")

    def get(self, name: str) -> Path:
        if name not in self.built:
            self.built[name] = getattr(self, f"_build_{name}")()
        return self.built[name]

    def _build_meshes(self) -> Path:
        self.adapt("demo-meshes", "--out", "meshes", "--n", "2")  # box/box_000, sphere/sphere_001
        return self.root / "meshes"

    def _build_pairs(self) -> Path:
        self.get("meshes")
        self.adapt(
            "render",
            "--meshes",
            "meshes",
            "--out",
            "pairs",
            "--pairs-per-mesh",
            "2",
            "--baseline",
            "easy",
            "--colmap",
            "--quiet",
            "render.camera.width=96",
            "render.camera.height=72",
            "render.min_correspondences=50",
        )
        return self.root / "pairs"

    def _build_ft(self) -> Path:
        self.get("meshes")
        cache = self.root / "cache"
        self.adapt(
            "finetune",
            "--meshes",
            "meshes",
            "--out",
            "ft",
            *TINY_FINETUNE,
            f"data.cache_dir={cache}",
        )
        self.adapt("export", "ft", "--format", "safetensors", "--out", "ft.safetensors")
        return self.root / "ft"

    def _build_base(self) -> Path:
        dst = self.root / "base"
        dst.mkdir()
        for name in ("card.json", "best.safetensors"):
            shutil.copy2(REPO / "checkpoints" / "base" / "omniglue" / name, dst / name)
        return dst

    def _build_sweep(self) -> Path:
        dst = self.root / "sweep"
        dst.mkdir()
        src = REPO / "docs" / "results" / "ycb_zero_shot_stage3" / "results.json"
        shutil.copy2(src, dst / "results.json")
        return dst


def _copytree(src: Path, dst: Path) -> None:
    """``cp -a``: links and hard links kept."""
    subprocess.run(["cp", "-a", str(src), str(dst)], check=True)


def _copy_ckpt(a: Assets, d: Path, full: bool, name: str) -> None:
    src = a.get("ft")
    if full:
        _copytree(src, d / name)
        return
    (d / name).mkdir(parents=True)
    for f in ("card.json", "best.safetensors"):
        shutil.copy2(src / f, d / name / f)


def _export(a: Assets, d: Path) -> None:
    a.get("ft")
    shutil.copy2(a.root / "ft.safetensors", d / "x.safetensors")


#: Setup steps by name: asset copies into the case folder (and the two test images).
COPIERS: dict[str, Callable[[Assets, Path], None]] = {
    "meshes": lambda a, d: _copytree(a.get("meshes"), d / "meshes"),
    "ckpt": lambda a, d: _copy_ckpt(a, d, False, "ckpt"),
    "run": lambda a, d: _copy_ckpt(a, d, True, "run"),
    "export": _export,
    "base": lambda a, d: _copytree(a.get("base"), d / "base"),
    "photos": lambda a, d: _copy_photos(a, d),
    "photos2": lambda a, d: _copytree(a.get("pairs") / "colmap", d / "photos"),
    "dataset": lambda a, d: _dataset(a, d),
    "sweep": lambda a, d: _copytree(a.get("sweep"), d / "sweep"),
    "images": lambda a, d: pair_images(d),
}


def _copy_photos(a: Assets, d: Path) -> None:
    """One COLMAP text model, ``photos/box/box_000`` (4 views, 96 x 72, 2 Easy pairs)."""
    (d / "photos" / "box").mkdir(parents=True)
    _copytree(a.get("pairs") / "colmap" / "box" / "box_000", d / "photos" / "box" / "box_000")


def _dataset(a: Assets, d: Path) -> None:
    _copytree(a.get("pairs"), d / "ds")
    shutil.rmtree(d / "ds" / "colmap")


def S(*steps: str | Callable[[Path], Any]) -> Callable[[Path, Assets], Any]:
    """A setup of asset copies (names of :data:`COPIERS`) and steps ``f(case_folder)``; the last
    step that returns a callable gives the cleanup."""

    def setup(d: Path, a: Assets) -> Any:
        cleanup = None
        for s in steps:
            r = COPIERS[s](a, d) if isinstance(s, str) else s(d)
            cleanup = r if callable(r) else cleanup
        return cleanup

    return setup


# ----------------------------------------------------------------------------- file helpers
def write(rel: str, data: str | bytes) -> Callable[[Path], None]:
    """A step that writes ``data`` to ``rel`` (folders created)."""

    def step(d: Path) -> None:
        p = d / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.is_symlink() or p.is_file():
            p.unlink()
        elif p.is_dir():
            shutil.rmtree(p)
        p.write_bytes(data.encode() if isinstance(data, str) else data)

    return step


def edit(rel: str, fn: Callable[[str], str]) -> Callable[[Path], None]:
    def step(d: Path) -> None:
        p = d / rel
        p.write_text(fn(p.read_text()))

    return step


def edit_json(rel: str, fn: Callable[[Any], Any]) -> Callable[[Path], None]:
    def step(d: Path) -> None:
        p = d / rel
        p.write_text(json.dumps(fn(json.loads(p.read_text()))))

    return step


def truncate(rel: str, keep: float = 0.5) -> Callable[[Path], None]:
    def step(d: Path) -> None:
        p = d / rel
        data = p.read_bytes()
        p.unlink()  # a copy shares no inode with the asset afterwards
        p.write_bytes(data[: int(len(data) * keep)])

    return step


def remove(rel: str) -> Callable[[Path], None]:
    def step(d: Path) -> None:
        p = d / rel
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()

    return step


def mkdir(rel: str) -> Callable[[Path], None]:
    def step(d: Path) -> None:
        p = d / rel
        if p.is_file() or p.is_symlink():
            p.unlink()
        p.mkdir(parents=True, exist_ok=True)

    return step


def symlink(rel: str, target: str) -> Callable[[Path], None]:
    def step(d: Path) -> None:
        p = d / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.is_symlink() or p.is_file():
            p.unlink()
        p.symlink_to(target)

    return step


def move(src: str, dst: str) -> Callable[[Path], None]:
    def step(d: Path) -> None:
        (d / dst).parent.mkdir(parents=True, exist_ok=True)
        (d / src).rename(d / dst)

    return step


def read_only(rel: str) -> Callable[[Path], Callable[[], None]]:
    def step(d: Path) -> Callable[[], None]:
        p = d / rel
        p.mkdir(parents=True, exist_ok=True)
        p.chmod(0o555)
        return lambda: p.chmod(0o755)

    return step


def texture(h: int, w: int, seed: int = 0) -> Any:
    """A smooth random RGB texture (uint8) that features find keypoints on."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 6 + 2, w // 6 + 2, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def pair_images(d: Path, size: tuple[int, int] = (120, 160)) -> None:
    """``a.png`` and ``b.png``: two overlapping crops of one texture."""
    import cv2

    h, w = size
    big = texture(h + 12, w + 16)
    cv2.imwrite(str(d / "a.png"), big[:h, :w])
    cv2.imwrite(str(d / "b.png"), big[12:, 16:])


def image(rel: str, kind: str, size: tuple[int, int] = (120, 160)) -> Callable[[Path], None]:
    """A step writing an image of ``kind`` (gray, gray16, rgb16, rgba, cmyk, palette, bit,
    float_tiff, bmp, webp, jpg, exif6, gif, bomb, tiny NxM) to ``rel``."""

    def step(d: Path) -> None:
        import cv2
        import numpy as np
        from PIL import Image

        p = d / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        h, w = size
        rgb = texture(h, w)
        pil = Image.fromarray(rgb)
        if kind == "gray":
            cv2.imwrite(str(p), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        elif kind == "gray16":
            cv2.imwrite(str(p), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.uint16) * 257)
        elif kind == "rgb16":
            cv2.imwrite(str(p), rgb.astype(np.uint16) * 257)
        elif kind == "rgba":
            cv2.imwrite(str(p), np.dstack([rgb, np.full((h, w), 128, np.uint8)]))
        elif kind == "cmyk":
            pil.convert("CMYK").save(p, format="JPEG")
        elif kind == "palette":
            pil.convert("P").save(p, format="PNG")
        elif kind == "bit":
            pil.convert("1").save(p, format="PNG")
        elif kind == "float_tiff":
            cv2.imwrite(str(p), rgb.astype(np.float32) / 255.0)
        elif kind in ("bmp", "webp", "jpg"):
            pil.save(p, format={"jpg": "JPEG"}.get(kind, kind.upper()))
        elif kind == "exif6":
            exif = Image.Exif()
            exif[0x0112] = 6  # rotate 90 deg on display
            pil.save(p, format="JPEG", exif=exif)
        elif kind == "gif":
            pil.save(p, format="GIF")
        elif kind == "bomb":
            p.write_bytes(png_bomb(100_000, 100_000))
        elif kind.startswith("tiny"):
            th, tw = (int(x) for x in kind[4:].split("x"))
            cv2.imwrite(str(p), texture(max(th, 1), max(tw, 1))[:th, :tw])
        else:
            raise ValueError(kind)

    return step


def png_bomb(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width x height`` px, with almost no pixel data."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 1024)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def hold_lock(rel: str) -> Callable[[Path], Callable[[], None]]:
    """A step that starts a process holding the run lock of folder ``rel`` (as a running
    command would); the cleanup ends it."""

    def step(d: Path) -> Callable[[], None]:
        folder = d / rel
        folder.mkdir(parents=True, exist_ok=True)
        ready = d / ".holder-ready"
        code = (
            "import fcntl, json, os, sys, time\n"
            "f = open(sys.argv[1], 'a+'); fcntl.flock(f, fcntl.LOCK_EX)\n"
            "f.seek(0); f.truncate(); f.write(json.dumps({'pid': os.getpid(), 'host': 'battery',"
            " 'started': 'now', 'command': 'adapt finetune (battery lock holder)'})); f.flush()\n"
            "open(sys.argv[2], 'w').close(); time.sleep(900)\n"
        )
        holder = subprocess.Popen(
            [sys.executable, "-c", code, str(folder / ".run.lock"), str(ready)],
            start_new_session=True,
        )
        for _ in range(200):
            if ready.exists():
                break
            time.sleep(0.05)

        def stop() -> None:
            holder.kill()
            holder.wait()

        return stop

    return step


# ----------------------------------------------------------------------------- checks
def exists(*rels: str) -> Check:
    def check(run: Run) -> str | None:
        missing = [r for r in rels if not (run.folder / r).exists()]
        return f"no {', '.join(missing)} after a success" if missing else None

    return check


def says(*texts: str) -> Check:
    def check(run: Run) -> str | None:
        both = run.stdout + run.stderr
        missing = [t for t in texts if t not in both]
        return f"the output does not say {', '.join(map(repr, missing))}" if missing else None

    return check


def all_of(*checks: Check) -> Check:
    def check(run: Run) -> str | None:
        for c in checks:
            why = c(run)
            if why:
                return why
        return None

    return check


def result_is(**want: Any) -> Check:
    """An API case's RESULT holds these values."""

    def check(run: Run) -> str | None:
        got = run.result()
        wrong = {k: got.get(k) for k, v in want.items() if got.get(k) != v}
        return f"result {wrong} (expected {want})" if wrong else None

    return check


def rendered_width(out: str, width: int) -> Check:
    def check(run: Run) -> str | None:
        info = json.loads((run.folder / out / "dataset.json").read_text())
        got = info["render"]["camera"]["width"]
        return None if got == width else f"rendered at width {got}, not {width}"

    return check


def skipped(mesh_id: str, file: str) -> Check:
    """The object was skipped and listed, naming its file, and the other one rendered."""
    return all_of(
        says("skipped objects", mesh_id, file, "1 rendered"), exists("pairs/dataset.json")
    )


RENDERED = all_of(exists("pairs/dataset.json"), says("rendered"))
MATCHED = all_of(exists("m.png"), says("matches"))


# ----------------------------------------------------------------------------- the catalog
CASES: list[Case] = []


def case(name: str, category: str, argv: Sequence[str] | None = None, **kw: Any) -> None:
    CASES.append(Case(name, category, list(argv) if argv is not None else None, **kw))


def R(*extra: str, meshes: str = "meshes", out: str = "pairs") -> list[str]:
    return ["render", "--meshes", meshes, "--out", out, *TINY_RENDER, *extra]


def E(*extra: str, ckpt: str = "sift+mnn", out: str = "ev") -> list[str]:
    return [
        "eval",
        "--meshes",
        "meshes",
        "--ckpt",
        ckpt,
        "--out",
        out,
        *TINY_EVAL,
        "data.cache_dir=cache",
        *extra,
    ]


def F(*extra: str, out: str = "run") -> list[str]:
    return [
        "finetune",
        "--meshes",
        "meshes",
        "--out",
        out,
        *TINY_FINETUNE,
        "data.cache_dir=cache",
        *extra,
    ]


def M(*extra: str, a: str = "a.png", b: str = "b.png", ckpt: str = "ckpt") -> list[str]:
    return ["match", a, b, "--ckpt", ckpt, "--out", "m.png", *extra]


def P(*extra: str, photos: str = "photos") -> list[str]:
    return ["eval", "--photos", photos, "--ckpt", "sift+mnn", "--out", "ev", "--quiet", *extra]


def X(*extra: str, ckpt: str = "ckpt", fmt: str = "safetensors", out: str = "x.safetensors"):
    return ["export", ckpt, "--format", fmt, "--out", out, *extra]


def Res(*extra: str) -> list[str]:
    return ["finetune", "--meshes", "meshes", "--out", "run", "--resume", "--quiet", *extra]


BOX = "meshes/box/box_000"
_BL = "render.camera.baseline"
CAM = "photos/box/box_000/cameras.txt"
IMS = "photos/box/box_000/images.txt"
PIMG = "photos/box/box_000/images"


def _paths() -> None:
    c = "paths"
    m = S("meshes")
    case("render-meshes-missing", c, R(meshes="nope/meshes"), names=("nope/meshes",))
    case(
        "render-meshes-empty-folder",
        c,
        R(meshes="empty"),
        setup=S(mkdir("empty")),
        names=("empty",),
    )
    case(
        "render-meshes-dangling-link",
        c,
        R(meshes="scans"),
        setup=S(symlink("scans", "gone")),
        names=("scans",),
    )
    case("render-meshes-empty-string", c, R(meshes=""), setup=m, names=("--meshes",))
    case(
        "render-meshes-unicode",
        c,
        R(meshes="Schuhe-ß-日本"),
        setup=S("meshes", move("meshes", "Schuhe-ß-日本")),
        expect="success",
        check=RENDERED,
    )
    case(
        "render-out-unicode-spaces",
        c,
        R(out="Ergebnis ü 試し"),
        setup=m,
        expect="success",
        check=all_of(exists("Ergebnis ü 試し/dataset.json")),
    )
    case(
        "render-out-is-file",
        c,
        R(out="notes.txt"),
        setup=S("meshes", write("notes.txt", "x")),
        names=("notes.txt",),
    )
    case(
        "render-out-in-sys",
        c,
        R(out="/sys/kernel/adapt-battery"),
        setup=m,
        names=("/sys/kernel/adapt-battery",),
    )
    case("render-out-empty-string", c, R(out=""), setup=m, names=("--out",))
    case("render-out-equals-meshes", c, R(out="meshes"), setup=m, expect="either")
    case(
        "render-out-dangling-link",
        c,
        R(out="pairs"),
        setup=S("meshes", symlink("pairs", "gone")),
        names=("pairs",),
    )
    case(
        "render-out-read-only-parent",
        c,
        R(out="ro/pairs"),
        setup=S("meshes", read_only("ro")),
        expect="either" if os.geteuid() == 0 else "error",
        names=("ro/pairs",),
    )
    case(
        "render-out-holds-user-files",
        c,
        R(),
        setup=S("meshes", write("pairs/mine.txt", "keep")),
        expect="success",
        check=RENDERED,
    )
    case(
        "render-out-other-settings",
        c,
        R(),
        setup=S("meshes", write("pairs/dataset.json", '{"render": {"seed": 99}}')),
        names=("pairs",),
    )
    case(
        "render-out-dataset-json-is-dir",
        c,
        R(),
        setup=S("meshes", mkdir("pairs/dataset.json")),
        names=("dataset.json",),
    )
    case("render-out-is-checkpoint", c, R(out="ckpt"), setup=S("meshes", "ckpt"), expect="either")
    case(
        "match-out-is-folder",
        c,
        M("--out", "outdir"),
        setup=S("images", "ckpt", mkdir("outdir")),
        names=("outdir",),
    )
    case(
        "match-out-symlink-to-input",
        c,
        M("--out", "view.png"),
        setup=S("images", "ckpt", symlink("view.png", "a.png")),
        names=("view.png",),
    )
    case(
        "match-out-in-checkpoint",
        c,
        M("--out", "ckpt/m.png"),
        setup=S("images", "ckpt"),
        names=("ckpt",),
    )
    case(
        "match-out-no-extension",
        c,
        M("--out", "matches"),
        setup=S("images", "ckpt"),
        expect="either",
        names=("matches",),
        check=exists("matches"),
    )
    case(
        "match-out-new-subfolders",
        c,
        M("--out", "new/deeper/m.png"),
        setup=S("images", "ckpt"),
        expect="success",
        check=exists("new/deeper/m.png"),
    )
    case(
        "match-image-dangling-link",
        c,
        M(a="shot.png"),
        setup=S("images", "ckpt", symlink("shot.png", "gone.png")),
        names=("shot.png",),
    )
    case(
        "match-image-path-unicode-spaces",
        c,
        M(a="Foto ä 1.png"),
        setup=S("images", "ckpt", move("a.png", "Foto ä 1.png")),
        expect="success",
        check=MATCHED,
    )
    case(
        "export-out-is-folder",
        c,
        X(out="outdir"),
        setup=S("ckpt", mkdir("outdir")),
        names=("outdir",),
    )
    case(
        "export-out-new-file-in-checkpoint",
        c,
        X(out="ckpt/exported.pth", fmt="kornia"),
        setup=S("ckpt"),
        names=("ckpt",),
    )
    sw = S("sweep")
    case(
        "compare-out-is-its-input",
        c,
        ["compare", "a=sweep", "--allow", "operating_point", "--out", "sweep/results.json"],
        setup=sw,
        names=("sweep/results.json",),
    )
    case(
        "compare-out-is-folder",
        c,
        ["compare", "a=sweep", "--allow", "operating_point", "--out", "outdir"],
        setup=S("sweep", mkdir("outdir")),
        names=("outdir",),
    )
    case("compare-run-missing", c, ["compare", "a=nope", "b=sweep"], setup=sw, names=("nope",))
    case("compare-run-empty-path", c, ["compare", "a=", "b=sweep"], setup=sw, names=("a=",))
    case(
        "compare-ref-unknown",
        c,
        ["compare", "sweep", "--ref", "nosuchrun"],
        setup=sw,
        names=("nosuchrun",),
    )
    case("report-dir-missing", c, ["report", "nope"], names=("nope",))
    case(
        "report-results-truncated",
        c,
        ["report", "sweep"],
        setup=S("sweep", truncate("sweep/results.json")),
        names=("results.json",),
    )
    case(
        "report-merge-into-a-source",
        c,
        ["report", "sweep", "--merge", "sweep", "other"],
        setup=S("sweep", lambda d: _copytree(d / "sweep", d / "other")),
        expect="either",
        names=("sweep",),
        # DIR/results.json becomes the union by design: it must keep every model it had
        check=_kept_models("other/results.json", "sweep/results.json"),
        mutable=("sweep/*",),
    )
    case(
        "demo-meshes-over-user-meshes",
        c,
        ["demo-meshes", "--out", "meshes", "--n", "2"],
        # the user's own untextured scan where a demo object goes
        setup=S(
            "meshes",
            edit(f"{BOX}/model.obj", lambda t: "# my own scan\n" + t),
            remove(f"{BOX}/texture.png"),
        ),
        expect="either",
        names=("meshes",),
    )
    case(
        "eval-out-is-checkpoint",
        c,
        E(out="ckpt"),
        setup=S("meshes", "ckpt"),
        expect="either",
        names=("ckpt",),
    )
    case(
        "eval-cache-dir-is-file",
        c,
        E("data.cache_dir=notes.txt"),
        setup=S("meshes", write("notes.txt", "x")),
        names=("data.cache_dir",),
    )
    case(
        "finetune-meshes-missing",
        c,
        ["finetune", "--meshes", "nope", "--out", "run"],
        names=("nope",),
    )
    case(
        "finetune-cache-dir-under-file",
        c,
        F("data.cache_dir=notes.txt/cache"),
        setup=S("meshes", write("notes.txt", "x")),
        names=("data.cache_dir",),
    )
    case("merge-dataset-missing", c, ["merge", "nope"], names=("nope",))
    case(
        "merge-shard-not-json",
        c,
        ["merge", "ds"],
        setup=S("dataset", write("ds/manifests/shard-0-of-2.jsonl", "not json\n")),
        names=("shard-0-of-2.jsonl",),
        mutable=("ds/manifest.jsonl",),
    )
    case(
        "merge-shards-disagree",
        c,
        ["merge", "ds"],
        setup=S("dataset", _clashing_shards),
        names=("differs",),
        mutable=("ds/manifest.jsonl",),
    )
    case(
        "pretrain-out-is-file",
        c,
        ["pretrain", "--images", "photos", "--out", "notes.txt", "--quiet", "train.steps=1"],
        setup=S(write("notes.txt", "x"), _photo_folder),
        names=("notes.txt",),
    )


def _kept_models(before: str, after: str) -> Check:
    """Every model of the sweep results ``before`` is in ``after`` too."""

    def check(run: Run) -> str | None:
        keys = [{m["key"] for m in json.loads((run.folder / p).read_text())["models"]}
                for p in (before, after)]  # fmt: skip
        lost = sorted(keys[0] - keys[1])
        return f"the merged results lost models {lost}" if lost else None

    return check


def _clashing_shards(d: Path) -> None:
    """Two shard manifests that list one pair with different records."""
    lines = (d / "ds" / "manifest.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    other = dict(rec, seed=int(rec["seed"]) + 1)
    (d / "ds" / "manifests").mkdir(exist_ok=True)
    (d / "ds" / "manifests" / "shard-0-of-2.jsonl").write_text(json.dumps(rec) + "\n")
    (d / "ds" / "manifests" / "shard-1-of-2.jsonl").write_text(json.dumps(other) + "\n")


def _photo_folder(d: Path) -> None:
    """``photos/``: 8 textured photos (for pretrain / scenes)."""
    import cv2

    (d / "photos").mkdir(exist_ok=True)
    for i in range(8):
        cv2.imwrite(str(d / "photos" / f"p{i}.jpg"), texture(240, 320, seed=i))


def _config() -> None:
    c = "config"
    m = S("meshes")
    bad_render = [
        ("unknown-key", "render.camera.widht=64", ("render.camera.widht",)),
        ("unknown-section", "rendr.camera.width=64", ("rendr",)),
        ("empty-key", "=5", ("=5",)),
        ("width-huge", "render.camera.width=100000", ("render.camera.width",)),
        ("fov-nan", "render.camera.fov_deg=nan", ("render.camera.fov_deg",)),
        ("fov-text", "render.camera.fov_deg=wide", ("render.camera.fov_deg", "wide")),
        ("baseline-unknown-name", "render.camera.baseline=medium", ("medium",)),
        ("baseline-reversed", "render.camera.baseline=[50,10]", ((_BL, "[50.0, 10.0]"),)),
        ("baseline-negative", "render.camera.baseline=[-10,20]", ((_BL, "[-10.0, 20.0]"),)),
        ("baseline-over-180", "render.camera.baseline=[0,400]", ((_BL, "[0.0, 400.0]"),)),
        (
            "background-images-no-dir",
            "render.background.kind=images",
            ("image_dir",),
        ),
        ("background-dir-missing", "render.background.image_dir=nope", ("nope",)),
        ("platform-unknown", "render.platform=vulkan", ("vulkan",)),
        ("effects-prob-over-1", "render.effects.noise.prob=1.5", ("render.effects.noise.prob",)),
        ("categories-csv-missing", "render.categories_csv=cats.csv", ("cats.csv",)),
        ("conflicting-section-then-key", "render.camera=null", ("render.camera",)),
    ]
    for name, override, names in bad_render:
        extra = [override]
        if name == "background-dir-missing":
            extra = ["render.background.kind=images", override]
        if name == "conflicting-section-then-key":
            extra = [override, "render.camera.width=64"]
        case(f"render-set-{name}", c, R(*extra), setup=m, names=names)
    case(
        "render-duplicate-override-last-wins",
        c,
        R("render.camera.width=96", "render.camera.width=80"),
        setup=m,
        expect="either",
        check=all_of(RENDERED, rendered_width("pairs", 80)),
    )
    case(
        "render-override-with-spaces",
        c,
        R("render.camera.width = 96"),
        setup=m,
        expect="either",
        names=("render.camera.width",),
        check=rendered_width("pairs", 96),
    )
    case(
        "render-thousand-lights",
        c,
        R("render.lighting.num_lights=[1000,1000]"),
        setup=m,
        expect="either",
        names=("render.lighting.num_lights",),
    )
    rec = "my.yaml"
    case("recipe-missing", c, R("--recipe", "nosuch"), setup=m, names=("nosuch",))
    case(
        "recipe-bad-yaml",
        c,
        R("--recipe", rec),
        setup=S("meshes", write(rec, "render: [\n")),
        names=(rec,),
    )
    case(
        "recipe-empty-file",
        c,
        R("--recipe", rec),
        setup=S("meshes", write(rec, "")),
        expect="success",
        check=RENDERED,
    )
    case(
        "recipe-binary-file",
        c,
        R("--recipe", "a.png"),
        setup=S("meshes", "images"),
        names=("a.png",),
    )
    case(
        "recipe-extends-missing",
        c,
        R("--recipe", rec),
        setup=S("meshes", write(rec, "extends: nosuch\n")),
        names=("nosuch",),
    )
    case(
        "recipe-extends-itself",
        c,
        R("--recipe", rec),
        setup=S("meshes", write(rec, "extends: my\n")),
        names=(rec, "extends"),
    )
    case(
        "recipe-unknown-key",
        c,
        R("--recipe", rec),
        setup=S("meshes", write(rec, "render:\n  camra: {width: 64}\n")),
        names=("render.camra",),
    )
    case(
        "recipe-section-is-text",
        c,
        R("--recipe", rec),
        setup=S("meshes", write(rec, "render: fast\n")),
        names=("render",),
    )
    case("threads-zero", c, R("--threads", "0"), setup=m, names=("--threads",))
    case(
        "override-like-an-option",
        c,
        R("--render.camera.width=64"),
        setup=m,
        names=("--render.camera.width=64",),
    )
    case("override-on-merge", c, ["merge", "ds", "a=1"], setup=S("dataset"), names=("a=1",))
    bad_eval = [
        ("pairs-per-object-negative", "eval.pairs_per_object=-3", "eval.pairs_per_object"),
        ("baselines-unknown", "eval.baselines=[easy,medium]", "medium"),
        ("baselines-empty", "eval.baselines=[]", "baseline"),
        ("match-threshold-over-1", "eval.match_threshold=2", "eval.match_threshold"),
        ("match-threshold-text", "eval.match_threshold={lightglue: abc}", "eval.match_threshold"),
        ("test-ids-unknown", "eval.test_ids=[nothing/here]", "nothing/here"),
        ("val-ids-unknown", "eval.val_ids=[nothing/here]", "nothing/here"),
        ("ransac-negative", "eval.pose.ransac_th_px=-1", "ransac_th_px"),
        ("pose-backend-unknown", "eval.pose.backend=magic", "magic"),
    ]
    for name, override, key in bad_eval:
        # a threshold reaches learned matchers only: the bundled LightGlue, zero-shot
        ckpt = "lightglue" if "threshold" in name else "sift+mnn"
        case(f"eval-set-{name}", c, E(override, ckpt=ckpt), setup=m, names=(key,))
    bad_ft = [
        ("lr-inf", "train.lr=.inf", "train.lr"),
        ("train-params-unknown", "train.train_params=no_such_layer", "no_such_layer"),
        ("lr-factors-unknown", "train.lr_factors={no_such_layer: 10}", "no_such_layer"),
        ("best-metric-unknown", "train.best_metric=happiness", "happiness"),
        ("instances-too-many", "data.instances=50", ("data.instances", "50")),
        ("category-unknown", "data.category=Spaceship", "Spaceship"),
        ("pairs-zero", "data.pairs={easy: 0, hard: 0}", "data.pairs"),
        ("threshold-pairs-unknown", "data.threshold_pairs={medium: 3}", "medium"),
        ("guidance-dinov2-missing", "features.guidance.name=dinov2", "dinov2"),
        ("matcher-name-unknown", "matcher.name=foo", "foo"),
        ("matcher-option-unknown", "matcher.sparkle=1", "sparkle"),
        ("matcher-threshold-over-1", "matcher.filter_threshold=5", "filter_threshold"),
    ]
    for name, override, key in bad_ft:
        case(f"finetune-set-{name}", c, F(override), setup=m, names=(key,))
    # fewer validation objects than asked: a warning that names the key, then the run
    case(
        "finetune-set-val-instances-too-many",
        c,
        F("data.val_instances=50"),
        setup=m,
        expect="either",
        names=("data.val_instances",),
        check=says("data.val_instances=50"),
    )


def _meshes() -> None:
    c = "meshes"
    obj = f"{BOX}/model.obj"
    skip_obj = skipped("box/box_000", "model.obj")
    broken = [
        ("obj-empty", write(obj, b""), skip_obj),
        ("obj-binary-garbage", write(obj, bytes(range(256)) * 8), skip_obj),
        ("obj-vertices-only", write(obj, "v 0 0 0\nv 1 0 0\nv 0 1 0\n"), skip_obj),
        (
            "obj-face-index-out-of-range",
            write(obj, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 999\n"),
            skip_obj,
        ),
        ("obj-nan-vertices", write(obj, "v nan 0 0\nv 1 nan 0\nv 0 1 nan\nf 1 2 3\n"), skip_obj),
        ("obj-all-vertices-equal", write(obj, "v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n"), skip_obj),
        ("obj-link-to-itself", symlink(obj, "model.obj"), skip_obj),
        (
            "texture-is-text",
            write(f"{BOX}/texture.png", "not a picture\n"),
            skipped("box/box_000", "texture.png"),
        ),
        (
            "texture-dangling-link",
            symlink(f"{BOX}/texture.png", "gone.png"),
            skipped("box/box_000", "texture.png"),
        ),
    ]
    for name, step, check in broken:
        case(f"mesh-{name}", c, R(), setup=S("meshes", step), expect="success", check=check)
    fine = [
        ("obj-huge-coordinates", edit(obj, lambda t: _scale_obj(t, 1e12))),
        ("obj-negative-face-indices", edit(obj, _relative_faces)),
        ("mtl-missing", remove(f"{BOX}/model.mtl")),
        ("texture-missing", remove(f"{BOX}/texture.png")),
        ("texture-1x1", image(f"{BOX}/texture.png", "tiny1x1")),
        ("unicode-object-folder", move("meshes/box/box_000", "meshes/box/Kästchen 日本")),
    ]
    # a folder named model.obj is no mesh file: ignored like any other folder, or listed
    fine.append(("obj-is-folder", mkdir(obj)))
    for name, step in fine:
        case(
            f"mesh-{name}",
            c,
            R(),
            setup=S("meshes", step),
            expect="either",
            names=("box",),
            check=RENDERED,
        )
    other = [
        ("glb-garbage", write("meshes/thing/model.glb", b"glTF" + bytes(64))),
        ("ply-points-only", write("meshes/thing/model.ply", _PLY_POINTS)),
        ("gltf-missing-buffer", write("meshes/thing/model.gltf", _GLTF_MISSING_BUFFER)),
    ]
    for name, step in other:
        case(
            f"mesh-{name}",
            c,
            R(),
            setup=S("meshes", step),
            expect="success",
            check=all_of(RENDERED, says("thing")),
        )
    case(
        "mesh-only-stl-files",
        c,
        R(meshes="stl"),
        setup=S(write("stl/thing/model.stl", "solid x\nendsolid x\n")),
        names=("stl",),
    )
    case(
        "mesh-strict-one-broken",
        c,
        R("--strict"),
        setup=S("meshes", write(obj, b"")),
        names=("box/box_000",),
    )
    case(
        "mesh-all-empty-files",
        c,
        R(),
        setup=S("meshes", write(obj, b""), write("meshes/sphere/sphere_001/model.obj", b"")),
        names=("meshes",),
    )
    case(
        "mesh-single-object-folder",
        c,
        R(meshes=BOX),
        setup=S("meshes"),
        expect="either",
        names=("box_000",),
        check=RENDERED,
    )
    case(
        "finetune-one-mesh-broken",
        c,
        F(),
        setup=S("meshes", write(obj, b"")),
        names=("box/box_000",),
        anywhere=True,
    )


_PLY_POINTS = (
    "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
)
_GLTF_MISSING_BUFFER = json.dumps(
    {
        "asset": {"version": "2.0"},
        "buffers": [{"uri": "gone.bin", "byteLength": 36}],
        "bufferViews": [{"buffer": 0, "byteLength": 36}],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": 3,
                "type": "VEC3",
                "min": [0, 0, 0],
                "max": [1, 1, 0],
            }
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    }
)


def _scale_obj(text: str, f: float) -> str:
    out = []
    for ln in text.splitlines():
        if ln.startswith("v "):
            ln = "v " + " ".join(str(float(x) * f) for x in ln.split()[1:4])
        out.append(ln)
    return "\n".join(out) + "\n"


def _relative_faces(text: str) -> str:
    """Faces with negative (relative) vertex indices, as some exporters write them."""
    lines = text.splitlines()
    n_v = n_vt = 0
    out = []
    for ln in lines:
        if ln.startswith("v "):
            n_v += 1
        elif ln.startswith("vt "):
            n_vt += 1
        elif ln.startswith("f "):
            corners = []
            for corner in ln.split()[1:]:
                idx = corner.split("/")
                idx[0] = str(int(idx[0]) - n_v - 1)
                if len(idx) > 1 and idx[1]:
                    idx[1] = str(int(idx[1]) - n_vt - 1)
                corners.append("/".join(idx))
            ln = "f " + " ".join(corners)
        out.append(ln)
    return "\n".join(out) + "\n"


def _images() -> None:
    c = "images"
    base = ("images", "ckpt")
    bad = [
        ("missing", remove("a.png"), ("a.png",)),
        ("empty-file", write("a.png", b""), ("a.png",)),
        ("text-named-png", write("a.png", "hello\n"), ("a.png",)),
        ("decompression-bomb", image("a.png", "bomb"), ("a.png",)),
    ]
    for name, step, names in bad:
        case(f"match-image-{name}", c, M(), setup=S(*base, step), names=names)
    valid = [
        ("grayscale", "gray"), ("gray-16bit", "gray16"), ("rgba", "rgba"),
        ("cmyk-jpeg", "cmyk"),
         ("exif-rotated", "exif6"),
    ]  # fmt: skip
    for name, kind in valid:
        case(
            f"match-image-{name}",
            c,
            M(),
            setup=S(*base, image("a.png", kind)),
            expect="success",
            check=MATCHED,
        )
    either = [
        ("truncated-png", truncate("a.png", 0.4), ("a.png",)),
        ("float-tiff", image("a.tiff", "float_tiff"), ("a.tiff",)),
    ]
    for name, step, names in either:
        case(
            f"match-image-{name}",
            c,
            M(a=names[0]),
            setup=S(*base, step),
            expect="either",
            names=names,
            check=MATCHED,
        )
    warn = says("warning: image0")
    for size in ("1x1", "1x2000"):
        case(
            f"match-image-{size}",
            c,
            M(),
            setup=S(*base, image("a.png", f"tiny{size}")),
            expect="either",
            names=("a.png",),
            check=all_of(warn, MATCHED),
        )
    case("match-resize-negative", c, M("--resize", "-5"), setup=S(*base), names=("--resize",))
    case(
        "match-resize-1",
        c,
        M("--resize", "1"),
        setup=S(*base),
        expect="either",
        names=("--resize",),
        check=MATCHED,
    )
    case(
        "match-resize-0-full-size",
        c,
        M("--resize", "0"),
        setup=S(*base),
        expect="success",
        check=MATCHED,
    )
    case(
        "match-which-last-absent",
        c,
        M("--which", "last"),
        setup=S(*base),
        names=("last.safetensors",),
    )
    case("match-device-unknown", c, M("--device", "tpu"), setup=S(*base), names=("tpu",))
    case(
        "match-device-cuda-absent",
        c,
        M("--device", "cuda"),
        setup=S(*base),
        expect="either",
        names=("cuda",),
        check=MATCHED,
    )
    case("match-ckpt-missing", c, M(ckpt="nope"), setup=S("images"), names=("nope",))
    case(
        "match-ckpt-matcher-name",
        c,
        M(ckpt="lightglue"),
        setup=S("images"),
        expect="either",
        names=("lightglue",),
        check=MATCHED,
        refusal=lambda run: (
            "it suggests a matcher name, which was given"
            if "or a matcher name" in message(run)
            else None
        ),
    )
    case(
        "match-ckpt-safetensors-export",
        c,
        M(ckpt="x.safetensors"),
        setup=S("images", "export"),
        expect="either",
        names=("x.safetensors",),
        check=MATCHED,
    )
    case("match-ckpt-is-an-image", c, M(ckpt="b.png"), setup=S("images"), names=("b.png",))


def _photos() -> None:
    c = "photos"
    ph = S("photos")

    def cams(fn: Callable[[list[str]], list[str]]) -> Callable[[Path], None]:
        return edit(CAM, lambda t: _data_edit(t, fn))

    def ims(fn: Callable[[list[str]], list[str]]) -> Callable[[Path], None]:
        return edit(IMS, lambda t: _data_edit(t, fn))

    def col(i: int, value: str) -> Callable[[list[str]], list[str]]:
        """Column ``i`` of the first data line set to ``value``."""

        def fn(lines: list[str]) -> list[str]:
            parts = lines[0].split()
            parts[i] = value
            return [" ".join(parts), *lines[1:]]

        return fn

    def first(fn: Callable[[str], str]) -> Callable[[list[str]], list[str]]:
        return lambda lines: [fn(lines[0]), *lines[1:]]

    case(
        "photos-valid-baseline", c, P(), setup=ph, expect="success", check=exists("ev/results.json")
    )
    case(
        "photos-valid-two-models",
        c,
        P(),
        setup=S("photos2"),
        expect="success",
        check=exists("ev/results.json"),
    )
    case("photos-missing", c, P(photos="nope"), names=("nope",))
    case("photos-empty-folder", c, P(photos="empty"), setup=S(mkdir("empty")), names=("empty",))
    bad = [
        ("cameras-empty", write(CAM, ""), ("cameras.txt",)),
        ("cameras-one-column", cams(lambda ls: ["1", *ls[1:]]), ("cameras.txt",)),
        ("cameras-width-float", cams(col(2, "96.5")), ("cameras.txt",)),
        ("cameras-param-text", cams(col(4, "abc")), ("cameras.txt",)),
        ("cameras-model-fisheye", cams(col(1, "OPENCV_FISHEYE")), ("OPENCV_FISHEYE",)),
        ("cameras-too-many-params", cams(first(lambda ln: ln + " 0.1")), ("cameras.txt",)),
        ("cameras-zero-focal", cams(lambda ls: [_set_cols(ln, {4: "0", 5: "0"}) for ln in ls]),
         ("cameras.txt",)),
        ("images-empty", write(IMS, ""), ("images.txt",)),
        ("images-no-points-lines", ims(lambda ls: [ln for ln in ls if ln.strip()]),
         ("images.txt",)),
        ("images-zero-quaternion", ims(lambda ls: [_set_cols(ls[0], {1: "0", 2: "0", 3: "0",
                                                                      4: "0"}), *ls[1:]]),
         ("images.txt",)),
        ("images-nan-translation", ims(first(lambda ln: _set_cols(ln, {5: "nan"}))),
         ("images.txt",)),
        ("images-missing-image-file", remove(f"{PIMG}/0000_0.png"), ("0000_0.png",)),
        ("images-unknown-camera", ims(first(lambda ln: _set_cols(ln, {8: "9"}))),
         ("images.txt",)),
        ("image-is-text", write(f"{PIMG}/0000_0.png", "not a photo"), ("0000_0.png",)),
        ("image-size-mismatch", image(f"{PIMG}/0000_0.png", "tiny1x1"), ("0000_0.png",)),
        ("model-no-images-txt", remove(IMS), ("photos",)),
        ("model-binary-only", lambda d: [(d / CAM).rename(d / CAM.replace(".txt", ".bin")),
                                         (d / IMS).rename(d / IMS.replace(".txt", ".bin"))],
         ("photos",)),
    ]  # fmt: skip
    for name, step, names in bad:
        case(f"photos-{name}", c, P(), setup=S("photos", step), names=names)
    valid = [
        ("cameras-opencv", cams(lambda ls: [_to_opencv(ln) for ln in ls])),
        ("images-unnormalised-quaternion", ims(first(_double_quaternion))),
        ("images-name-with-spaces", _rename_photo("0000_0.png", "my photo 0.png")),
        ("sparse0-layout", _sparse_layout),
    ]
    for name, step in valid:
        case(
            f"photos-{name}",
            c,
            P(),
            setup=S("photos", step),
            expect="success",
            check=exists("ev/results.json"),
        )
    either = [
        ("images-bom", lambda d: (d / IMS).write_bytes(b"\xef\xbb\xbf" + (d / IMS).read_bytes())),
    ]
    for name, step in either:
        case(
            f"photos-{name}",
            c,
            P(),
            setup=S("photos", step),
            expect="either",
            names=("images.txt",) if "images" in name else ("cameras.txt",),
            check=exists("ev/results.json"),
        )
    case(
        "photos-with-meshes-no-val-ids",
        c,
        P("--meshes", "meshes"),
        setup=S("photos", "meshes"),
        names=("eval.val_ids",),
    )
    case(
        "photos-with-test-ids",
        c,
        P("eval.test_ids=[box/box_000]"),
        setup=ph,
        names=("eval.test_ids",),
    )
    case(
        "photos-pairs-per-object-zero",
        c,
        P("--pairs-per-object", "0"),
        setup=ph,
        names=(("--pairs-per-object", "pairs_per_object"),),
    )
    case("photos-baseline-out-of-range", c, P("--baseline", "200,300"), setup=ph, names=("200",))
    case(
        "finetune-val-photos-missing",
        c,
        F("--val-photos", "nope"),
        setup=S("meshes"),
        names=("nope",),
    )
    case(
        "finetune-val-photos-broken-camera",
        c,
        F("--val-photos", "photos"),
        setup=S("meshes", "photos", cams(col(1, "FISHEYE"))),
        names=("FISHEYE",),
    )


def _data_edit(text: str, fn: Callable[[list[str]], list[str]]) -> str:
    """``text`` with its data lines (not comments) replaced by ``fn(data lines)``."""
    lines = text.splitlines()
    comments = [ln for ln in lines if ln.startswith("#")]
    data = [ln for ln in lines if not ln.startswith("#")]
    return "\n".join(comments + fn(data)) + "\n"


def _set_cols(line: str, values: dict[int, str]) -> str:
    parts = line.split()
    for i, v in values.items():
        parts[i] = v
    return " ".join(parts)


def _to_opencv(line: str) -> str:
    p = line.split()
    return " ".join([p[0], "OPENCV", p[2], p[3], *p[4:8], "0.01", "0", "0", "0"])


def _to_simple_radial(line: str) -> str:
    p = line.split()
    return " ".join([p[0], "SIMPLE_RADIAL", p[2], p[3], p[4], p[6], p[7], "0.01"])


def _double_quaternion(line: str) -> str:
    p = line.split()
    p[1:5] = [str(2 * float(x)) for x in p[1:5]]
    return " ".join(p)


def _rename_photo(old: str, new: str) -> Callable[[Path], None]:
    def step(d: Path) -> None:
        (d / PIMG / new).parent.mkdir(parents=True, exist_ok=True)
        (d / PIMG / old).rename(d / PIMG / new)
        text = (d / IMS).read_text()
        (d / IMS).write_text(text.replace(f" {old}\n", f" {new}\n"))

    return step


def _sparse_layout(d: Path) -> None:
    """COLMAP's own layout: ``photos/box/sparse/0/*.txt`` with ``photos/box/images/``."""
    model = d / "photos" / "box" / "box_000"
    (d / "photos" / "shoe" / "sparse" / "0").mkdir(parents=True)
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        (model / f).rename(d / "photos" / "shoe" / "sparse" / "0" / f)
    (model / "images").rename(d / "photos" / "shoe" / "images")
    shutil.rmtree(d / "photos" / "box")


def _checkpoints() -> None:
    c = "checkpoints"
    ck = S("ckpt")
    card = "ckpt/card.json"

    def card_edit(fn: Callable[[dict], Any]) -> Callable[[Path], None]:
        return edit_json(card, fn)

    case(
        "export-valid-safetensors",
        c,
        X(),
        setup=ck,
        expect="success",
        check=exists("x.safetensors"),
    )
    case(
        "export-valid-kornia",
        c,
        X(fmt="kornia", out="x.pth"),
        setup=ck,
        expect="success",
        check=exists("x.pth", "x.pth.json"),
    )
    case(
        "export-ckpt-is-card-file",
        c,
        X(ckpt=card),
        setup=ck,
        expect="either",
        names=("card.json",),
        check=exists("x.safetensors"),
    )
    bad = [
        ("card-missing", remove(card), ("card.json",)),
        ("card-empty", write(card, ""), ("card.json",)),
        ("card-truncated", truncate(card), ("card.json",)),
        ("card-is-list", write(card, "[]"), ("card.json",)),
        ("card-empty-object", write(card, "{}"), ("card.json",)),
        ("card-no-features", card_edit(lambda k: {x: v for x, v in k.items() if x != "features"}),
         ("card.json",)),
        ("card-matcher-unknown", card_edit(lambda k: {**k, "matcher": {**k["matcher"],
                                                                       "name": "foo"}}),
         ("foo",)),
        ("card-matcher-conf-unknown-key", card_edit(lambda k: {**k, "matcher": {
            **k["matcher"], "conf": {**k["matcher"]["conf"], "sparkle": 1}}}), ("sparkle",)),
        ("card-says-omniglue", card_edit(lambda k: {**k, "matcher": {"name": "omniglue",
                                                                     "conf": {}}}),
         ("best.safetensors",)),
        ("weights-missing", remove("ckpt/best.safetensors"), ("best.safetensors",)),
        ("weights-truncated", truncate("ckpt/best.safetensors"), ("best.safetensors",)),
    ]  # fmt: skip
    for name, step, names in bad:
        case(f"{name}", c, X(), setup=S("ckpt", step), names=names)
    case(
        "weights-of-omniglue-in-lightglue-folder",
        c,
        X(),
        setup=S(
            "ckpt",
            "base",
            lambda d: shutil.copy2(d / "base/best.safetensors", d / "ckpt/best.safetensors"),
        ),
        names=("best.safetensors",),
    )
    case("export-which-last-absent", c, X("--which", "last"), setup=ck, names=("last.safetensors",))
    case("export-format-onnx", c, X(fmt="onnx"), setup=ck, names=("onnx",))
    case(
        "export-kornia-of-omniglue",
        c,
        X(ckpt="base", fmt="kornia", out="x.pth"),
        setup=S("base"),
        names=("omniglue",),
    )
    case("eval-ckpt-missing", c, E(ckpt="nope"), setup=S("meshes"), names=("nope",))
    case(
        "eval-ckpt-empty-string",
        c,
        E(ckpt=""),
        setup=S("meshes"),
        names=(("--ckpt", "ckpt is empty"),),
    )
    case("eval-ckpt-is-mesh-folder", c, E(ckpt="meshes"), setup=S("meshes"), names=("meshes",))
    case(
        "finetune-base-other-matcher",
        c,
        F("--base", "base"),
        setup=S("meshes", "base"),
        names=("base",),
    )
    case(
        "finetune-base-weights-truncated",
        c,
        F("--base", "ckpt"),
        setup=S("meshes", "ckpt", truncate("ckpt/best.safetensors")),
        names=("best.safetensors",),
    )
    case(
        "before-after-of-a-pretrained-base",
        c,
        ["before-after", "base", "--meshes", "meshes", "--out", "ba", "--quiet"],
        setup=S("meshes", "base"),
        names=("base",),
    )
    case(
        "before-after-nothing-held-out",
        c,
        ["before-after", "ckpt", "--meshes", "meshes", "--out", "ba", "--quiet"],
        setup=S("meshes", "ckpt"),
        names=("meshes",),
    )
    case(
        "confidence-of-omniglue",
        c,
        ["confidence", "base", "--meshes", "meshes", "--out", "cf", "--quiet"],
        setup=S("meshes", "base"),
        names=("base",),
    )
    case(
        "confidence-out-is-the-checkpoint",
        c,
        ["confidence", "ckpt", "--meshes", "meshes", "--out", "ckpt", "--quiet", "--steps", "1"],
        setup=S("meshes", "ckpt"),
        names=("ckpt",),
    )
    case(
        "pretrain-eval-out-is-the-card",
        c,
        [
            "pretrain",
            "--evaluate",
            "base",
            "--eval-out",
            "base/card.json",
            "--images",
            "photos",
            "--quiet",
            *TINY_PRETRAIN_EVAL,
        ],
        setup=S("base", _photo_folder),
        names=("card.json",),
    )


def _resume() -> None:
    c = "resume"
    run = S("meshes", "run")
    card = "run/card.json"
    case(
        "resume-nothing-to-do",
        c,
        Res(),
        setup=run,
        expect="success",
        check=says("nothing to train"),
        mutable=("run/*",),
    )
    case(
        "resume-one-more-step",
        c,
        Res("train.steps=3"),
        setup=run,
        expect="success",
        check=says("1 more steps"),
        mutable=("run/*", "run/*/*"),
    )
    case("resume-changed-data", c, Res("data.instances=2"), setup=run, names=("data.instances",))
    case("resume-changed-matcher", c, Res("--matcher", "omniglue"), setup=run, names=("matcher",))
    case(
        "resume-other-meshes",
        c,
        Res(),
        setup=S("meshes", "run", move("meshes/box", "meshes/crate")),
        names=("--meshes",),
    )
    case(
        "resume-card-truncated",
        c,
        Res(),
        setup=S("meshes", "run", truncate(card)),
        names=("card.json",),
    )
    case(
        "resume-card-no-recipe",
        c,
        Res(),
        setup=S(
            "meshes",
            "run",
            edit_json(card, lambda k: {x: v for x, v in k.items() if x != "recipe"}),
        ),
        names=("card.json",),
    )
    case(
        "resume-pointer-truncated",
        c,
        Res("train.steps=3"),
        setup=S("meshes", "run", truncate("run/checkpoint.json")),
        expect="either",
        names=("checkpoint.json",),
        check=says("more steps"),
        mutable=("run/*", "run/*/*"),
    )
    case(
        "resume-checkpoints-folder-gone",
        c,
        Res("train.steps=3"),
        setup=S("meshes", "run", remove("run/checkpoints")),
        expect="either",
        names=("checkpoint",),
        check=says("more steps"),
        mutable=("run/*", "run/*/*"),
    )
    case(
        "resume-trainer-state-truncated",
        c,
        Res("train.steps=3"),
        setup=S("meshes", "run", truncate("run/trainer_state.pt")),
        expect="either",
        names=("trainer_state.pt",),
        check=says("more steps"),
        mutable=("run/*", "run/*/*"),
    )
    case(
        "resume-while-locked", c, Res(), setup=S("meshes", "run", hold_lock("run")), names=("pid",)
    )
    case(
        "resume-stale-lock-file",
        c,
        Res(),
        setup=S("meshes", "run", write("run/.run.lock", '{"pid": 999999, "host": "gone"}')),
        expect="success",
        check=says("nothing to train"),
        mutable=("run/*",),
    )
    case(
        "resume-lock-is-folder",
        c,
        Res(),
        setup=S("meshes", "run", mkdir("run/.run.lock")),
        names=(".run.lock",),
    )
    case("finetune-existing-run-without-resume", c, F(out="run"), setup=run, names=("--resume",))
    case(
        "finetune-into-locked-empty-folder",
        c,
        F(),
        setup=S("meshes", hold_lock("run")),
        names=("pid",),
    )
    case(
        "resume-a-pretrained-base",
        c,
        ["finetune", "--meshes", "meshes", "--out", "base", "--resume", "--quiet"],
        setup=S("meshes", "base"),
        names=("base",),
    )
    case("eval-into-locked-out", c, E(), setup=S("meshes", hold_lock("ev")), names=("pid",))
    case(
        "eval-out-holds-other-results",
        c,
        E(),
        setup=S("meshes", write("ev/results.json", '{"format": "omniglue-adapt-eval"}')),
        expect="either",
        names=("ev",),
        check=exists("ev/results.json"),
        mutable=("ev/results.json",),
    )
    # the run folder is the command's own output: a resume may rewrite its files
    for k in CASES:
        if k.category == c and not k.mutable:
            k.mutable = ("run/*", "run/*/*")


def _numbers() -> None:
    c = "numbers"
    m = S("meshes")
    ppm = ("--pairs-per-mesh", "pairs_per_mesh")
    render_bad = [
        ("pairs-per-mesh-zero", ["--pairs-per-mesh", "0"], (ppm,)),
        ("pairs-per-mesh-negative", ["--pairs-per-mesh", "-3"], (ppm,)),
        ("pairs-per-mesh-float", ["--pairs-per-mesh", "1.5"], ("1.5",)),
        ("seed-negative", ["--seed", "-1"], (("--seed", "seed"),)),
        ("shard-past-end", ["--shard", "2/2"], ("2/2",)),
        ("shard-zero-of-zero", ["--shard", "0/0"], ("0/0",)),
        ("baseline-reversed", ["--baseline", "50,10"], (("50,10", "[50.0, 10.0]"),)),
        ("baseline-negative", ["--baseline=-5,10"], (("-5,10", "[-5.0, 10.0]"),)),
        ("baseline-nan", ["--baseline", "nan,nan"], ("nan",)),
        ("baseline-dash", ["--baseline", "15-45"], ("15-45",)),
    ]
    for name, extra, names in render_bad:
        case(f"render-{name}", c, R(*extra), setup=m, names=names)
    case(
        "render-seed-huge",
        c,
        R("--seed", str(2**70)),
        setup=m,
        expect="either",
        names=(("--seed", "seed"),),
        check=RENDERED,
    )
    case(
        "render-shard-more-than-pairs",
        c,
        R("--shard", "3/4"),
        setup=m,
        expect="either",
        names=("--shard",),
    )
    dm = ["demo-meshes", "--out", "dm"]
    # zero objects, as asked: either refused or an empty folder
    case("demo-meshes-n-zero", c, [*dm, "--n", "0"], expect="either", names=("--n",))
    case("demo-meshes-n-negative", c, [*dm, "--n", "-2"], names=("--n",))
    case(
        "demo-meshes-seed-negative",
        c,
        [*dm, "--n", "1", "--seed", "-1"],
        names=(("--seed", "seed"),),
    )
    sc = ["scenes", "--out", "sc", "--images", "photos"]
    pf = S(_photo_folder)
    case("scenes-n-zero", c, [*sc, "--n", "0"], setup=pf, expect="either", names=("--n",))
    case(
        "scenes-val-images-negative",
        c,
        [*sc, "--n", "1", "--val-images", "-1"],
        setup=pf,
        names=(("--val-images", "val_images=-1"),),
    )
    case(
        "scenes-test-images-too-many",
        c,
        [*sc, "--n", "1", "--test-images", "100"],
        setup=pf,
        names=(("--test-images", "test_images=100"),),
    )
    case(
        "scenes-images-not-images",
        c,
        [*sc, "--n", "1"],
        setup=S(*(write(f"photos/p{i}.jpg", "text") for i in range(8))),
        names=("photos",),
    )
    case(
        "eval-pairs-per-object-zero",
        c,
        E("--pairs-per-object", "0"),
        setup=m,
        names=(("--pairs-per-object", "pairs_per_object"),),
    )
    ft_bad = [
        ("instances-many", ["--instances", "99"], (("99",),)),
    ]
    for name, extra, names in ft_bad:
        case(f"finetune-{name}", c, F(*extra), setup=m, names=names)
    conf = ["confidence", "ckpt", "--meshes", "meshes", "--out", "cf", "--quiet"]
    cf = S("meshes", "ckpt")
    case("confidence-steps-zero", c, [*conf, "--steps", "0"], setup=cf, names=("--steps",))
    case(
        "confidence-lr-negative",
        c,
        [*conf, "--steps", "1", "--lr", "-1"],
        setup=cf,
        names=(("--lr", "learning rate: -1"),),
    )
    case(
        "confidence-lr-nan",
        c,
        [*conf, "--steps", "1", "--lr", "nan"],
        setup=cf,
        names=(("--lr", "learning rate: nan"),),
    )
    sw = ["sweep", "--meshes", "meshes", "--out", "s", "--quiet", "sweep.matchers=[lightglue]",
          "data.cache_dir=cache", *TINY_EVAL[1:]]  # fmt: skip
    sweep_bad = [
        ("test-fraction-over-1", "sweep.test_fraction=1.5", "sweep.test_fraction"),
        ("instances-negative", "sweep.instances=[-10]", "sweep.instances"),
        ("matchers-unknown", "sweep.matchers=[orb]", "orb"),
    ]
    for name, override, key in sweep_bad:
        case(f"sweep-{name}", c, [*sw, override], setup=m, names=(key,))
    # a zero-shot row only: the base is read before any rendering
    case(
        "sweep-bases-missing",
        c,
        [*sw, "sweep.matchers=[omniglue]", "sweep.instances=[0]", "sweep.bases={omniglue: nope}"],
        setup=m,
        names=("nope",),
    )
    pre = ["pretrain", "--images", "photos", "--out", "pt", "--quiet"]
    case("pretrain-steps-negative", c, [*pre, "train.steps=-1"], setup=pf, names=("train.steps",))
    case(
        "pretrain-preset-unknown",
        c,
        [*pre, "data.homography.preset=sh999"],
        setup=pf,
        names=("sh999",),
    )


def _choices() -> None:
    c = "choices"
    m = S("meshes")
    case("no-command", c, [], names=("COMMAND",))
    case("unknown-command", c, ["rendr"], names=("rendr",))
    case("version", c, ["--version"], expect="success", check=says("adapt"))
    case("render-unknown-option", c, R("--colour"), setup=m, names=("--colour",))
    case(
        "render-equals-syntax",
        c,
        ["render", "--meshes=meshes", "--out=pairs", *TINY_RENDER],
        setup=m,
        expect="success",
        check=RENDERED,
    )
    case(
        "render-out-given-twice",
        c,
        R("--out", "second"),
        setup=m,
        expect="either",
        names=("--out",),
        check=exists("second/dataset.json"),
    )
    case("render-background-unknown", c, R("--background", "rainbow"), setup=m, names=("rainbow",))
    case(
        "render-platform-egl",
        c,
        R("--platform", "egl"),
        setup=m,
        expect="either",
        names=("EGL",),
        check=RENDERED,
    )
    case(
        "render-debug-shows-traceback",
        c,
        ["render", "--debug", "--meshes", "nope", "--out", "p"],
        names=("nope",),
    )
    case("finetune-matcher-unknown", c, F("--matcher", "orb"), setup=m, names=("orb",))
    case(
        "finetune-matcher-capitalised",
        c,
        F("--matcher", "LightGlue"),
        setup=m,
        names=("LightGlue",),
    )
    case("eval-device-unknown", c, E("--device", "tpu"), setup=m, names=("tpu",))
    case(
        "eval-neither-meshes-nor-photos",
        c,
        ["eval", "--ckpt", "sift+mnn", "--out", "ev"],
        names=("--meshes",),
    )
    case(
        "eval-both-baseline-forms",
        c,
        E("--baseline", "easy", "eval.baselines=[hard]"),
        setup=m,
        expect="either",
        names=("baseline",),
        check=exists("ev/results.json"),
    )
    case(
        "pretrain-two-sources",
        c,
        ["pretrain", "--images", "a", "--scenes", "b"],
        names=("--scenes",),
    )
    case(
        "pretrain-matcher-lightglue",
        c,
        ["pretrain", "--images", "photos", "--matcher", "lightglue", "--out", "pt", "--quiet"],
        setup=S(_photo_folder),
        names=("lightglue",),
    )
    case(
        "pretrain-export-which-bad-step",
        c,
        [
            "pretrain",
            "--images",
            "photos",
            "--out",
            "pt",
            "--export",
            "ex",
            "--which",
            "step:abc",
            "--quiet",
        ],
        setup=S(_photo_folder),
        names=("step:abc",),
    )
    case(
        "pretrain-split-unknown",
        c,
        [
            "pretrain",
            "--evaluate",
            "base",
            "--split",
            "holdout",
            "--images",
            "photos",
            "--quiet",
            *TINY_PRETRAIN_EVAL,
        ],
        setup=S("base", _photo_folder),
        names=("holdout",),
    )
    case(
        "pretrain-images-empty-folder",
        c,
        ["pretrain", "--images", "empty", "--out", "pt", "--quiet"],
        setup=S(mkdir("empty")),
        names=("empty",),
    )


#: Python run before every API case (in the case folder).
API_PRELUDE = """
import json
import numpy as np
import torch
import adapt
from adapt.api import as_rgb

def report(**kw):
    print("RESULT " + json.dumps(kw, default=str))
"""

#: Runs an API case: project errors and ValueError/TypeError/OSError end in one line
#: ``api: error: TYPE: message`` (exit 2); any other exception is a crash (traceback, exit 3).
API_HARNESS = """
import sys, traceback
try:
    exec(compile(sys.argv[1], "<case>", "exec"), {"__name__": "__case__"})
except Exception as e:
    top = type(e).__module__.split(".")[0]
    if not (isinstance(e, (ValueError, TypeError, OSError)) or top in ("adapt", "synth")):
        traceback.print_exc()
        sys.exit(3)
    print("api: error: " + type(e).__name__ + ": " + " ".join(str(e).split()), file=sys.stderr)
    sys.exit(2)
"""


def _api() -> None:
    c = "api"
    rgb = [
        ("gray-hw", "np.zeros((5, 7), np.uint8)", [5, 7, 3]),
        ("chw-float", "np.random.rand(3, 5, 7).astype(np.float32)", [5, 7, 3]),
        ("pil-image", "__import__('PIL.Image').Image.new('RGB', (7, 5))", [5, 7, 3]),
    ]
    for name, expr, shape in rgb:
        case(
            f"api-as-rgb-{name}",
            c,
            api=f"r = as_rgb({expr}); report(shape=list(r.shape), dtype=str(r.dtype))",
            expect="success",
            check=result_is(shape=shape, dtype="uint8"),
        )
    case(
        "api-as-rgb-chw-float-values",
        c,
        api="x = np.random.rand(3, 5, 7).astype(np.float32); "
        "r = as_rgb(x); report(same=bool((r[..., 1] == np.round(x[1] * 255)).all()))",
        expect="success",
        check=result_is(same=True),
    )
    bad = [
        ("rgba", "np.zeros((5, 7, 4), np.uint8)", ("(5, 7, 4)",)),
        ("batch-of-two", "np.zeros((2, 5, 7, 3), np.uint8)", ("(2, 5, 7, 3)",)),
        ("ambiguous-channels", "np.zeros((3, 4, 3), np.uint8)", ("(3, 4, 3)",)),
        ("float-0-255", "np.full((5, 7, 3), 200.0)", ("200",)),
        ("float-nan", "np.full((5, 7, 3), np.nan)", ("nan",)),
        (
            "float-some-nan",
            "np.where(np.eye(5, 7)[..., None] > 0, np.nan, 0.5).repeat(3, 2)",
            ("nan",),
        ),
        ("uint16", "np.zeros((5, 7, 3), np.uint16)", ("uint16",)),
        ("none", "None", (("None", "shape ()"),)),
        ("png-bytes", "open('a.png', 'rb').read()", (("bytes", "shape ()"),)),
        ("path-missing", "'nope.png'", ("nope.png",)),
    ]
    for name, expr, names in bad:
        case(
            f"api-as-rgb-{name}",
            c,
            api=f"r = as_rgb({expr}); report(shape=list(r.shape))",
            setup=S("images", mkdir("sub")),
            names=names,
        )
    case(
        "api-as-rgb-empty-array",
        c,
        api="r = as_rgb(np.zeros((0, 0, 3), np.uint8)); report(shape=list(r.shape))",
        expect="either",
        names=("(0, 0, 3)",),
    )
    ld = "m = adapt.load('ckpt'); "
    ck = S("images", "ckpt")
    case(
        "api-match-paths",
        c,
        api=ld + "o = m.match('a.png', 'b.png'); k = o['matches']; "
        "report(ok=bool((k[:, 0] < len(o['keypoints0'])).all() and (k[:, 1] < "
        "len(o['keypoints1'])).all()), same=len(k) == len(o['scores']))",
        setup=ck,
        expect="success",
        check=result_is(ok=True, same=True),
    )
    case(
        "api-match-uint8-equals-float",
        c,
        api=ld + "a = as_rgb('a.png'); o1 = m.match(a, 'b.png'); "
        "o2 = m.match(a.astype(np.float32) / 255, 'b.png'); "
        "report(same=torch.equal(o1['matches'], o2['matches']))",
        setup=ck,
        expect="success",
        check=result_is(same=True),
    )
    case(
        "api-match-chw-tensor",
        c,
        api=ld + "t = torch.from_numpy(as_rgb('a.png')).permute(2, 0, 1); "
        "o = m.match(t, 'b.png'); report(n=len(o['matches']))",
        setup=ck,
        expect="success",
    )
    case(
        "api-match-empty-image",
        c,
        api=ld + "o = m.match(np.zeros((0, 0, 3), np.uint8), 'b.png')",
        setup=ck,
        names=("(0, 0, 3)",),
    )
    case(
        "api-match-1x1-image",
        c,
        api=ld + "o = m.match(np.zeros((1, 1, 3), np.uint8), 'b.png'); report(n=len(o['matches']))",
        setup=ck,
        expect="either",
        names=("1",),
    )
    case(
        "api-match-text-file-as-png",
        c,
        api=ld + "o = m.match('notes.png', 'b.png')",
        setup=S("images", "ckpt", write("notes.png", "hello")),
        names=("notes.png",),
    )
    case("api-load-missing", c, api="adapt.load('nope')", names=("nope",))
    case("api-load-an-int", c, api="adapt.load(123)", names=(("int", "123"),))
    case(
        "api-load-device-unknown",
        c,
        api="adapt.load('ckpt', device='tpu')",
        setup=S("ckpt"),
        names=("tpu",),
    )
    case(
        "api-load-unknown-option",
        c,
        api="adapt.load('ckpt', sparkle=1)",
        setup=S("ckpt"),
        names=("sparkle",),
    )
    case(
        "api-load-threshold-text",
        c,
        api="m = adapt.load('ckpt', filter_threshold='high'); m.match('a.png', 'b.png')",
        setup=ck,
        names=("high",),
    )
    case(
        "api-load-card-json-file",
        c,
        api="adapt.load('ckpt/card.json')",
        setup=S("ckpt"),
        expect="either",
        names=("card.json",),
    )
    case(
        "api-load-safetensors-export",
        c,
        api="m = adapt.load('x.safetensors'); report(n=len(m.match('a.png', 'b.png')['matches']))",
        setup=S("images", "export"),
        expect="success",
    )
    case(
        "api-load-truncated-export",
        c,
        api="adapt.load('x.safetensors')",
        setup=S("export", truncate("x.safetensors")),
        names=("x.safetensors",),
    )
    case(
        "api-finetune-meshes-missing",
        c,
        api="adapt.finetune(meshes='nope', out='run')",
        names=("nope",),
    )
    case(
        "api-finetune-unknown-key",
        c,
        api="adapt.finetune(meshes='meshes', out='run', **{'train.stepz': 1})",
        setup=S("meshes"),
        names=("train.stepz",),
    )
    case(
        "api-finetune-section-not-a-mapping",
        c,
        api="adapt.finetune(meshes='meshes', out='run', train=5)",
        setup=S("meshes"),
        names=("train",),
    )


for _fill in (
    _paths,
    _config,
    _meshes,
    _images,
    _photos,
    _checkpoints,
    _resume,
    _numbers,
    _choices,
    _api,
):
    _fill()
_dupes = sorted(n for n, k in Counter(c.name for c in CASES).items() if k > 1)
assert not _dupes, f"case names must be unique: {_dupes}"


# ----------------------------------------------------------------------------- running
def _adapt_command() -> list[str]:
    script = Path(sys.executable).with_name("adapt")
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from adapt.cli import main; sys.exit(main())"]


ADAPT = _adapt_command()


def child_env() -> dict[str, str]:
    """One thread per process (the machine is shared), no GUI backend."""
    return {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "MPLBACKEND": "Agg",
        "PYTHONUNBUFFERED": "1",
        "COLUMNS": "200",
    }


def _digest(p: Path) -> str:
    h = hashlib.sha1()
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def snapshot(root: Path, skip: Sequence[str] = ()) -> dict[str, str]:
    """Every path under ``root`` (relative) -> its sha1, ``dir``, ``link:TARGET`` or ``other``."""
    out: dict[str, str] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            rel = p.relative_to(root).as_posix()
            if any(fnmatch.fnmatch(rel, pat) for pat in skip):
                continue
            try:
                if p.is_symlink():
                    out[rel] = "link:" + os.readlink(p)
                elif p.is_dir():
                    out[rel] = "dir"
                elif p.is_file():
                    out[rel] = _digest(p)
                else:
                    out[rel] = "other"
            except OSError as e:
                out[rel] = f"unreadable:{e.errno}"
    return out


def execute(case: Case, folder: Path, env: dict[str, str]) -> Run:
    """Run ``case`` in ``folder`` (already set up)."""
    if case.argv is not None:
        cmd = [*ADAPT, *case.argv]
    else:
        cmd = [sys.executable, "-c", API_HARNESS, API_PRELUDE + (case.api or "")]
    start = time.monotonic()
    proc = subprocess.Popen(
        cmd,
        cwd=folder,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        encoding="utf-8",
        errors="replace",
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=TIMEOUT_S)
        timed_out = False
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        timed_out = True
    return Run(proc.returncode, out, err, timed_out, [], folder, time.monotonic() - start)


def run_case(case: Case, assets: Assets, root: Path, keep: bool = False) -> dict[str, Any]:
    """Set up, run and classify one case; returns its JSON record."""
    folder = Path(tempfile.mkdtemp(prefix="case-", dir=root))
    record: dict[str, Any] = {
        "name": case.name,
        "category": case.category,
        "command": case.command(),
        "expect": case.expect,
    }
    if keep:
        record["folder"] = str(folder)
    try:
        try:
            cleanup = case.setup(folder, assets) if case.setup else None
        except Exception as e:  # noqa: BLE001 - a battery mistake, reported as such
            if isinstance(e, AssetError):
                raise
            return {
                **record,
                "outcome": "battery_error",
                "why": f"setup failed: {e!r}",
                "rc": None,
                "last_line": "",
                "seconds": 0.0,
            }
        skip = (*ALWAYS_MUTABLE, *case.mutable, ".holder-ready")
        before = snapshot(folder, skip)
        try:
            run = execute(case, folder, child_env())
        finally:
            if callable(cleanup):
                cleanup()
        after = snapshot(folder, skip)
        run.changed = sorted(k for k, v in before.items() if after.get(k) != v)
        outcome, why = classify(case, run)
        return {
            **record,
            "outcome": outcome,
            "why": why,
            "rc": run.rc,
            "last_line": message(run),
            "seconds": round(run.seconds, 1),
        }
    finally:
        if not keep:
            _rmtree(folder)


def _rmtree(folder: Path) -> None:
    for dirpath, dirnames, _ in os.walk(folder):
        for n in dirnames:
            p = Path(dirpath) / n
            if not p.is_symlink():
                p.chmod(0o755)
    shutil.rmtree(folder, ignore_errors=True)


def select(only: Sequence[str] = (), patterns: Sequence[str] = ()) -> list[Case]:
    cases = [c for c in CASES if not only or c.category in only]
    if patterns:
        cases = [c for c in cases if any(fnmatch.fnmatch(c.name, p) for p in patterns)]
    return cases


def summary_table(records: Sequence[dict[str, Any]]) -> str:
    cols = (*OUTCOMES, "battery_error")
    counts = Counter((r["category"], r["outcome"]) for r in records)
    lines = [f"{'category':<12}" + "".join(f"{c:>14}" for c in cols) + f"{'total':>8}"]
    for cat in CATEGORIES:
        n = sum(counts[(cat, o)] for o in cols)
        if n:
            lines.append(
                f"{cat:<12}" + "".join(f"{counts[(cat, o)]:>14}" for o in cols) + f"{n:>8}"
            )
    total = Counter(r["outcome"] for r in records)
    lines.append(f"{'all':<12}" + "".join(f"{total[o]:>14}" for o in cols) + f"{len(records):>8}")
    return "\n".join(lines)


def goal_line(records: Sequence[dict[str, Any]]) -> str:
    total = Counter(r["outcome"] for r in records)
    parts = [f"{total[k]} {k} (at most {v})" for k, v in GOAL.items()]
    met = all(total[k] <= v for k, v in GOAL.items()) and not total["battery_error"]
    return f"goal {'met' if met else 'NOT met'}: " + ", ".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--only",
        action="append",
        choices=list(CATEGORIES),
        default=[],
        help="run only this category (repeatable)",
    )
    ap.add_argument(
        "--case",
        action="append",
        default=[],
        metavar="GLOB",
        help="run only cases whose name matches (repeatable)",
    )
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--out", default=None, help="write every case's record here (JSON)")
    ap.add_argument("--keep", action="store_true", help="keep the case folders (printed)")
    args = ap.parse_args()
    cases = select(args.only, args.case)
    if args.list:
        for c in cases:
            print(f"{c.category:<12} {c.name:<45} {c.expect:<8} {c.command()}")
        print(f"{len(cases)} cases")
        return
    if not cases:
        ap.error("no case matches --only / --case")
    root = Path(tempfile.mkdtemp(prefix="adapt-battery-"))
    (root / "assets").mkdir()
    assets = Assets(root / "assets", child_env())
    start = time.monotonic()
    records = []
    try:
        for i, c in enumerate(cases, 1):
            try:
                rec = run_case(c, assets, root, keep=args.keep)
            except AssetError as e:
                rec = {
                    "name": c.name,
                    "category": c.category,
                    "command": c.command(),
                    "expect": c.expect,
                    "outcome": "battery_error",
                    "why": str(e)[-300:],
                    "rc": None,
                    "last_line": "",
                    "seconds": 0.0,
                }
            records.append(rec)
            print(
                f"[{i:>3}/{len(cases)}] {c.category:<11} {c.name:<45} {rec['outcome']:<13} "
                f"{rec['seconds']:>5.1f} s",
                flush=True,
            )
    finally:
        if not args.keep:
            _rmtree(root)
    elapsed = time.monotonic() - start
    print()
    print(summary_table(records))
    bad = [r for r in records if r["outcome"] != "ok"]
    if bad:
        print(f"\nnot ok ({len(bad)}):")
        for r in bad:
            print(
                f"- {r['name']} [{r['outcome']}: {r['why']}] exit {r['rc']}\n"
                f"    {r['command']}\n    -> {r['last_line'][:300]}"
            )
    print(f"\n{len(records)} cases in {elapsed / 60:.1f} min; {goal_line(records)}")
    if args.out:
        Path(args.out).write_text(
            json.dumps(
                {"seconds": round(elapsed, 1), "cases": records}, indent=1, ensure_ascii=False
            )
            + "\n"
        )
        print(f"records: {args.out}")


if __name__ == "__main__":
    main()
