"""``adapt before-after CKPT --meshes DIR``: what a fine-tune gained, on objects it never saw.

After ``adapt finetune``, the question is "what did I get": this job evaluates the fine-tune's
base (zero-shot) and the fine-tune itself on the same rendered pairs of every object under
``--meshes`` that neither trained nor validated it, under one protocol (the zero-shot threshold
is chosen on the fine-tune's own validation objects by the rule that chose the fine-tune's),
draws the same pairs before and after, and says in one line whether the gain is resolved:

    OUT/zero-shot/   results.json and matches/ of the base
    OUT/fine-tuned/  the same of the fine-tune
    OUT/compare.md   accuracy @5/10/20 per subset, paired gains, object-clustered SE

The verdict uses the mean of rot acc @5/10/20 over all pairs and its object-clustered SE (the
pair SE where only one object is held out): resolved when the gain exceeds two SE. Where pose
accuracy resolves nothing, the match precision against the depth labels (pooled per object,
the SE across objects) may: a fine-tune that makes fewer wrong matches says so.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from adapt.core.weights import sha256_file
from adapt.jobs.evaluate import EvalError, run_eval, scan_loadable
from adapt.studies.compare import compare_markdown, compare_runs, load_runs
from adapt.training.checkpoint_folder import checkpoint_card
from synth.config import deep_update, parse_overrides

#: SE multiple at which a gain counts as shown (the report's rule).
RESOLVED_AT = 2.0


def base_spec(card: dict[str, Any]) -> str:
    """What ``adapt eval --ckpt`` takes for the base a fine-tune's card started from.

    Raises:
        EvalError: the base is gone or its weights changed since the fine-tune started.
    """
    base = card.get("base") or {}
    name = (card.get("matcher") or {}).get("name", "?")
    if base.get("kind") == "pretrained" and name == "lightglue":
        return "lightglue"
    if base.get("kind") == "checkpoint" and base.get("path"):
        path = Path(base["path"])
        if not path.is_file():
            raise EvalError(f"the fine-tune's base {path} is gone; restore it to compare with it")
        if base.get("sha256") and sha256_file(path) != base["sha256"]:
            raise EvalError(
                f"the fine-tune's base {path} has other weights than when it started (sha256 "
                "differs); restore the base it was trained from"
            )
        return str(path.parent)
    raise EvalError(f"the card names no base to compare with (base: {base.get('kind', 'none')})")


def verdict(row: dict[str, Any]) -> tuple[str, bool]:
    """One line on the ``all`` row of :func:`adapt.studies.compare.compare_runs` and whether a
    gain is shown: in pose accuracy (mean of rot acc @5/10/20), else in match precision (both
    resolved at :data:`RESOLVED_AT` object-clustered SE)."""
    gain = row["mean_gain"]
    se = row["object_se"] if row.get("object_se") is not None else row.get("mean_se")
    what = "object-clustered SE" if row.get("object_se") is not None else "pair SE"
    where = f"on {row.get('objects', '?')} held-out objects ({row['n']} pairs)"
    prec = row.get("precision_gain") or {}
    p_gain, p_se = prec.get("gain"), prec.get("se")
    p_text = (
        f"match precision {p_gain:+.1f} +- {p_se:.1f} points (SE over {prec['objects']} objects)"
        if p_gain is not None and p_se is not None
        else None
    )
    p_shown = p_text is not None and p_gain > RESOLVED_AT * p_se
    if se is None:
        return f"fine-tuning changed mean rot acc by {gain:+.1f} points {where}; no SE", False
    text = f"{gain:+.1f} +- {se:.1f} points of mean rot acc @5/10/20 ({what}) {where}"
    if gain > RESOLVED_AT * se:
        return f"fine-tuning gained {text}: resolved at 2 SE", True
    if gain < -RESOLVED_AT * se:
        return f"fine-tuning LOST {text}: resolved at 2 SE; keep the base", False
    if p_shown:
        return (
            f"fine-tuning gained {p_text}: resolved at 2 SE; pose accuracy {text} is within 2 SE "
            "(more held-out objects or pairs would tell)",
            True,
        )
    tail = f"; {p_text}" if p_text else ""
    return (
        f"no gain could be shown: {text} is within 2 SE{tail} (more held-out objects or pairs, "
        "or more training data, would tell)",
        False,
    )


def run_before_after(
    ckpt: str | Path,
    meshes: str | Path,
    out: str | Path,
    overrides: list[str] | None = None,
    progress: bool = True,
    draw: int = 1,
) -> dict[str, Any]:
    """The whole job (see the module docstring); returns ``{"compare", "verdict", "gained",
    "test_objects"}``.

    ``overrides``: ``key=value`` on top of the fine-tune's own recipe (e.g. the test pairs per
    object, ``eval.pairs_per_object=8``).

    Raises:
        EvalError: ``ckpt`` is no fine-tune, its base is gone, or no object under ``meshes`` is
            held out from it.
    """
    card = checkpoint_card(ckpt)
    if card.get("kind") != "finetune" or "instances" not in card:
        raise EvalError(f"{ckpt} is not an `adapt finetune` checkpoint (its card has no split)")
    base = base_spec(card)
    inst = card["instances"]
    conf = deep_update(copy.deepcopy(card["recipe"]), parse_overrides(list(overrides or [])))
    used = set(inst.get("train") or []) | set(inst.get("val") or [])
    test = [r.mesh_id for r in scan_loadable(meshes, conf) if r.mesh_id not in used]
    if not test:
        raise EvalError(
            f"no object under --meshes {meshes} is held out from {ckpt}: all of them trained or "
            "validated it; add objects it never saw"
        )
    out = Path(out)
    tuned_conf = copy.deepcopy(conf)
    tuned_conf.setdefault("eval", {})["test_ids"] = test
    zero_conf = copy.deepcopy(tuned_conf)
    # the base's threshold by the fine-tune's rule on the fine-tune's validation objects
    zero_conf["eval"]["val_ids"] = list(inst.get("val") or []) or None
    run_eval(meshes, base, zero_conf, out / "zero-shot", progress, draw)
    run_eval(meshes, str(ckpt), tuned_conf, out / "fine-tuned", progress, draw)
    runs = load_runs(f"zero-shot={out / 'zero-shot'}") + load_runs(
        f"fine-tuned={out / 'fine-tuned'}"
    )
    result = compare_runs(runs)
    text, gained = verdict(next(r for r in result["rows"] if r["run"] == "fine-tuned"
                                and r["subset"] == "all"))  # fmt: skip
    (out / "compare.md").write_text(compare_markdown(result) + f"\n{text}\n")
    return {"compare": result, "verdict": text, "gained": gained, "test_objects": test}
