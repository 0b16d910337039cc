"""One owner per run folder (adapt.training.lock): a second writer is refused with who holds
it, the lock goes with its process, and a run that fails before its first result leaves no
folder behind."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap

import pytest

from adapt.cli import main
from adapt.training.lock import LOCK_NAME, RunLocked, run_lock

HOLD = textwrap.dedent(
    """
    import sys
    from adapt.training.lock import run_lock
    with run_lock(sys.argv[1]):
        print("held", flush=True)
        sys.stdin.readline()
    """
)


@pytest.fixture()
def held(tmp_path):
    """A folder whose lock another process holds until the test ends."""
    folder = tmp_path / "run"
    child = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert child.stdout.readline().strip() == "held"
    yield folder, child
    child.stdin.close()
    child.wait(timeout=30)


def test_a_second_writer_is_refused_naming_the_holder(held):
    folder, child = held
    with pytest.raises(RunLocked) as e:
        with run_lock(folder):
            pass
    message = str(e.value)
    assert f"pid {child.pid} on {socket.gethostname()} since" in message
    assert f"remove {folder / LOCK_NAME}" in message
    child.stdin.close()
    child.wait(timeout=30)
    with run_lock(folder):  # released with its process
        pass


def test_the_lock_is_reentrant_in_one_process(tmp_path):
    with run_lock(tmp_path / "r"):
        with run_lock(tmp_path / "r"):  # a job that runs another job on its folder
            assert str(os.getpid()) in (tmp_path / "r" / LOCK_NAME).read_text()


def test_a_run_that_fails_before_its_first_result_leaves_no_folder(tmp_path):
    with pytest.raises(ValueError):
        with run_lock(tmp_path / "new"):
            raise ValueError("bad input found late")
    assert not (tmp_path / "new").exists()
    (tmp_path / "old").mkdir()
    with pytest.raises(ValueError):
        with run_lock(tmp_path / "old"):
            raise ValueError
    assert (tmp_path / "old").is_dir()  # not ours to remove
    with pytest.raises(ValueError):
        with run_lock(tmp_path / "partial"):
            (tmp_path / "partial" / "metrics.jsonl").write_text("{}\n")
            raise ValueError
    assert (tmp_path / "partial" / "metrics.jsonl").is_file()  # a result is kept


def test_finetune_into_a_folder_in_use_is_refused(held, demo_meshes, capsys):
    folder, child = held
    args = [
        "finetune",
        "--quiet",
        "--meshes",
        str(demo_meshes),
        "--out",
        str(folder),
        "data.instances=1",
        "data.val_instances=0",
        f"data.cache_dir={folder}-cache",
    ]
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2 and f"--out {folder} is in use by pid {child.pid}" in err
    assert sorted(p.name for p in folder.iterdir()) == [LOCK_NAME]  # nothing written beside it
