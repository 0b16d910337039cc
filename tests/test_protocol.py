"""The evaluation protocol: a stable hash, named differences, and the refusals of `adapt compare`
and `adapt report` when results were scored differently."""

from __future__ import annotations

import json

import pytest

from adapt.cli import main
from adapt.core.protocol import (
    Protocol,
    ProtocolMismatch,
    make_protocol,
    protocol_differences,
    require_same_protocol,
    scored_pairs_spec,
)
from adapt.jobs.evaluate import RESULTS_FORMAT as EVAL_FORMAT
from adapt.studies.compare import CompareError, compare_runs, load_runs

FEATURES = {"extractor": {"name": "aliked", "model": "aliked-n16", "max_keypoints": 512,
                          "device": "cpu"}, "guidance": {"name": "none"}}  # fmt: skip
POSE = {"backend": "opencv", "ransac_th_px": 1.0, "seed": 0}
LABELS = {"pos_th": 3.0, "neg_th": 5.0}
TEST = scored_pairs_spec(
    {"camera": {"width": 640}, "platform": "osmesa"}, ["easy", "hard"], 10, 2000
)


def _lightglue(threshold: float, adaptive: bool = False) -> Protocol:
    conf = {"filter_threshold": threshold, "depth_confidence": 0.95 if adaptive else -1,
            "width_confidence": 0.99 if adaptive else -1}  # fmt: skip
    return make_protocol(FEATURES, "lightglue", conf, POSE, "opencv-4.10 USAC_MAGSAC", LABELS, TEST)


def test_hash_is_stable_and_ignores_where_things_run():
    a = _lightglue(0.02)
    moved = {**FEATURES, "extractor": {**FEATURES["extractor"], "device": "cuda"}}
    b = make_protocol(moved, "lightglue", {"filter_threshold": 0.02, "depth_confidence": -1,
                      "width_confidence": -1}, POSE, "opencv-4.10 USAC_MAGSAC", LABELS,
                      scored_pairs_spec({"camera": {"width": 640}, "platform": "egl"},
                                    ["easy", "hard"], 10, 2000))  # fmt: skip
    assert a == b and a.hash() == b.hash()
    assert Protocol.from_json(json.loads(json.dumps(a.to_json()))).hash() == a.hash()
    assert _lightglue(0.1).hash() != a.hash()
    assert a.test_set["seed_scheme"] == 2


def test_differences_name_the_fields():
    diffs = protocol_differences(_lightglue(0.02), _lightglue(0.1, adaptive=True))
    assert any(d.startswith("operating_point.match_threshold: 0.02 vs 0.1") for d in diffs)
    assert any(d.startswith("operating_point.depth_confidence") for d in diffs)
    assert protocol_differences(_lightglue(0.02), _lightglue(0.1), allow=["operating_point"]) == []
    with pytest.raises(ProtocolMismatch, match="match_threshold"):
        require_same_protocol({"tuned": _lightglue(0.02), "zero": _lightglue(0.1)})


def test_pose_backend_is_the_one_that_ran():
    p = make_protocol(FEATURES, "superglue", {"filter_threshold": 0.2}, {**POSE, "backend": "auto"},
                      "poselib-2.0", LABELS, TEST)  # fmt: skip
    assert p.pose["backend"] == "poselib-2.0"
    assert "depth_confidence" not in p.operating_point


def _write_eval(folder, protocol: Protocol) -> str:
    folder.mkdir(parents=True)
    rows = [{"subset": "easy", "pair_id": f"a/{i:04d}", "mesh_id": "a", "rot_err": 1.0 + i,
             "failed": False, "n_predicted": 10, "n_correct": 5} for i in range(4)]  # fmt: skip
    results = {"format": EVAL_FORMAT, "protocol": protocol.to_json(), "pairs": rows,
               "config": {}, "estimator": protocol.pose["backend"]}  # fmt: skip
    (folder / "results.json").write_text(json.dumps(results))
    return str(folder)


def test_compare_refuses_other_thresholds_and_names_the_field(tmp_path, capsys):
    """The reported defect: a quick-recipe fine-tune (0.02, no pruning) compared with a zero-shot
    eval at LightGlue's own 0.1 with early exit and pruning."""
    tuned = _write_eval(tmp_path / "tuned", _lightglue(0.02))
    zero = _write_eval(tmp_path / "zero", _lightglue(0.1, adaptive=True))
    assert main(["compare", zero, tuned]) != 0
    err = capsys.readouterr().err
    assert "operating_point.match_threshold" in err and "different protocols" in err
    with pytest.raises(CompareError, match="depth_confidence"):
        compare_runs(load_runs(zero) + load_runs(tuned))
    allowed = compare_runs(load_runs(zero) + load_runs(tuned), allow=["operating_point"])
    assert allowed["allowed"] == ["operating_point"]
    same = _write_eval(tmp_path / "same", _lightglue(0.1, adaptive=True))
    assert main(["compare", zero, same]) == 0


def test_recorded_and_legacy_protocols_are_not_mixed(tmp_path):
    new = _write_eval(tmp_path / "new", _lightglue(0.02))
    old = tmp_path / "old"
    old.mkdir()
    (old / "results.json").write_text(json.dumps({"format": EVAL_FORMAT, "config": {},
                                                  "pairs": []}))  # fmt: skip
    with pytest.raises(CompareError, match="legacy"):
        compare_runs(load_runs(new) + load_runs(str(old)))


def test_report_refuses_a_matcher_whose_rows_were_scored_differently():
    from adapt.studies.report import compute_gains

    def model(key, n, protocol):
        rows = [{"subset": "easy", "pair_id": f"a/{i:04d}", "mesh_id": "a", "rot_err": 1.0,
                 "failed": False} for i in range(3)]  # fmt: skip
        kind = "zero-shot" if n == 0 else "fine-tuned"
        return {"key": key, "matcher": "lightglue", "instances": n, "kind": kind,
                "protocol": protocol.to_json(), "pairs": rows}  # fmt: skip

    results = {"models": [model("lightglue-n0", 0, _lightglue(0.1, adaptive=True)),
                          model("lightglue-n10", 10, _lightglue(0.02))]}  # fmt: skip
    with pytest.raises(ProtocolMismatch, match="lightglue-n10 and lightglue-n0 .*match_threshold"):
        compute_gains(results)
    results["models"][0]["protocol"] = _lightglue(0.02).to_json()
    assert compute_gains(results)
