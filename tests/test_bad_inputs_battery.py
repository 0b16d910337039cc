"""bench/bad_inputs_battery.py: its catalogue of unusual inputs, the classifier of outcomes
(fed fabricated results), and three of its cheapest cases run for real."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import bad_inputs_battery as bb  # noqa: E402

TRACEBACK = (
    "Traceback (most recent call last):\n"
    '  File "adapt/cli.py", line 1, in main\n'
    "KeyError: 'matcher'\n"
)


def _case(**kw) -> bb.Case:
    return bb.Case("fabricated", "config", ["render"], **kw)


def test_at_least_200_cases_with_unique_names_in_every_category():
    names = [c.name for c in bb.CASES]
    assert len(names) >= 200 and len(set(names)) == len(names)
    assert {c.category for c in bb.CASES} == set(bb.CATEGORIES)
    for c in bb.CASES:
        assert (c.argv is None) != (c.api is None), c.name
        assert c.expect in ("error", "success", "either"), c.name


def test_a_traceback_or_a_crash_exit_code_is_a_traceback():
    case = _case(names=("x",))
    assert bb.classify(case, bb.Run(1, stderr=TRACEBACK))[0] == "traceback"
    assert bb.classify(case, bb.Run(139, stderr="adapt render: error: x"))[0] == "traceback"
    # with --debug a traceback is what the user asked for
    debug = bb.Case("d", "choices", ["render", "--debug"], names=("matcher",))
    assert bb.classify(debug, bb.Run(1, stderr=TRACEBACK))[0] == "ok"


def test_a_changed_input_is_a_lost_file(tmp_path):
    (tmp_path / "meshes").mkdir()
    mesh = tmp_path / "meshes" / "model.obj"
    mesh.write_text("v 0 0 0\n")
    (tmp_path / "run.lock").write_text("")
    before = bb.snapshot(tmp_path, ("*.lock",))
    mesh.write_text("v 1 1 1\n")
    (tmp_path / "run.lock").write_text("pid 1")  # a mutable file may change
    (tmp_path / "new.png").write_bytes(b"output")  # outputs are not inputs
    after = bb.snapshot(tmp_path, ("*.lock",))
    changed = sorted(k for k, v in before.items() if after.get(k) != v)
    assert changed == ["meshes/model.obj"]
    run = bb.Run(2, stderr="adapt render: error: x", changed=changed)
    assert bb.classify(_case(names=("x",)), run) == (
        "lost_file",
        "input changed or deleted: meshes/model.obj",
    )


def test_a_message_that_does_not_name_the_given_value_is_unclear():
    case = _case(names=("render.camera.widht",))
    vague = bb.Run(2, stderr="adapt render: error: a setting is not allowed\n")
    assert bb.classify(case, vague)[0] == "unclear"
    clear = bb.Run(2, stderr="adapt render: error: unknown config key 'render.camera.widht'\n")
    assert bb.classify(case, clear)[0] == "ok"
    bug = bb.Run(1, stderr="adapt render: error: unexpected KeyError: 'x'. This is a bug: ...")
    assert bb.classify(_case(), bug)[0] == "unclear"
    assert bb.classify(_case(), bb.Run(2, stderr="could not convert string"))[0] == "unclear"
    either = _case(names=(("--seed", "seed"),))
    assert bb.classify(either, bb.Run(2, stderr="adapt render: error: seed -1 < 0"))[0] == "ok"


def test_hangs_and_wrong_successes():
    assert bb.classify(_case(), bb.Run(None, timed_out=True))[0] == "hang"
    assert bb.classify(_case(), bb.Run(0))[0] == "wrong_result"
    assert bb.classify(_case(expect="success"), bb.Run(2, stderr="a: error: b"))[0] == (
        "wrong_result"
    )
    says_done = _case(expect="either", check=bb.says("rendered"))
    assert bb.classify(says_done, bb.Run(0, stdout="4 rendered"))[0] == "ok"
    assert bb.classify(says_done, bb.Run(0, stdout="nothing"))[0] == "wrong_result"


def test_three_cheap_cases_end_to_end(tmp_path):
    assets = bb.Assets(tmp_path / "assets", bb.child_env())
    by_name = {c.name: c for c in bb.CASES}
    for name in ("unknown-command", "version", "render-meshes-missing"):
        record = bb.run_case(by_name[name], assets, tmp_path)
        assert record["outcome"] == "ok", record
    assert assets.built == {}  # none of them needed an asset
    assert [p.name for p in tmp_path.iterdir()] == []  # case folders removed
