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


#: A fine-tuning run of seconds: 1 training + 1 validation object, 2 steps (dotted overrides).
TINY_FINETUNE = {
    "data.instances": 1, "data.val_instances": 1, "data.pairs.easy": 1, "data.pairs.hard": 1,
    "data.val_pairs.easy": 1, "data.val_pairs.hard": 0, "render.camera.width": 192,
    "render.camera.height": 144, "render.min_correspondences": 300,
    "features.extractor.max_keypoints": 96, "data.train_keypoints": 64, "train.steps": 2,
    "train.batch_size": 2, "train.val_every": 2, "train.num_workers": 0,
}  # fmt: skip


@pytest.fixture(scope="session")
def tiny_finetune(demo_meshes, tmp_path_factory) -> tuple[Path, Path, dict, dict]:
    """``(checkpoint folder, cache folder, summary, overrides)`` of ``adapt.finetune`` with
    :data:`TINY_FINETUNE` on :func:`demo_meshes` (LightGlue, quick recipe)."""
    import adapt

    tmp = tmp_path_factory.mktemp("tiny_finetune")
    overrides = {**TINY_FINETUNE, "data.cache_dir": str(tmp / "cache")}
    summary = adapt.finetune(meshes=demo_meshes, out=tmp / "ckpt", progress=False, **overrides)
    return tmp / "ckpt", tmp / "cache", summary, dict(TINY_FINETUNE)
