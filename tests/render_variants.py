"""One procedural object rendered under several render settings, and the check that two of
those renders hold the same pixels (for switches that must draw nothing when off)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from synth.dataset import PairDataset, read_image
from synth.pipeline import normalise_render_conf, run_render


def render_variants(demo_meshes: Path, root: Path, confs: dict[str, dict]) -> dict[str, dict]:
    """Render the first demo object into ``root/<name>`` for each of ``confs`` (render
    sections, normalised here and returned)."""
    meshes = root / "meshes"
    folder = sorted(p.parent for p in Path(demo_meshes).rglob("model.obj"))[0]
    shutil.copytree(folder, meshes / folder.relative_to(demo_meshes))
    normalised = {name: normalise_render_conf(conf) for name, conf in confs.items()}
    for name, conf in normalised.items():
        run_render(meshes, root / name, conf, progress=False)
    return normalised


def assert_same_pixels(a: Path, b: Path) -> None:
    """The two datasets hold the same pairs, images and (empty) ``extra`` records."""
    da, db = PairDataset(a), PairDataset(b)
    assert len(da) == len(db) > 0
    for ra, rb in zip(da.records, db.records):
        assert ra.extra == rb.extra == {}
        for v in (0, 1):
            ia, ib = read_image(a / ra.files[f"image{v}"]), read_image(b / rb.files[f"image{v}"])
            assert np.array_equal(ia, ib)
