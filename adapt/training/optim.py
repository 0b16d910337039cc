"""What training optimises and how: parameter selection, AdamW, the lr schedule, L2-SP, AMP scaler.

- :func:`select_trainable`: the parameters that ``train_params`` selects (the others are frozen);
- :func:`make_optimizer`: AdamW over them with the ``lr_schedule`` of :func:`lr_factor`, in
  the parameter groups of :func:`lr_groups` (``lr_factors``: a larger lr for some layers);
- :func:`restore_conf_lr`: after loading a saved optimizer, the conf's lr / weight decay win;
- :func:`l2sp_anchor` / :func:`l2sp_penalty`: the L2-SP regulariser towards the starting weights;
- :func:`interpolate_weights`: a weight-space mix of the starting and the trained weights
  (WiSE-FT);
- :func:`average_weights`: the weighted mean of several checkpoints of one model (e.g. the
  validated steps of a fine-tune);
- :func:`grad_scaler`: the fp16 loss scaler (a no-op one otherwise).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from synth.config import ConfigError

_SCHED_WARNING = r"Detected call of `lr_scheduler.step\(\)` before `optimizer.step\(\)`"


def lr_factor(schedule: Mapping[str, Any], step: int) -> float:
    """Multiplier of the base lr for the update of step ``step`` (0-based).

    ``exp``: 1 up to the hinge step ``start``, then ``decay ** (step - start)``; ``constant``: 1.
    With ``warmup = w > 0`` the factor is also multiplied by ``(step + 1) / w`` for ``step < w``.
    """
    kind = schedule["type"]
    if kind == "exp":
        f = float(schedule["decay"]) ** max(0, step - int(schedule["start"]))
    elif kind == "constant":
        f = 1.0
    else:
        raise ConfigError(f"unknown lr_schedule.type '{kind}'. Valid types: exp, constant")
    warmup = int(schedule.get("warmup", 0) or 0)
    if warmup > 0 and step < warmup:
        f *= (step + 1) / warmup
    return f


def _regex(pattern: str) -> re.Pattern | None:
    """``pattern`` as a regular expression, None where it is only a module path prefix."""
    try:
        return re.compile(pattern)
    except re.error:
        return None


def _matches(name: str, pattern: str, rx: re.Pattern | None) -> bool:
    prefix = pattern.rstrip(".")
    return (
        name == prefix
        or name.startswith(prefix + ".")
        or (rx is not None and rx.fullmatch(name) is not None)
    )


def select_trainable(
    model: nn.Module, spec: str | list[str] | None
) -> list[tuple[str, nn.Parameter]]:
    """The ``(name, parameter)`` pairs to optimise; the other parameters get requires_grad=False.

    ``spec``: ``"all"`` (every parameter that requires grad), or a list of entries, each a module
    path prefix (``"layers.8"`` selects ``layers.8.*``, not ``layers.80``) or a regular expression
    matched against the full parameter name (``r"layers\\.[78]\\..*"``). Parameters that
    already have requires_grad=False are never trained. An entry that matches nothing is an error.
    """
    named = list(model.named_parameters())
    if spec is None or spec == "all":
        chosen = [(n, p) for n, p in named if p.requires_grad]
    else:
        patterns = [spec] if isinstance(spec, str) else [str(s) for s in spec]
        compiled = [_regex(pat) for pat in patterns]
        for pat, rx in zip(patterns, compiled):
            if not any(_matches(n, pat, rx) for n, _ in named):
                sample = ", ".join(n for n, _ in named[:12]) + (" ..." if len(named) > 12 else "")
                raise ConfigError(
                    f"train_params entry '{pat}' matches no parameter of {type(model).__name__}. "
                    f"Parameter names look like: {sample}"
                )
        for n, p in named:
            if not any(_matches(n, pat, rx) for pat, rx in zip(patterns, compiled)):
                p.requires_grad_(False)
        chosen = [(n, p) for n, p in named if p.requires_grad]
    if not chosen:
        raise ConfigError(
            f"no trainable parameter in {type(model).__name__} (train_params={spec!r}; "
            "parameters with requires_grad=False are never trained)"
        )
    return chosen


def lr_groups(
    params: list[tuple[str, nn.Parameter]], factors: Mapping[str, float] | None
) -> list[tuple[float, list[tuple[str, nn.Parameter]]]]:
    """``params`` split by lr multiplier: ``[(factor, [(name, parameter), ...]), ...]``.

    ``factors`` maps a parameter-name pattern (a module path prefix or a full-name regex, as in
    :func:`select_trainable`) to the multiplier of the base lr for the parameters it matches,
    e.g. ``{"head": 10}``: the matching head at ten times the lr of the message-passing layers.
    The first matching entry wins; the parameters no entry matches keep factor 1 and come
    first, so without ``factors`` there is one group, as there always was. An entry that matches
    no trained parameter, or a factor that is not positive, is an error.
    """
    entries: list[tuple[str, re.Pattern | None, float]] = []
    for pat, value in (factors or {}).items():
        try:
            f = float(value)
        except (TypeError, ValueError):
            f = float("nan")
        if not f > 0:
            raise ConfigError(f"lr_factors['{pat}'] must be a positive number, got {value!r}")
        entries.append((str(pat), _regex(str(pat)), f))
    groups: dict[float, list[tuple[str, nn.Parameter]]] = {1.0: []}
    used: set[str] = set()
    for name, p in params:
        hit = next(((pat, f) for pat, rx, f in entries if _matches(name, pat, rx)), None)
        if hit is not None:
            used.add(hit[0])
        groups.setdefault(hit[1] if hit else 1.0, []).append((name, p))
    unused = [pat for pat, _, _ in entries if pat not in used]
    if unused:
        sample = ", ".join(n for n, _ in params[-6:])
        raise ConfigError(
            f"lr_factors entry '{unused[0]}' matches no trained parameter (train_params decides "
            f"which are trained). Trained parameter names end like: {sample}"
        )
    return [(f, g) for f, g in groups.items() if g]


def make_optimizer(
    params: list[tuple[str, nn.Parameter]], conf: Mapping[str, Any]
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW over ``params`` (``conf``: ``lr``, ``weight_decay``, ``lr_schedule``, optional
    ``lr_factors``, see :func:`lr_groups`) and its schedule, stepped once per training step (also
    a skipped one) by :func:`scheduler_step`. Each parameter group records its ``lr_factor``."""
    lr = float(conf["lr"])
    optimizer = torch.optim.AdamW(
        [
            {"params": [p for _, p in group], "lr": lr * f, "lr_factor": f}
            for f, group in lr_groups(params, conf.get("lr_factors"))
        ],
        lr=lr,
        weight_decay=float(conf["weight_decay"]),
    )
    schedule = dict(conf["lr_schedule"])
    lr_factor(schedule, 0)  # validates the type

    def factor(step: int) -> float:
        return lr_factor(schedule, step)

    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def scheduler_step(scheduler: torch.optim.lr_scheduler.LRScheduler) -> None:
    # a skipped step (or one the GradScaler skips) moves the schedule without an optimizer
    # step, on purpose: torch's warning about that order is noise here
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_SCHED_WARNING)
        scheduler.step()


def restore_conf_lr(
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LambdaLR,
    conf: Mapping[str, Any],
    step: int,
    factors: list[float] | None = None,
) -> None:
    """After loading a saved optimizer and scheduler at ``step``: the conf's lr / weight decay
    win over the saved ones (identical when unchanged). ``factors``: each group's lr multiplier
    in this run (:func:`lr_groups`; all 1 when None), since a saved group from before
    ``lr_factors`` existed does not record its own."""
    factors = factors or [1.0] * len(optimizer.param_groups)
    scheduler.base_lrs = [float(conf["lr"]) * f for f in factors]
    for g, base, f in zip(optimizer.param_groups, scheduler.base_lrs, factors):
        g["lr_factor"] = f
        g["initial_lr"] = base
        g["weight_decay"] = float(conf["weight_decay"])
        g["lr"] = base * lr_factor(conf["lr_schedule"], step)
    scheduler._last_lr = [g["lr"] for g in optimizer.param_groups]


def l2sp_anchor(params: list[tuple[str, nn.Parameter]]) -> dict[str, Tensor]:
    """The values ``w0`` that L2-SP pulls the trained parameters towards: those of now."""
    return {n: p.detach().clone() for n, p in params}


def l2sp_penalty(params: list[tuple[str, nn.Parameter]], anchor: Mapping[str, Tensor]) -> Tensor:
    """``sum ||w - w0||^2`` over the trained parameters (in float32)."""
    return sum(((p.float() - anchor[n].float()) ** 2).sum() for n, p in params)


def interpolate_weights(
    start: Mapping[str, Tensor], tuned: Mapping[str, Tensor], weight: float
) -> dict[str, Tensor]:
    """``(1 - weight) * start + weight * tuned``, key by key (WiSE-FT, Wortsman et al., CVPR 2022).

    Fine-tuning on a few objects can move a matcher away from what it knew; mixing the trained
    weights back towards the start keeps part of the gain at less risk. ``weight`` = 1 returns
    ``tuned``, 0 returns ``start``. Floating-point tensors are mixed in float32 and returned in
    ``tuned``'s dtype; other tensors (counters, masks) are taken from ``tuned``.

    Raises:
        ValueError: ``weight`` outside [0, 1], or the two state dicts differ in keys or shapes.
    """
    if not 0.0 <= float(weight) <= 1.0:
        raise ValueError(f"interpolation weight must be in [0, 1], got {weight}")
    return average_weights([start, tuned], [1.0 - float(weight), float(weight)])


def average_weights(
    states: Sequence[Mapping[str, Tensor]], weights: Sequence[float] | None = None
) -> dict[str, Tensor]:
    """``sum_i weights[i] * states[i]``, key by key; ``weights`` default to uniform (1 / n each).

    Averaging checkpoints of one training run (the validated steps of a fine-tune, as in
    stochastic weight averaging, Izmailov et al., UAI 2018) lowers the variance that comes from
    which step happens to be kept. Floating-point tensors are summed in float32 and returned in
    the last state's dtype; other tensors (counters, masks) are taken from the last state.

    Raises:
        ValueError: no states, weights that are negative, do not sum to 1 or do not match the
            states in number, or states that differ in keys or shapes.
    """
    if not states:
        raise ValueError("average_weights needs at least one state dict")
    n = len(states)
    w = [1.0 / n] * n if weights is None else [float(x) for x in weights]
    if len(w) != n:
        raise ValueError(f"{len(w)} weights for {n} state dicts")
    if min(w) < 0.0 or abs(sum(w) - 1.0) > 1e-6:
        raise ValueError(f"weights must be >= 0 and sum to 1, got {w}")
    last = states[-1]
    for i, state in enumerate(states[:-1]):
        if set(state) != set(last):
            only = sorted(set(state) ^ set(last))
            keys = ", ".join(only[:10])
            raise ValueError(f"state dict {i} differs from the last in keys: {keys}")
        bad = [k for k in last if tuple(state[k].shape) != tuple(last[k].shape)]
        if bad:
            keys = ", ".join(bad[:10])
            raise ValueError(f"state dict {i} differs from the last in shape: {keys}")
    out = {}
    for k, t in last.items():
        if t.is_floating_point():
            total = sum(wi * s[k].float() for wi, s in zip(w, states, strict=True))
            out[k] = total.to(t.dtype)
        else:
            out[k] = t.clone()
    return out


def grad_scaler(enabled: bool) -> Any:
    """A GradScaler, active only when ``enabled`` (fp16 autocast on CUDA)."""
    if hasattr(torch, "amp") and hasattr(torch.amp, "GradScaler"):
        return torch.amp.GradScaler("cuda", enabled=enabled)
    return torch.cuda.amp.GradScaler(enabled=enabled)  # torch < 2.3
