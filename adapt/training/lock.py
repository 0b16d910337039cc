"""One owner per run folder: an exclusive lock on ``--out`` while a command writes into it.

Two ``adapt finetune`` into one ``--out`` at once would each write their own weights, metrics
and pointer beside the other's. Every command that writes a run (finetune, pretrain,
confidence, eval, and each fine-tune of a sweep) holds :func:`run_lock` on its folder; a second
one fails at once with who holds it. The lock is an OS file lock (``flock``), released when its
process ends however it ends, so a crashed run leaves nothing to clean up on the same machine;
the holder's description (pid, host, start, command) is kept in the lock file for the message.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import shutil
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

#: The lock file inside a run folder.
LOCK_NAME = ".run.lock"

#: Folders this process holds (a job that calls another job on its folder does not lock out
#: itself: a sweep's fine-tune runs the fine-tuning job under the sweep's lock).
_held: set[Path] = set()


class RunLocked(RuntimeError):
    """Another process writes into the run folder."""


def holder_text(path: Path) -> str:
    """The holder recorded in the lock file ``path``, as words."""
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return "another process"
    if not isinstance(info, dict) or "pid" not in info:
        return "another process"
    return (
        f"pid {info.get('pid')} on {info.get('host', '?')} since {info.get('started', '?')} "
        f"({info.get('command', '?')})"
    )


@contextlib.contextmanager
def run_lock(folder: str | Path, what: str = "--out") -> Iterator[Path]:
    """Hold the run folder ``folder`` (created if needed) for this process.

    A folder that this call created and that holds nothing but the lock when the block fails is
    removed again, so a run that fails before its first result leaves no empty ``--out``.

    Raises:
        RunLocked: another process holds it; the message names the holder and what to do.
    """
    folder = Path(folder)
    key = folder.resolve()
    if key in _held:
        yield folder
        return
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    f = open(path, "a+")  # noqa: SIM115 - held for the block
    try:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            raise RunLocked(
                f"{what} {folder} is in use by {holder_text(path)}. Wait for it to finish or "
                f"choose another {what}; if that process is gone (a folder shared with another "
                f"machine), remove {path}"
            ) from e
        f.seek(0)
        f.truncate()
        f.write(json.dumps({
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "command": " ".join(["adapt", *sys.argv[1:]])[:300],
        }))  # fmt: skip
        f.flush()
        _held.add(key)
        ok = False
        try:
            yield folder
            ok = True
        finally:
            _held.discard(key)
            f.seek(0)
            f.truncate()
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
            if not ok and created and [p.name for p in folder.iterdir()] == [LOCK_NAME]:
                f.close()
                shutil.rmtree(folder, ignore_errors=True)
    finally:
        f.close()
