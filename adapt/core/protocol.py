"""The evaluation protocol: everything besides the weights that decides a number.

Every claim of this toolkit is a difference between two evaluations, and that difference means
something only when both were scored the same way. A :class:`Protocol` gathers what decides an
evaluation apart from the model's weights:

* ``features``: the local features (extractor, model, keypoint count) and the guidance;
* ``operating_point``: how matches are read from the model (match-score threshold, LightGlue's
  early exit and point pruning, a descriptor baseline's ratio test);
* ``pose``: the relative-pose estimator, its settings and the backend that actually ran;
* ``labels``: the GT label thresholds (precision/recall);
* ``test_set``: how the test pairs are rendered (render settings, baselines, pairs per object,
  seed offset and the seed rule).

It is a plain, typed value with a stable hash. Checkpoint cards (their validation), ``adapt
eval`` results and sweep models record it; ``adapt compare`` and ``adapt report`` refuse to put
side by side results whose protocols differ and name the fields that differ
(:func:`protocol_differences`).

This module sits below models, evaluation, sweep and compare (it imports only the standard
library and :mod:`synth`), so all of them can use it.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

from synth.pipeline import SEED_SCHEME, drop_legacy_render_values

#: The protocol's sections, in order.
SECTIONS = ("features", "operating_point", "pose", "labels", "test_set")

#: Render keys that do not change the pairs (how they are computed, not what they are).
RENDER_IRRELEVANT = ("platform",)


def _canonical(obj: Any) -> Any:
    """JSON-safe, order-independent form (tuples as lists, non-finite floats as None)."""
    if isinstance(obj, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return _canonical(obj.item())
    return obj


@dataclass(frozen=True)
class Protocol:
    """What decides an evaluation besides the weights; see the module docstring.

    Each field is a plain JSON-able dict (canonicalised on construction by
    :func:`make_protocol`); compare two protocols with ``==`` or :func:`protocol_differences`.
    """

    features: dict[str, Any]
    operating_point: dict[str, Any]
    pose: dict[str, Any]
    labels: dict[str, Any]
    test_set: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return _canonical(asdict(self))

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Protocol:
        missing = [s for s in SECTIONS if s not in data]
        if missing:
            raise ValueError(f"protocol lacks {', '.join(missing)}")
        return cls(**{s: _canonical(data[s]) for s in SECTIONS})

    def hash(self, n: int = 12) -> str:
        """Short sha256 of the canonical JSON: equal protocols have equal hashes."""
        text = json.dumps(self.to_json(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:n]

    def without(self, *sections: str) -> dict[str, Any]:
        """The JSON form less some sections (for comparisons that allow them to differ)."""
        return {k: v for k, v in self.to_json().items() if k not in sections}


def features_part(features_conf: Mapping[str, Any]) -> dict[str, Any]:
    """The protocol's ``features``: extractor and guidance configs, less where they run."""
    ex = dict(features_conf.get("extractor") or {})
    guidance = dict(features_conf.get("guidance") or {"name": "none"})
    for d in (ex, guidance):
        for k in ("device", "cache_dir", "weights", "download"):
            d.pop(k, None)
    return {"extractor": ex, "guidance": guidance}


def operating_point(
    matcher: str,
    matcher_conf: Mapping[str, Any] | None,
    validated: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The protocol's ``operating_point`` of a learned matcher (``matcher_conf``: its resolved
    conf, after any ``eval.match_threshold``) or of a descriptor baseline (``matcher`` ``mnn``,
    ``matcher_conf`` ``{"mnn_ratio": r}``).

    ``validated``: when the threshold was chosen on validation pairs
    (:mod:`adapt.evaluation.operating_point`), ``{"rule", "grid", "val_objects"}``; the protocol
    then records that rule instead of the value, since two models validated the same way may
    land on different values and are still scored alike.
    """
    c = dict(matcher_conf or {})
    if matcher == "mnn":
        return {"matcher": "mnn", "mnn_ratio": c.get("mnn_ratio")}
    out: dict[str, Any] = {"match_threshold": c.get("filter_threshold")}
    if validated is not None:
        out["match_threshold"] = {
            "chosen_on_validation": True,
            **{k: validated.get(k) for k in ("rule", "grid", "val_objects")},
            # absent from results written before data.threshold_pairs: the val_pairs then
            **(
                {"pairs_per_object": validated["pairs_per_object"]}
                if "pairs_per_object" in validated
                else {}
            ),
        }
    if matcher == "lightglue":
        # kornia's adaptive inference: early exit (depth) and point pruning (width); -1 = off
        out["depth_confidence"] = c.get("depth_confidence")
        out["width_confidence"] = c.get("width_confidence")
    return out


def scored_pairs_spec(
    render: Mapping[str, Any],
    baselines: Iterable[str],
    pairs_per_object: int | Mapping[str, int],
    seed_offset: int,
) -> dict[str, Any]:
    """The protocol's ``test_set``: how the scored pairs are rendered."""
    return {
        "render": {
            k: v for k, v in drop_legacy_render_values(render).items() if k not in RENDER_IRRELEVANT
        },
        "baselines": list(baselines),
        "pairs_per_object": pairs_per_object,
        "seed_offset": int(seed_offset),
        "seed_scheme": SEED_SCHEME,
    }


def make_protocol(
    features_conf: Mapping[str, Any],
    matcher: str,
    matcher_conf: Mapping[str, Any] | None,
    pose_conf: Mapping[str, Any],
    pose_backend: str,
    labels: Mapping[str, Any],
    test_set: Mapping[str, Any],
    validated: Mapping[str, Any] | None = None,
) -> Protocol:
    """A :class:`Protocol` from its pieces.

    Args:
        features_conf: the model's frozen-features config (``extractor``, ``guidance``).
        matcher: the matcher name, or ``mnn`` for a descriptor baseline.
        matcher_conf: the matcher's resolved conf (or ``{"mnn_ratio": r}``).
        pose_conf: the pose estimator's conf; ``pose_backend``: the backend that actually ran
            (``PoseEstimator.backend_name``), which replaces ``backend: auto``.
        labels: the label thresholds.
        test_set: :func:`scored_pairs_spec`.
        validated: how the threshold was chosen on validation pairs, if it was
            (:func:`operating_point`).
    """
    pose = {k: v for k, v in pose_conf.items() if k != "backend"}
    pose["backend"] = pose_backend
    return Protocol(
        features=_canonical(features_part(features_conf)),
        operating_point=_canonical(operating_point(matcher, matcher_conf, validated)),
        pose=_canonical(pose),
        labels=_canonical(dict(labels)),
        test_set=_canonical(dict(test_set)),
    )


def _diff(a: Any, b: Any, where: str, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            _diff(a.get(k), b.get(k), f"{where}.{k}" if where else k, out)
    elif a != b:
        out.append(f"{where}: {a!r} vs {b!r}")


def protocol_differences(
    a: Protocol | Mapping[str, Any], b: Protocol | Mapping[str, Any], allow: Iterable[str] = ()
) -> list[str]:
    """The fields where ``a`` and ``b`` differ, as ``"section.key: a vs b"`` lines.

    Args:
        allow: dotted prefixes (``"operating_point"``, ``"features.extractor.max_keypoints"``)
            whose differences are accepted and left out.
    """
    ja = a.to_json() if isinstance(a, Protocol) else _canonical(dict(a))
    jb = b.to_json() if isinstance(b, Protocol) else _canonical(dict(b))
    out: list[str] = []
    _diff(ja, jb, "", out)
    allowed = tuple(allow)
    return [
        d
        for d in out
        if not any(d.split(":")[0] == p or d.split(":")[0].startswith(p + ".") for p in allowed)
    ]


def recorded_protocol(
    results: dict[str, Any], entry: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The protocol (:mod:`adapt.core.protocol`) of one run: ``entry`` is a sweep's model, None for
    an eval result. Results written before protocols were recorded get one derived from their
    config and model identity, marked ``legacy`` (it then differs from every recorded one, so
    old and new results are not put side by side)."""
    entry = results if entry is None else entry
    if entry.get("protocol"):
        return entry["protocol"]
    conf = results.get("config") or {}
    ev = conf.get("eval") or {}
    ident = (entry.get("model") or {}).get("identity") or {}
    mconf = (ident.get("matcher") or {}).get("conf") or {}
    point = {"match_threshold": ident.get("filter_threshold", mconf.get("filter_threshold"))}
    for k in ("depth_confidence", "width_confidence"):
        if k in mconf:
            point[k] = mconf[k]
    if "mnn_ratio" in ident:
        point = {"matcher": "mnn", "mnn_ratio": ident["mnn_ratio"]}
    render = {k: v for k, v in (conf.get("render") or {}).items() if k != "platform"}
    return {
        "legacy": True,
        "features": ident.get("features") or conf.get("features"),
        "operating_point": point,
        "pose": {
            **{k: v for k, v in (ev.get("pose") or {}).items() if k != "backend"},
            "backend": results.get("estimator"),
        },
        "labels": conf.get("labels"),
        "test_set": {
            "render": render,
            "baselines": ev.get("baselines"),
            "pairs_per_object": ev.get("pairs_per_object"),
            "seed_offset": ev.get("seed_offset"),
        },
    }


class ProtocolMismatch(ValueError):
    """Two results were scored under different protocols."""


def require_same_protocol(
    named: Mapping[str, Protocol | Mapping[str, Any]], allow: Iterable[str] = ()
) -> None:
    """Raise :class:`ProtocolMismatch` naming the differing fields unless all protocols in
    ``named`` (name -> protocol) agree outside ``allow``."""
    items = list(named.items())
    if len(items) < 2:
        return
    ref_name, ref = items[0]
    for name, p in items[1:]:
        diffs = protocol_differences(ref, p, allow)
        if diffs:
            shown = "; ".join(diffs[:6]) + (
                f"; and {len(diffs) - 6} more" if len(diffs) > 6 else ""
            )
            raise ProtocolMismatch(
                f"{name} and {ref_name} were evaluated under different protocols ({shown}); "
                "evaluate both with the same recipe and eval settings"
            )
