"""Atomic, resumable checkpoints and the model card.

Layout of a training folder (``out_dir``)::

    checkpoint.json                  the pointer: names the files of the latest complete checkpoint
    checkpoints/
        last-00000200-<tag>.safetensors    model state_dict at step 200
        state-00000200-<tag>.pt            trainer state at step 200 (see below)
        best-00000150-<tag>.safetensors    model state_dict at the best validation so far
        validated-00000200-<tag>.safetensors   with train.keep_validated: the weights of every
                                           validated step (the pointer's ``validated``)
    last.safetensors                 = the pointer's ``last``  (hard link, or copy)
    best.safetensors                 = the pointer's ``best``
    trainer_state.pt                 = the pointer's ``state``
    card.json                        the caller's card + steps, metrics, time, git commit, conf
    metrics.jsonl, metrics.csv       written by the engine

A checkpoint is written as new, uniquely named files in ``checkpoints/`` (each one: temp file in
the same folder, fsync, ``os.replace``, fsync of the folder); then ``checkpoint.json`` is replaced
the same way; that replacement is the commit point. Only after it are the top-level copies
refreshed and the files of the previous checkpoint deleted. A kill at any moment therefore leaves
``checkpoint.json`` naming a complete set of files; the top-level files are each complete too
(each is replaced atomically), but between two replacements they may belong to different steps,
so resuming always goes through the pointer.

The trainer state (``trainer_state.pt``, read with ``torch.load(weights_only=True)``) holds the
optimizer, scheduler and GradScaler state dicts, the step, the RNG states (torch CPU/CUDA, numpy,
python; one set per rank), the best metric, the L2-SP anchor weights and the trainer conf.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import pickle
import shutil
import subprocess
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

log = logging.getLogger(__name__)

POINTER = "checkpoint.json"
SUBDIR = "checkpoints"
LAST = "last.safetensors"
BEST = "best.safetensors"
STATE = "trainer_state.pt"
CARD = "card.json"
FORMAT = 1


class CheckpointError(RuntimeError):
    """A checkpoint folder is missing files, inconsistent or unreadable."""


class WeightsError(RuntimeError):
    """A weights file does not fit the model (missing/unexpected keys, other shapes)."""


# ----------------------------------------------------------------------------- atomic files
def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    """Make a rename in ``path`` durable (ignored where directories cannot be opened)."""
    try:
        _fsync_path(path)
    except OSError:
        pass


def atomic_write(
    path: str | Path, write: Callable[[Path], None], sync_dir: bool = True, fsync: bool = True
) -> Path:
    """``write(tmp)`` a temp file next to ``path``, fsync it, then ``os.replace`` it onto ``path``.

    Readers see either the old or the new file, never a partial one; on error the temp file is
    removed and the old file is untouched. ``sync_dir=False`` leaves the fsync of the folder
    (which makes the rename durable) to the caller, to do once for several files;
    ``fsync=False`` skips both fsyncs (still atomic, not durable: for logs).
    """
    path = Path(path)
    tmp = _tmp_name(path)
    try:
        write(tmp)
        if fsync:
            _fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if sync_dir and fsync:
        fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | Path, text: str, sync_dir: bool = True) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text), sync_dir)


def to_jsonable(obj: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays to Python, tuples to lists, non-finite floats to
    ``None``, dict keys to ``str``."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def atomic_write_json(path: str | Path, obj: Any, sync_dir: bool = True) -> Path:
    """``obj`` as JSON (NaN / inf as null: a validation with no matches has no precision)."""
    text = json.dumps(to_jsonable(obj), indent=2, default=str, allow_nan=False) + "\n"
    return atomic_write_text(path, text, sync_dir)


def atomic_torch_save(path: str | Path, obj: Any, sync_dir: bool = True) -> Path:
    return atomic_write(path, lambda tmp: torch.save(obj, tmp), sync_dir)


def _link_or_copy(src: Path, dst: Path, sync_dir: bool = True) -> Path:
    """``dst`` atomically becomes a hard link of ``src`` (a copy where links are not possible)."""
    tmp = _tmp_name(dst)
    try:
        tmp.unlink(missing_ok=True)
        try:
            os.link(src, tmp)  # same inode: its data is already on disk
        except OSError:
            shutil.copyfile(src, tmp)
            _fsync_path(tmp)
        os.replace(tmp, dst)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if sync_dir:
        fsync_dir(dst.parent)
    return dst


def tensors_for_save(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """CPU, contiguous, non-aliasing tensors (what ``safetensors.save_file`` accepts)."""
    out = {k: v.detach().to("cpu").contiguous() for k, v in state_dict.items()}
    count: dict[int, int] = {}
    for t in out.values():
        if t.numel():
            ptr = t.untyped_storage().data_ptr()
            count[ptr] = count.get(ptr, 0) + 1
    # tied weights share memory, which safetensors refuses: give each its own copy
    return {
        k: t.clone() if t.numel() and count[t.untyped_storage().data_ptr()] > 1 else t
        for k, t in out.items()
    }


def save_weights(
    path: str | Path,
    state_dict: Mapping[str, torch.Tensor],
    metadata: dict | None = None,
    sync_dir: bool = True,
) -> Path:
    """Atomically write a model ``state_dict`` as .safetensors (metadata values become str)."""
    tensors = tensors_for_save(state_dict)
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}

    def write(tmp: Path) -> None:
        save_file(tensors, str(tmp), metadata=meta)
        os.chmod(tmp, 0o666 & ~_umask())  # safetensors creates 0600 files; use the usual mode

    return atomic_write(path, write, sync_dir)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# ----------------------------------------------------------------------------- checkpoints
def read_pointer(out_dir: str | Path) -> dict | None:
    """The content of ``out_dir/checkpoint.json``, or None if there is no checkpoint yet."""
    p = Path(out_dir) / POINTER
    if not p.is_file():
        return None
    try:
        ptr = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(
            f"{p} is unreadable ({e}); it is only ever replaced atomically, so "
            "the file was changed by something else"
        ) from e
    for key in ("step", "last", "state"):
        if key not in ptr:
            raise CheckpointError(f"{p} lacks '{key}': not a checkpoint pointer of this trainer")
    return ptr


def save_checkpoint(
    out_dir: str | Path,
    step: int,
    model_state: Mapping[str, torch.Tensor],
    trainer_state: dict,
    best_improved: bool,
    extra: dict | None = None,
    keep_validated: bool = False,
) -> dict:
    """Write one complete checkpoint at ``step`` and commit it by replacing the pointer.

    ``best_improved``: the weights of this step become ``best`` too (a hard link of ``last``);
    otherwise ``best`` stays the previous checkpoint's. ``extra`` is merged into the pointer
    (e.g. best metric and value). ``keep_validated``: these weights were validated and are
    kept for good (``validated-<step>-<tag>``, listed in the pointer's ``validated``
    ``{step: file}``), so that another validation rule can choose among all of them later
    without training again. Returns the new pointer.
    """
    out_dir = Path(out_dir)
    ck = out_dir / SUBDIR
    prev = read_pointer(out_dir)
    tag = os.urandom(3).hex()
    stem = f"{step:08d}-{tag}"

    last = ck / f"last-{stem}.safetensors"
    state = ck / f"state-{stem}.pt"
    validated_file = ck / f"validated-{stem}.safetensors"
    try:
        ck.mkdir(parents=True, exist_ok=True)
        save_weights(last, model_state, {"step": step, "format": "pt"}, sync_dir=False)
        if keep_validated:
            _link_or_copy(last, validated_file, sync_dir=False)
        if best_improved:
            best: Path | None = ck / f"best-{stem}.safetensors"
            _link_or_copy(last, best, sync_dir=False)
        elif prev is not None and prev.get("best"):
            best = out_dir / prev["best"]
        else:
            best = None
        atomic_torch_save(state, trainer_state, sync_dir=False)
        fsync_dir(ck)
    except (OSError, RuntimeError, SafetensorError) as e:  # torch: "unexpected pos" if full
        for f in (last, state, validated_file, ck / f"best-{stem}.safetensors"):
            f.unlink(missing_ok=True)
        free = shutil.disk_usage(out_dir).free / 2**20 if out_dir.is_dir() else float("nan")
        kept = f"the checkpoint of step {prev['step']} is intact" if prev else "none was kept"
        raise CheckpointError(
            f"cannot write the checkpoint of step {step} into {ck} ({e}; {free:.0f} MB free, "
            f"is the disk full?); {kept}. Free space, then rerun with --resume"
        ) from e

    pointer = {
        "format": FORMAT,
        "step": int(step),
        "last": last.relative_to(out_dir).as_posix(),
        "state": state.relative_to(out_dir).as_posix(),
        "best": best.relative_to(out_dir).as_posix() if best is not None else None,
        **(extra or {}),
    }
    validated = dict((prev or {}).get("validated") or {})
    if keep_validated:
        validated[str(int(step))] = validated_file.relative_to(out_dir).as_posix()
    if validated:
        pointer["validated"] = validated
    if prev is not None:
        # The previous checkpoint stays until this one has been read back by a resume: if
        # this one turns out unreadable, --resume falls back to it.
        pointer["previous"] = {k: prev[k] for k in ("step", "last", "state")}
    atomic_write_json(out_dir / POINTER, pointer)  # <- commit point

    refresh_views(out_dir, pointer)
    prune(out_dir, pointer)
    return pointer


def refresh_views(out_dir: str | Path, pointer: dict | None = None) -> None:
    """Make the top-level ``last`` / ``best`` / ``trainer_state`` files the pointer's files.

    Called after each commit, and when a run is resumed (a kill between the commit and this
    refresh leaves them one checkpoint behind).
    """
    out_dir = Path(out_dir)
    pointer = read_pointer(out_dir) if pointer is None else pointer
    if pointer is None:
        return
    changed = False
    for key, name in (("last", LAST), ("best", BEST), ("state", STATE)):
        if not pointer.get(key):
            continue
        src, dst = out_dir / pointer[key], out_dir / name
        if not src.is_file():
            continue
        try:
            if dst.exists() and os.path.samefile(src, dst):
                continue
        except OSError:
            pass
        _link_or_copy(src, dst, sync_dir=False)
        changed = True
    if changed:
        fsync_dir(out_dir)


def point_best_at(out_dir: str | Path, step: int) -> dict:
    """Make the kept weights of validated ``step`` the checkpoint's ``best`` (the pointer's
    ``validated`` files, see ``keep_validated`` of :func:`save_checkpoint`); returns the new
    pointer. Used when another rule chooses ``best`` among them.

    Raises:
        CheckpointError: no checkpoint, or no kept weights of that step.
    """
    out_dir = Path(out_dir)
    pointer = read_pointer(out_dir)
    kept = ((pointer or {}).get("validated") or {}).get(str(int(step)))
    if pointer is None or kept is None or not (out_dir / kept).is_file():
        raise CheckpointError(
            f"{out_dir} keeps no weights of validated step {step} (train.keep_validated was "
            "off, or the file is gone), so best cannot point at it"
        )
    pointer = {**pointer, "best": kept}
    atomic_write_json(out_dir / POINTER, pointer)
    refresh_views(out_dir, pointer)
    prune(out_dir, pointer)
    return pointer


def prune(out_dir: str | Path, pointer: dict | None = None) -> None:
    """Delete files in ``checkpoints/`` that ``pointer`` does not name, and stale temp files."""
    out_dir = Path(out_dir)
    pointer = read_pointer(out_dir) if pointer is None else pointer
    keep = {pointer[k] for k in ("last", "state", "best") if pointer and pointer.get(k)}
    keep |= set(((pointer or {}).get("validated") or {}).values())
    previous = (pointer or {}).get("previous") or {}
    keep |= {previous[k] for k in ("last", "state") if previous.get(k)}
    ck = out_dir / SUBDIR
    if ck.is_dir():
        for f in ck.iterdir():
            if f.is_file() and f.relative_to(out_dir).as_posix() not in keep:
                f.unlink(missing_ok=True)
    for name in (POINTER, LAST, BEST, STATE, CARD):
        for f in out_dir.glob(f".{name}.tmp-*"):
            f.unlink(missing_ok=True)


def load_checkpoint(
    out_dir: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[dict, dict[str, torch.Tensor], dict] | None:
    """``(pointer, model_state, trainer_state)`` of the latest complete checkpoint, or None.

    When the latest checkpoint's files are unreadable (damaged on disk), the previous one that
    the pointer keeps is loaded instead, with a warning.
    """
    out_dir = Path(out_dir)
    ptr = read_pointer(out_dir)
    if ptr is None:
        return None
    try:
        return _load_pointed(out_dir, ptr, map_location)
    except CheckpointError as e:
        previous = ptr.get("previous")
        if not previous:
            raise CheckpointError(
                f"{e}. No earlier checkpoint is kept: start again into a new --out (or remove "
                f"{out_dir}) without --resume"
            ) from e
        try:
            loaded = _load_pointed(out_dir, {**ptr, **previous}, map_location)
        except CheckpointError as e2:
            raise CheckpointError(
                f"{e}; the previous one is unreadable too ({e2}). Start again into a new --out "
                "without --resume"
            ) from e2
        log.warning("%s; resuming from the previous checkpoint (step %s) instead", e,
                    previous["step"])  # fmt: skip
        return loaded


def _load_pointed(
    out_dir: Path, ptr: dict, map_location: str | torch.device
) -> tuple[dict, dict[str, torch.Tensor], dict]:
    files = {k: out_dir / ptr[k] for k in ("last", "state")}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise CheckpointError(
            f"{out_dir / POINTER} names files that do not exist: {', '.join(missing)} "
            "(were files deleted by hand?)"
        )
    try:
        model_state = load_file(str(files["last"]))
        state = torch.load(files["state"], map_location=map_location, weights_only=True)
    except (SafetensorError, RuntimeError, OSError, EOFError, pickle.UnpicklingError) as e:
        raise CheckpointError(
            f"checkpoint at step {ptr['step']} in {out_dir} is unreadable: {e}"
        ) from e
    if int(state.get("step", -1)) != int(ptr["step"]):
        raise CheckpointError(
            f"{files['state']} is at step {state.get('step')} but {POINTER} says {ptr['step']}"
        )
    return ptr, model_state, state


# ----------------------------------------------------------------------------- weights & card
def load_weights(
    path: str | Path, model: torch.nn.Module, strict: bool = True
) -> dict[str, list[str]]:
    """Load a .safetensors state dict into ``model``.

    Keys all prefixed with ``module.`` (saved from a DDP wrapper) are accepted. Shape mismatches
    are always an error; missing or unexpected keys are an error when ``strict``. Returns
    ``{"missing": [...], "unexpected": [...]}``.

    Raises:
        FileNotFoundError: no such file.
        WeightsError: the weights do not fit the model; the message lists the offending keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    try:
        sd = load_file(str(path))
    except SafetensorError as e:
        raise WeightsError(f"{path} is not a readable .safetensors file: {e}") from e
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module.") :]: v for k, v in sd.items()}
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [
        f"{k}: file {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
        for k in sd
        if k in own and tuple(sd[k].shape) != tuple(own[k].shape)
    ]

    def listing(title: str, items: list[str]) -> str:
        more = f" (+{len(items) - 10} more)" if len(items) > 10 else ""
        return f"\n  {title} ({len(items)}): " + ", ".join(items[:10]) + more

    if shapes or (strict and (missing or unexpected)):
        msg = f"weights in {path} do not fit {type(model).__name__}:"
        if shapes:
            msg += listing("shape mismatches", shapes)
        if missing:
            msg += listing("missing in file", missing)
        if unexpected:
            msg += listing("unexpected in file", unexpected)
        if not shapes:
            msg += "\n  (pass strict=False to load the matching keys only)"
        else:
            msg += "\n  (is the model built with the same config as the one that was trained?)"
        raise WeightsError(msg)
    model.load_state_dict({k: v for k, v in sd.items() if k in own}, strict=False)
    return {"missing": missing, "unexpected": unexpected}


class CardError(ValueError):
    """A checkpoint's ``card.json`` is broken (bad input: named with its file)."""


def read_card(path: str | Path) -> dict:
    """The ``card.json`` of a training folder (or the card file itself)."""
    p = Path(path)
    if p.is_dir():
        p = p / CARD
    if not p.is_file():
        raise FileNotFoundError(f"no model card at {p} (is it a training output folder?)")
    try:
        card = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CardError(f"{p} is not a readable card ({e}); restore it or retrain") from e
    if not isinstance(card, dict):
        raise CardError(f"{p} is not a card (a JSON object expected); restore it or retrain")
    return card


def write_card(out_dir: str | Path, card: Mapping[str, Any]) -> Path:
    return atomic_write_json(Path(out_dir) / CARD, dict(card))


def git_info(path: str | Path | None = None) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the git checkout holding ``path``
    (default: this package's); looked up once per process and folder."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    return dict(_git_info(str(where)))


@functools.lru_cache(maxsize=8)
def _git_info(where: str) -> dict[str, Any]:
    info: dict[str, Any] = {"commit": None, "dirty": None}
    try:
        r = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=10, check=False,
        )  # fmt: skip
        if r.returncode != 0:
            return info
        info["commit"] = r.stdout.strip()
        r = subprocess.run(
            ["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10, check=False,
        )  # fmt: skip
        if r.returncode == 0:
            info["dirty"] = bool(r.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return info
