"""Checks of the paths that commands write to, run before any long work.

Every command (render, finetune, eval, sweep, pretrain, match) names its outputs with a flag or
a config key; :func:`check_output_dir` and :func:`check_output_file` say in one line, naming that
flag or key, why a path cannot be written (under a file, is a file, read-only, a virtual file
system such as ``/proc``) and leave nothing behind. :func:`write_failure` turns an ``OSError``
met while writing (a full disk, above all) into a message with the next step.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from pathlib import Path

#: errno values that mean "the disk (or the user's quota) is full".
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


class OutputPathError(ValueError):
    """An output path that cannot be written: bad input, found before the work starts."""


class WriteFailed(RuntimeError):
    """Writing results failed during the run (a full disk, a vanished folder)."""


def _existing_ancestor(path: Path) -> Path:
    p = path
    while not p.exists() and not p.is_symlink() and p != p.parent:
        p = p.parent
    return p


def check_output_dir(path: str | Path, what: str = "--out", create: bool = False) -> Path:
    """Check that ``path`` is, or can be created as, a writable folder; create nothing.

    The folders that a test write needs are created and removed again, so a command that fails
    later on another check leaves no empty output folder behind. ``create=True`` keeps them,
    for a caller that writes into the folder next: two such processes starting at once (shards
    of one render) then cannot remove the folder under each other's test write.

    Raises:
        OutputPathError: naming ``what`` (the flag or key), the path, the reason and a fix.
    """
    path = Path(path).expanduser()
    if path.exists() and not path.is_dir():
        raise OutputPathError(
            f"{what} {path} is a file, not a folder. Choose another {what} or remove the file"
        )
    base = _existing_ancestor(path)
    if base.exists() and not base.is_dir():
        raise OutputPathError(
            f"{what} {path} lies under {base}, which is a file. Choose a {what} outside it"
        )
    created: list[Path] = []
    try:
        p = path
        missing = []
        while not p.exists():
            missing.append(p)
            p = p.parent
        for folder in reversed(missing):
            folder.mkdir()
            created.append(folder)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        reason = _reason(e)
        if e.errno == errno.ENOENT:  # the parent exists but takes no new entries (/proc, /sys)
            reason = f"{base} does not accept new files or folders"
        raise OutputPathError(
            f"cannot write to {what} {path} ({reason}). Choose a {what} in a folder you can "
            "write to"
        ) from e
    finally:
        for folder in reversed(created if not create else []):
            try:
                folder.rmdir()
            except OSError:
                pass
    return path


#: Files that make a folder a run or a dataset, whose files no output may replace.
OWNED_FOLDER_MARKERS = {
    "checkpoint.json": "checkpoint",
    "card.json": "checkpoint",
    "dataset.json": "rendered dataset",
}


def owning_folder(path: str | Path, itself: bool = False) -> tuple[Path, str] | None:
    """The checkpoint or dataset folder (and its kind) that ``path`` lies in, if any: the
    nearest folder above it (or, with ``itself``, ``path`` itself) that holds one of
    :data:`OWNED_FOLDER_MARKERS`."""
    p = Path(path).expanduser().resolve()
    for folder in [p, *p.parents] if itself else p.parents:
        for marker, kind in OWNED_FOLDER_MARKERS.items():
            if (folder / marker).is_file():
                return folder, kind
    return None


def check_not_owned(path: str | Path, what: str = "--out") -> Path:
    """Check that the output folder ``path`` neither is nor lies in a checkpoint or dataset
    folder (:func:`owning_folder`): a command's results never mix with a run's own files.

    Raises:
        OutputPathError: naming ``what``, the owning folder and its kind.
    """
    p = Path(path).expanduser()
    owner = owning_folder(p, itself=True)
    if owner is not None:
        inside = "is" if owner[0] == p.resolve() else "lies in"
        raise OutputPathError(
            f"{what} {path} {inside} the {owner[1]} folder {owner[0]}; its results would mix "
            f"with that folder's own files. Choose a {what} outside it"
        )
    return p


def check_output_file(path: str | Path, what: str = "--out", inputs=()) -> Path:
    """Check that the file ``path`` can be written (its folder by :func:`check_output_dir`),
    is none of the command's ``inputs`` and does not lie in a checkpoint or dataset folder
    (:func:`owning_folder`): an output never replaces an input or another run's file."""
    path = Path(path).expanduser()
    if path.is_dir():
        raise OutputPathError(
            f"{what} {path} is a folder; name a file in it, e.g. {path / 'matches.png'}"
        )
    for given in inputs:
        if Path(given).expanduser().resolve() == path.resolve():
            raise OutputPathError(
                f"{what} {path} is also an input of this command ({given}); writing it would "
                f"replace that input. Choose another {what}"
            )
    owner = owning_folder(path)
    if owner is not None:
        raise OutputPathError(
            f"{what} {path} lies in the {owner[1]} folder {owner[0]}, whose files it could "
            f"replace. Choose a path outside it"
        )
    check_output_dir(path.parent if str(path.parent) else Path("."), what=f"the folder of {what}")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputPathError(f"{what} {path} exists and is read-only. Choose another {what}")
    return path


def write_failure(e: OSError, where: str | Path, resume_hint: str) -> WriteFailed:
    """A :class:`WriteFailed` for an ``OSError`` met while writing into ``where``.

    ``resume_hint`` is the next step once the cause is fixed (e.g. "rerun the same command: the
    finished pairs are kept").
    """
    target = e.filename or where
    if e.errno in _DISK_FULL:
        free = _free_mb(where)
        return WriteFailed(
            f"the disk is full ({free} MB free) while writing {target}. Free space, then "
            f"{resume_hint}"
        )
    return WriteFailed(f"cannot write {target} ({_reason(e)}). Fix the cause, then {resume_hint}")


def _free_mb(where: str | Path) -> str:
    try:
        return f"{shutil.disk_usage(_existing_ancestor(Path(where))).free / 2**20:.0f}"
    except OSError:
        return "?"


def _reason(e: OSError) -> str:
    return e.strerror or type(e).__name__
