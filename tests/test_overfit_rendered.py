"""Each matcher overfits one *rendered* pair: loss falls and the depth-GT matches come back."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from adapt.models import get_matcher
from adapt.pairs.rendered import FrozenFeatures, MatchingPairs, collate
from synth.dataset import PairDataset
from synth.pipeline import run_render

OVERFIT = {
    "omniglue": ({"size": "cpu-small", "guidance": "none", "sinkhorn_iters": 20}, 200, 1e-3),
    "superglue": ({"size": "cpu-small", "sinkhorn_iters": 20}, 200, 1e-3),
    "lightglue": ({"features": "aliked"}, 60, 1e-4),
}


@pytest.fixture(scope="module")
def rendered_batch(demo_meshes, tmp_path_factory) -> dict[str, torch.Tensor]:
    tmp = tmp_path_factory.mktemp("overfit")
    box = next(p.parent for p in sorted(Path(demo_meshes).rglob("model.obj")))
    shutil.copytree(box, tmp / "meshes" / box.name)
    conf = {
        "pairs_per_mesh": 1,
        "camera": {"width": 192, "height": 144, "baseline": [15, 30]},
        "min_correspondences": 500,
    }
    run_render(tmp / "meshes", tmp / "pairs", conf, progress=False)
    feats = FrozenFeatures(
        {"extractor": {"name": "aliked", "max_keypoints": 64}, "cache_dir": None}
    )
    pairs = MatchingPairs([PairDataset(tmp / "pairs")], feats)
    batch = collate([pairs[0]])
    assert (batch["gt_matches0"] >= 0).sum() >= 15, "the rendered pair has too few GT matches"
    return batch


def precision_recall(m0: torch.Tensor, gt: torch.Tensor) -> tuple[float, float]:
    judged = (m0 >= 0) & (gt != -2)  # predictions on ignored keypoints are not judged
    correct = ((m0 == gt) & (gt >= 0)).sum().item()
    return correct / max(judged.sum().item(), 1), correct / max((gt >= 0).sum().item(), 1)


@pytest.fixture
def one_thread():
    """Tiny models: one thread avoids OpenMP spinning on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("name", list(OVERFIT))
def test_overfit_rendered_pair(rendered_batch, one_thread, name):
    conf, steps, lr = OVERFIT[name]
    torch.manual_seed(0)
    model = get_matcher(name, conf).train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    data = rendered_batch
    gt = data["gt_matches0"][0]
    first = None
    for step in range(steps):
        loss = model.loss(model(data), data)["total"].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = loss.item() if first is None else first
        if step % 10 == 9 and loss.item() < 0.2 * first:
            break
    model.eval()
    with torch.no_grad():
        out = model(data)
        final = model.loss(out, data)["total"].item()
    precision, recall = precision_recall(out["matches0"][0], gt)
    assert final < 0.3 * first, (first, final)
    assert precision >= 0.9 and recall >= 0.9, (precision, recall)
    assert np.isfinite(final)
