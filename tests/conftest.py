"""Fixtures shared by the whole suite."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from synth.procedural import write_demo_meshes

#: Real scans for development (../shared/meshes beside the repo); never part of the repo.
SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


@pytest.fixture(scope="session")
def demo_meshes(tmp_path_factory) -> Path:
    """A folder with 4 procedural objects (box, sphere, cylinder, torus; seed 0) in the OBJ +
    MTL + PNG layout: ``<root>/<kind>/<kind>_<i>/model.obj``. Treat it as read-only."""
    root = tmp_path_factory.mktemp("demo_meshes")
    write_demo_meshes(root, n=4, seed=0)
    return root


@pytest.fixture(scope="session")
def shared_meshes() -> Path:
    """``../shared/meshes`` (YCB and GSO scans); skips the test where it is absent."""
    if not SHARED_MESHES.is_dir():
        pytest.skip(f"real meshes not available ({SHARED_MESHES} is absent)")
    return SHARED_MESHES


@pytest.fixture(scope="module")
def single_thread():
    """One torch thread for a module's tests (matching is small; the suite shares 2 cores)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
