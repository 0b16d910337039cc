"""The training engine shared by ``adapt finetune`` and ``adapt pretrain``.

It knows nothing about matchers. It needs:

- ``model``: an ``nn.Module`` with ``forward(batch) -> pred`` and ``loss(pred, batch) -> dict``
  where ``["total"]`` is a per-pair tensor of shape (B,) (its mean is optimised; the other
  tensor entries are logged as means). Frozen parts (local features, DINOv2) stay outside it.
- ``train_set``: a map-style ``Dataset`` of dicts of tensors, plus its ``collate_fn``.
- ``validate``: optional ``validate(model) -> dict[str, float]``, called on rank 0 with the model
  in eval mode under ``no_grad`` (and RNG state saved/restored around it, so validation never
  changes the training trajectory).

Determinism: step ``s`` trains on the ``s``-th batch of a stream of per-epoch permutations seeded
by ``(seed, epoch)`` (:class:`~adapt.training.loading.StepBatchSampler`), and before each sample
is loaded the global torch (CPU) / numpy / python RNGs are seeded from ``(seed, step, position in
the global batch)`` (in the worker, or around the call in the main process). The data is thus a
pure function of ``(seed, step)``: the same with 0 or N workers, after a resume, or split over
DDP ranks. The model's own randomness (dropout) uses the global RNGs, seeded from ``(seed,
rank)`` at the start and saved in every checkpoint.

This module holds the :class:`Trainer`: the fit loop, one training step, validation and the
choice of ``best``, the trainer state and its checkpoints. Its parts live beside it:
:mod:`~adapt.training.loading` (data order and loader), :mod:`~adapt.training.seeding` (seeds
and RNG states), :mod:`~adapt.training.optim` (parameter selection, AdamW, lr schedule, L2-SP),
:mod:`~adapt.training.metrics_log` (metrics files, TensorBoard). See
:mod:`adapt.training.checkpoint` for the output layout and :mod:`adapt.training.distributed` for
``torchrun``.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import math
import numbers
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from adapt.core.device import resolve_device
from synth.config import Check, ConfigError, merge

from . import checkpoint as ckpt
from . import distributed as dist_utils
from .loading import make_loader, to_device
from .metrics_log import MetricsLog, log_scalars, open_tensorboard, validation_history
from .optim import (
    grad_scaler,
    l2sp_anchor,
    l2sp_penalty,
    lr_groups,
    make_optimizer,
    restore_conf_lr,
    scheduler_step,
    select_trainable,
)
from .seeding import TAG_RANK, derive_seed, rng_preserved, rng_state, seed_globals, set_rng_state

log = logging.getLogger("adapt.training")


class TrainingError(RuntimeError):
    """Training cannot go on (diverged, inconsistent checkpoint, bad model output)."""


def _nonfinite_keys(batch: Any, prefix: str = "") -> list[str]:
    out: list[str] = []
    if isinstance(batch, Tensor):
        if batch.is_floating_point() and not bool(torch.isfinite(batch).all()):
            out.append(prefix or "<tensor>")
    elif isinstance(batch, Mapping):
        for k, v in batch.items():
            out += _nonfinite_keys(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(batch, (list, tuple)):
        for i, v in enumerate(batch):
            out += _nonfinite_keys(v, f"{prefix}[{i}]")
    return out


def _numeric_metrics(raw: Any) -> dict[str, float]:
    """The numeric entries (numbers, one-element tensors/arrays) of a validate() result."""
    if not isinstance(raw, Mapping):
        raise TrainingError(f"validate() must return a dict of floats, got {type(raw).__name__}")
    out, dropped = {}, []
    for k, v in raw.items():
        if isinstance(v, Tensor) and v.numel() == 1 or isinstance(v, np.ndarray) and v.size == 1:
            out[str(k)] = float(v.item())
        elif isinstance(v, numbers.Real):
            out[str(k)] = float(v)
        else:
            dropped.append(str(k))
    if dropped:
        log.debug("validation entries that are not numbers are not logged: %s", dropped)
    return out


# ----------------------------------------------------------------------------- best
#: The trainer keys that decide which validated checkpoint is ``best``. A resumed run whose
#: saved conf differs in one of them chooses ``best`` again among its kept validated weights.
SELECTION_KEYS = ("best_metric", "best_mode", "best_tolerance")


def is_better(
    value: float, top: float | None, start: float | None, mode: str, tolerance: float
) -> bool:
    """Whether a validation ``value`` becomes ``best``: it beats ``top`` (the best value seen
    so far; None: nothing seen yet) or, with ``tolerance`` > 0, is no worse than ``top`` by more
    than it; and in any case it beats ``start``, the starting weights' value (None: unknown),
    so that a fine-tune that only hurts keeps its base. ``mode``: ``max`` or ``min``."""
    sign = 1.0 if mode == "max" else -1.0
    delta = math.inf if top is None else sign * (value - top)
    better = delta > 0 or (tolerance > 0 and delta >= -tolerance)
    return better and (start is None or sign * (value - start) > 0)


def new_top(value: float, top: float | None, mode: str) -> float:
    """The best value seen once ``value`` has been seen after ``top``."""
    if top is None:
        return value
    return max(value, top) if mode == "max" else min(value, top)


def replay_best(values: Sequence[tuple[int, float]], mode: str, tolerance: float) -> dict[str, Any]:
    """The ``best`` the trainer keeps from the validation ``values`` ``[(step, value)]`` (in
    step order, the first being the starting weights' at step 0): ``{"step", "value", "top",
    "start_value"}``, as :meth:`Trainer._update_best` reaches it one validation at a time."""
    if not values or values[0][0] != 0:
        raise ValueError("replay_best needs the starting weights' value (step 0) first")
    start = float(values[0][1])
    best = {"step": 0, "value": start, "top": start, "start_value": start}
    for step, value in values[1:]:
        if not math.isfinite(value):
            continue  # as the trainer: a NaN validation is never best and moves nothing
        if is_better(value, best["top"], start, mode, tolerance):
            best.update(step=int(step), value=float(value))
        best["top"] = float(new_top(value, best["top"], mode))
    return best


# ----------------------------------------------------------------------------- trainer
class Trainer:
    """Trains ``model`` on ``train_set``; see the module docstring for the contract.

    - ``batch_size`` is the global batch; under ``torchrun`` each of the ``W`` processes gets
      ``batch_size / W`` samples of it (see :mod:`adapt.training.distributed`).
    - Steps are counted from 1 in logs and checkpoints (``step`` = updates done). Validation
      runs every ``val_every`` steps and after the last step; a checkpoint is written at every
      validation, every ``checkpoint_every`` steps if set, and after the last step.
    - ``best``: the checkpoint whose ``validate()[best_metric]`` is lowest (``best_mode: min``)
      or highest. Without ``validate``, the mean training loss since the previous validation
      step stands in (recorded as ``source: train_loss``). With ``best_tolerance`` t > 0, a
      later validation within t of the best value so far also becomes ``best``: on a small
      validation set a difference below its noise level cannot tell two checkpoints apart,
      and the more-trained one is kept (``best.top`` records the best value seen).
    - NaN/inf loss (on any rank) or, without a GradScaler, a NaN/inf gradient norm: the step is
      skipped (no update; the data and lr schedule move on) with a warning; more than
      ``max_bad_steps`` such steps in a row raise :class:`TrainingError`.
    - ``train_params``: ``"all"`` or a list of module-path prefixes / full-name regexes (see
      :func:`~adapt.training.optim.select_trainable`); parameters left out get
      ``requires_grad=False`` on the model.
    - ``lr_factors``: ``{pattern: factor}``, the lr of the parameters a pattern matches times
      ``factor`` (:func:`~adapt.training.optim.lr_groups`), e.g. ``{"head": 10}``.
    - ``l2sp``: adds ``l2sp * sum ||w - w0||^2`` over the trained parameters, ``w0`` = their
      values when the run started (saved in the trainer state, restored on resume).
    - ``fit(resume=True)`` continues from the latest checkpoint (or starts at step 0 when there
      is none); ``fit()`` on a folder that already holds a checkpoint is refused. The optimizer
      state, lr schedule, RNG states, best metric and anchor are restored; ``steps`` may be
      raised to train longer. Changed ``lr`` / ``weight_decay`` take effect (with a warning).

    Extra config keys beyond the brief: ``checkpoint_every`` (steps; 0 = only at validations and
    at the end), ``progress`` (tqdm bar on rank 0), ``ddp.find_unused_parameters`` and
    ``ddp.timeout_min``. ``amp`` also accepts ``"bf16"`` / ``"fp16"`` to force a dtype on CUDA.
    """

    default_conf: dict[str, Any] = {
        "steps": 1000,
        "batch_size": 4,  # global batch (split over DDP ranks)
        "lr": 3e-5,  # AdamW
        "weight_decay": 0.0,
        # exp: lr * decay ** max(0, step - start); constant: lr; both times a linear warmup
        "lr_schedule": {"type": "exp", "decay": 0.999991, "start": 0, "warmup": 0},
        "grad_clip": 1.0,  # max grad norm, 0 = off
        "amp": "auto",  # auto | off | bf16 | fp16 ; CUDA only
        "val_every": 200,  # 0 = only at the end
        "log_every": 10,
        "checkpoint_every": 0,  # 0 = at every validation and at the end
        # keep the weights of every validated step (not only last and best), so that another
        # validation rule can pick `best` among them later without training again
        "keep_validated": False,
        "num_workers": 2,
        "seed": 0,
        "max_bad_steps": 5,  # more than this many NaN/inf steps in a row: TrainingError
        "best_metric": "loss",
        "best_mode": "min",
        "best_tolerance": 0.0,  # a later value within this of the best so far replaces it
        # validate the starting weights (step 0) first: they are `best` until a checkpoint beats
        # them strictly (no tolerance), so a fine-tune that only hurts keeps its base
        "validate_at_start": True,
        "train_params": "all",
        # lr multipliers by parameter-name pattern, e.g. {head: 10} (optim.lr_groups); {} = none
        "lr_factors": {},
        "l2sp": 0.0,
        "device": "auto",
        "progress": True,
        "ddp": {"find_unused_parameters": False, "timeout_min": 60},
    }
    #: Value checks (:func:`synth.config.check_values`), run by the commands before any work.
    conf_checks = {
        "steps": Check("int", low=0),
        "batch_size": Check("int", low=1),
        "lr": Check("float", above=0),
        "weight_decay": Check("float", low=0),
        "lr_schedule.type": Check("str", choices=("exp", "constant")),
        "lr_schedule.decay": Check("float", above=0, high=1),
        "lr_schedule.start": Check("int", low=0),
        "lr_schedule.warmup": Check("int", low=0),
        "grad_clip": Check("float", low=0),
        "amp": Check("str", choices=("auto", "off", "bf16", "fp16")),
        "val_every": Check("int", low=0),
        "log_every": Check("int", low=0),
        "checkpoint_every": Check("int", low=0),
        "num_workers": Check("int", low=0),
        "seed": Check("int", low=0),
        "max_bad_steps": Check("int", low=0),
        "best_mode": Check("str", choices=("min", "max")),
        "best_tolerance": Check("float", low=0),
        "l2sp": Check("float", low=0),
        "progress": Check("bool"),
        "keep_validated": Check("bool"),
    }

    def __init__(
        self,
        conf: Mapping[str, Any] | None,
        model: nn.Module,
        train_set: Dataset,
        collate_fn: Callable | None,
        out_dir: str | Path,
        validate: Callable[[nn.Module], Mapping[str, float]] | None = None,
        card: Mapping[str, Any] | None = None,
    ):
        self.conf = merge(self.default_conf, conf)
        self.env = dist_utils.detect()
        self._check_conf()
        self.device = self._resolve_device()
        dist_utils.init(self.env, self.device, float(self.conf["ddp"]["timeout_min"]))
        self.main = self.env.is_main
        self.out_dir = Path(out_dir)
        self.train_set, self.collate_fn, self.validate = train_set, collate_fn, validate
        self.card = dict(card or {})
        self.amp_dtype = self._resolve_amp()

        self.model = model.to(self.device)
        self.params = select_trainable(self.model, self.conf["train_params"])
        self.param_names = [n for n, _ in self.params]
        if self.env.enabled:
            from torch.nn.parallel import DistributedDataParallel

            self.net: nn.Module = DistributedDataParallel(
                self.model,
                device_ids=[self.device] if self.device.type == "cuda" else None,
                find_unused_parameters=bool(self.conf["ddp"]["find_unused_parameters"]),
            )  # broadcasts rank 0's weights and buffers
        else:
            self.net = self.model

        c = self.conf
        self.optimizer, self.scheduler = make_optimizer(self.params, c)
        self.scaler = grad_scaler(self.amp_dtype == torch.float16)
        self.anchor: dict[str, Tensor] | None = None
        if float(c["l2sp"]) > 0:
            self.anchor = l2sp_anchor(self.params)

        self.step = 0
        self.best: dict[str, Any] = {
            "metric": c["best_metric"],
            "mode": c["best_mode"],
            "value": None,
            "step": None,
            "source": "validate" if validate is not None else "train_loss",
        }
        self.last_val: dict[str, float] | None = None
        self.last_val_step: int | None = None
        self.skipped_total = 0
        self.bad_streak, self.train_loss_acc = 0, [0.0, 0]
        self.elapsed_prior = 0.0
        self.started_at = datetime.datetime.now(datetime.timezone.utc).isoformat()
        self._git = ckpt.git_info() if self.main else {}

    # ------------------------------------------------------------------ setup helpers
    def _check_conf(self) -> None:
        c = self.conf
        if int(c["steps"]) < 0 or int(c["batch_size"]) < 1:
            raise ConfigError("steps must be >= 0 and batch_size >= 1")
        if int(c["batch_size"]) % self.env.world_size:
            raise ConfigError(
                f"batch_size is the global batch and must be divisible by the number of "
                f"processes: {c['batch_size']} % {self.env.world_size} != 0"
            )
        if float(c["best_tolerance"]) < 0:
            raise ConfigError(f"best_tolerance must be >= 0, got {c['best_tolerance']}")
        for key, choices in (
            ("amp", ("auto", "off", "bf16", "fp16")),
            ("best_mode", ("min", "max")),
        ):
            if c[key] not in choices:
                raise ConfigError(f"{key} must be one of {', '.join(choices)}, got {c[key]!r}")
        if c["lr_schedule"]["type"] not in ("exp", "constant"):
            raise ConfigError(
                f"unknown lr_schedule.type '{c['lr_schedule']['type']}'. Valid types: exp, constant"
            )
        for key in ("val_every", "log_every", "checkpoint_every", "max_bad_steps", "num_workers"):
            if int(c[key]) < 0:
                raise ConfigError(f"{key} must be >= 0, got {c[key]}")

    def _resolve_device(self) -> torch.device:
        return resolve_device(
            self.conf["device"], self.env.local_rank if self.env.enabled else None
        )

    def _resolve_amp(self) -> torch.dtype | None:
        amp = self.conf["amp"]
        if amp == "off":
            return None
        if self.device.type != "cuda":
            if amp != "auto":
                log.info("amp=%s ignored: mixed precision is only used on CUDA", amp)
            return None
        if amp == "bf16" or (amp == "auto" and torch.cuda.is_bf16_supported()):
            return torch.bfloat16
        return torch.float16

    @property
    def amp_name(self) -> str:
        return {None: "off", torch.bfloat16: "bf16", torch.float16: "fp16"}[self.amp_dtype]

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type="cuda", dtype=self.amp_dtype)

    def _loader(self, start: int) -> DataLoader:
        c = self.conf
        return make_loader(
            self.train_set,
            self.collate_fn,
            batch_size=int(c["batch_size"]),
            seed=int(c["seed"]),
            start=start,
            stop=int(c["steps"]),
            rank=self.env.rank,
            world_size=self.env.world_size,
            num_workers=int(c["num_workers"]),
            pin_memory=self.device.type == "cuda",
        )

    # ------------------------------------------------------------------ state
    def state_dict(self, rng_all: list[dict]) -> dict:
        return {
            "format": 1,
            "step": self.step,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "rng": rng_all,
            "best": dict(self.best),
            "last_val": self.last_val,
            "last_val_step": self.last_val_step,
            "skipped_total": self.skipped_total,
            # mid-interval (checkpoint_every): what a resumed run needs to go on as this one would
            "bad_streak": self.bad_streak,
            "train_loss_acc": list(self.train_loss_acc),
            "anchor": {k: v.detach().cpu() for k, v in self.anchor.items()}
            if self.anchor is not None
            else None,
            "param_names": list(self.param_names),
            "elapsed_s": self.elapsed_prior + self._elapsed_this_run(),
            "started_at": self.started_at,
            "world_size": self.env.world_size,
            "amp": self.amp_name,
            "conf": json.loads(json.dumps(self.conf, default=str)),
        }

    def _without_now_frozen(self, st: dict) -> dict:
        """``st`` without the parameters it trained that the model now freezes, where those never
        had a gradient (so AdamW holds nothing for them: e.g. LightGlue's early-exit heads, which
        the matching loss never reaches, frozen since checkpoints that listed them were saved);
        any other difference in the trained parameters is refused."""
        saved = list(st.get("param_names") or [])
        current = set(self.param_names)
        frozen = {n for n, p in self.model.named_parameters() if not p.requires_grad}
        extra = [n for n in saved if n not in current]
        factors = {"lr_factors": {}, **st["conf"]}["lr_factors"]
        # AdamW numbers the parameters of its groups in order; the groups as lr_groups made them
        old_order = [n for _, g in lr_groups([(n, None) for n in saved], factors) for n, _ in g]
        old_index = {n: i for i, n in enumerate(old_order)}
        opt = st["optimizer"]
        untouched = all(old_index[n] not in opt["state"] for n in extra)
        if (
            not extra
            or not set(extra) <= frozen
            or not untouched
            or ([n for n in saved if n not in extra] != self.param_names)
        ):
            raise TrainingError(
                f"the checkpoint in {self.out_dir} was trained with another set of parameters "
                "(train_params or the model changed); resume needs the same model and "
                "train_params: rerun with the recipe it was started with, or delete the folder "
                "(or choose another --out) to start afresh"
            )
        new_groups = [[n for n, _ in g] for _, g in lr_groups(self.params, self.conf["lr_factors"])]
        new_index = {n: i for i, n in enumerate(n for g in new_groups for n in g)}
        state = {new_index[old_order[int(i)]]: v for i, v in opt["state"].items()}
        groups = [
            {**g, "params": [new_index[n] for n in names]}
            for g, names in zip(opt["param_groups"], new_groups)
        ]
        log.info("resuming without %d parameter(s) the model now freezes (never trained): %s",
                 len(extra), ", ".join(extra[:4]) + (" ..." if len(extra) > 4 else ""))  # fmt: skip
        return {**st, "param_names": list(self.param_names),
                "optimizer": {"state": state, "param_groups": groups}}  # fmt: skip

    def _load_state(self, model_state: dict[str, Tensor], st: dict) -> None:
        c = self.conf
        if st.get("param_names") != self.param_names:
            st = self._without_now_frozen(st)
        try:
            self.model.load_state_dict(model_state)
        except RuntimeError as e:
            raise TrainingError(f"checkpoint weights do not fit the model: {e}") from e
        saved_conf = {"lr_factors": {}, **st["conf"]}  # checkpoints from before lr_factors
        compared = ("batch_size", "seed", "lr", "weight_decay", "lr_schedule", "l2sp", "lr_factors")
        changed = [
            k for k in compared if saved_conf.get(k) != json.loads(json.dumps(c[k], default=str))
        ]
        if st.get("amp", self.amp_name) != self.amp_name:
            changed.append(f"amp ({st['amp']} -> {self.amp_name})")
        if changed:
            log.warning(
                "resuming with changed %s: the run continues with the new values and is no longer "
                "equivalent to an uninterrupted one",
                ", ".join(changed),
            )
        factors = [float(g["lr_factor"]) for g in self.optimizer.param_groups]
        saved_groups = len(st["optimizer"]["param_groups"])
        if saved_groups != len(factors):
            raise TrainingError(
                f"the checkpoint's optimizer has {saved_groups} parameter group(s), this run's "
                f"train.lr_factors make {len(factors)}: resume with the lr_factors it was "
                f"trained with ({saved_conf['lr_factors']})"
            )
        self.optimizer.load_state_dict(st["optimizer"])
        self.scheduler.load_state_dict(st["scheduler"])
        self.step = int(st["step"])
        restore_conf_lr(self.optimizer, self.scheduler, c, self.step, factors)
        if self.scaler.is_enabled() and st.get("scaler"):
            self.scaler.load_state_dict(st["scaler"])
        self.best = dict(st["best"])
        self.best["metric"], self.best["mode"] = c["best_metric"], c["best_mode"]
        self.last_val, self.last_val_step = st.get("last_val"), st.get("last_val_step")
        self.skipped_total = int(st.get("skipped_total", 0))
        self.bad_streak = int(st.get("bad_streak", 0))
        loss_sum, loss_n = st.get("train_loss_acc", (0.0, 0))
        self.train_loss_acc = [float(loss_sum), int(loss_n)]
        self.elapsed_prior = float(st.get("elapsed_s", 0.0))
        self.started_at = st.get("started_at", self.started_at)
        if float(c["l2sp"]) > 0:
            if st.get("anchor") is None:
                log.warning("l2sp is on but the checkpoint has no anchor: anchoring at step %d",
                            self.step)  # fmt: skip
            else:
                self.anchor = {k: v.to(self.device) for k, v in st["anchor"].items()}
        rngs = st.get("rng") or []
        if len(rngs) == self.env.world_size:
            set_rng_state(rngs[self.env.rank], self.device)
        else:
            log.warning(
                "checkpoint has RNG states for %d process(es), this run has %d: reseeding",
                len(rngs),
                self.env.world_size,
            )
            seed_globals(derive_seed(TAG_RANK, int(c["seed"]), self.env.rank, self.step))

    def _elapsed_this_run(self) -> float:
        return time.perf_counter() - self._t_start if hasattr(self, "_t_start") else 0.0

    # ------------------------------------------------------------------ one step
    def _train_step(self, batch: Any) -> dict[str, float] | None:
        """Forward, backward, update. Returns the logged values, or None if the step was skipped."""
        c = self.conf
        self.optimizer.zero_grad(set_to_none=True)
        with self._autocast():
            pred = self.net(batch)
            losses = self.model.loss(pred, batch)
        if not isinstance(losses, Mapping) or "total" not in losses:
            raise TrainingError(
                f"{type(self.model).__name__}.loss() must return a dict with a 'total' entry "
                f"(per-pair tensor of shape (B,)); got {type(losses).__name__} "
                f"{list(losses) if isinstance(losses, Mapping) else ''}"
            )
        total = losses["total"].float().mean()
        objective = total
        reg = None
        if self.anchor is not None:
            reg = l2sp_penalty(self.params, self.anchor)
            objective = total + float(c["l2sp"]) * reg
        local_bad = not bool(torch.isfinite(objective.detach()))
        flag = torch.tensor([float(local_bad)], device=self.device)
        n_bad = int(dist_utils.all_reduce_sum(flag).item())
        if n_bad:
            terms = {
                k: float(v.detach().float().mean())
                for k, v in losses.items()
                if isinstance(v, Tensor)
            }
            if local_bad:
                bad_in = _nonfinite_keys(batch)
                where = f" (rank {self.env.rank})" if self.env.enabled else ""
                log.warning(
                    "step %d%s: non-finite loss %s%s",
                    self.step + 1,
                    where,
                    {k: v for k, v in terms.items() if not math.isfinite(v)} or terms,
                    f"; non-finite values in batch keys {bad_in}" if bad_in else "",
                )
            self._skip("non-finite loss" + (f" on {n_bad} rank(s)" if self.env.enabled else ""))
            return None

        self.scaler.scale(objective).backward()
        if self.scaler.is_enabled():
            self.scaler.unscale_(self.optimizer)
        clip = float(c["grad_clip"])
        grad_norm = torch.nn.utils.clip_grad_norm_(
            [p for _, p in self.params], clip if clip > 0 else math.inf
        )
        gn = float(grad_norm)
        if not math.isfinite(gn) and not self.scaler.is_enabled():
            # (with a GradScaler, inf gradients are routine: it skips the update and lowers the
            # scale by itself)
            self._skip(f"non-finite gradient norm ({gn})")
            return None
        self.scaler.step(self.optimizer)
        self.scaler.update()
        scheduler_step(self.scheduler)
        self.bad_streak = 0
        out = {"loss": float(total.detach())}
        for k, v in losses.items():
            if k != "total" and isinstance(v, Tensor):
                out[f"loss/{k}"] = float(v.detach().float().mean())
        if reg is not None:
            out["l2sp"] = float(reg.detach())
        out["grad_norm"] = gn
        return out

    def _skip(self, why: str) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        scheduler_step(self.scheduler)
        self.bad_streak += 1
        self.skipped_total += 1
        limit = int(self.conf["max_bad_steps"])
        if self.main:
            log.warning(
                "step %d skipped (no update): %s; %d in a row (max_bad_steps=%d)",
                self.step + 1,
                why,
                self.bad_streak,
                limit,
            )
        if self.bad_streak > limit:
            ptr = ckpt.read_pointer(self.out_dir) if self.main else None
            last = f"step {ptr['step']} in {self.out_dir}" if ptr else "none yet"
            raise TrainingError(
                f"training diverged: {self.bad_streak} consecutive steps with {why} "
                f"(step {self.step + 1 - self.bad_streak + 1}..{self.step + 1}, more than "
                f"max_bad_steps={limit}). Things to try: a lower lr (now {self.conf['lr']}), "
                f"amp=off (now {self.amp_name}), a smaller grad_clip "
                f"(now {self.conf['grad_clip']}), "
                "or check the data and ground truth for NaN/inf or empty samples. "
                f"Last good checkpoint: {last}."
            )

    # ------------------------------------------------------------------ validation & best
    def _run_validation(self) -> dict[str, float] | None:
        result: Any = None
        if self.main and self.validate is not None:
            try:
                was_training = self.model.training
                self.model.eval()
                with torch.no_grad(), rng_preserved(self.device):
                    raw = self.validate(self.model)
                self.model.train(was_training)
                result = _numeric_metrics(raw)
            except Exception as e:  # noqa: BLE001 - re-raised on every rank below
                if not self.env.enabled:
                    raise
                result = f"validation failed on rank 0: {type(e).__name__}: {e}"
        result = dist_utils.broadcast_object(result)
        if isinstance(result, str):
            raise TrainingError(result)
        return result

    def _update_best(self, val: dict[str, float] | None, train_loss: float | None) -> bool:
        key, mode = self.conf["best_metric"], self.conf["best_mode"]
        if val is not None:
            if key not in val:
                raise TrainingError(
                    f"best_metric '{key}' is not among the validation metrics "
                    f"({', '.join(val) or 'none'}); set best_metric to one of them"
                )
            value, source = val[key], "validate"
        elif self.validate is None:
            value, source = train_loss, "train_loss"
            if mode != "min" or key != "loss":
                source = "train_loss (no validate given)"
            mode = "min"  # a loss: best_mode belongs to the validation metric it stands in for
        else:
            return False
        if value is None or not math.isfinite(value):
            return False
        top = self.best.get("top", self.best.get("value"))
        start = self.best.get("start_value")
        better = is_better(value, top, start, mode, float(self.conf["best_tolerance"]))
        if better:
            self.best.update(value=float(value), step=self.step, source=source)
        self.best["top"] = float(new_top(value, top, mode))
        return better

    # ------------------------------------------------------------------ checkpoint & card
    def _checkpoint(self, improved: bool, validated: bool = False) -> None:
        t = time.perf_counter()
        rng_all = dist_utils.gather_objects(rng_state(self.device))  # also a barrier
        if self.main:
            state = self.state_dict(rng_all)
            extra = {"best_metric": self.best["metric"], "best_value": self.best["value"],
                     "best_step": self.best["step"]}  # fmt: skip
            keep = validated and bool(self.conf["keep_validated"])
            ckpt.save_checkpoint(
                self.out_dir, self.step, self.model.state_dict(), state, improved, extra, keep
            )
            ckpt.write_card(self.out_dir, self.card_dict())
            if self.tb is not None:
                self.tb.flush()
        dist_utils.barrier()
        self.t_ckpt += time.perf_counter() - t

    def card_dict(self) -> dict:
        card = dict(self.card)
        card.update(
            {
                "steps": self.step,
                "best": dict(self.best),
                "last_val": self.last_val,
                "last_val_step": self.last_val_step,
                "time": {
                    "elapsed_s": round(self.elapsed_prior + self._elapsed_this_run(), 3),
                    "started_at": self.started_at,
                    "updated_at": datetime.datetime.now(datetime.timezone.utc).isoformat(),
                },
                "git": self._git,
                "world_size": self.env.world_size,
                "device": str(self.device),
                "amp": self.amp_name,
                "trainer_conf": self.conf,
            }
        )
        return card

    # ------------------------------------------------------------------ fit
    def _load_or_check(self, resume: bool) -> Any:
        """Rank 0 reads the checkpoint (or finds a reason to refuse); broadcast to all ranks."""
        payload: Any = None
        if self.main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            try:
                if resume:
                    payload = ckpt.load_checkpoint(self.out_dir)
                    if payload is None:
                        log.warning("resume: no checkpoint in %s, starting from step 0",
                                    self.out_dir)  # fmt: skip
                elif (ptr := ckpt.read_pointer(self.out_dir)) is not None:
                    payload = (
                        f"{self.out_dir} already holds a checkpoint at step {ptr['step']}: "
                        "resume it (fit(resume=True), --resume) or choose an empty output folder"
                    )
            except ckpt.CheckpointError as e:
                payload = str(e)
        payload = dist_utils.broadcast_object(payload)
        if isinstance(payload, str):
            raise TrainingError(payload)
        return payload

    def fit(self, resume: bool = False) -> dict:
        """Train until ``conf["steps"]``; ``resume`` continues from the latest checkpoint.

        Returns a summary: ``steps``, ``best`` (metric, mode, value, step, source), ``last_val``,
        ``skipped_steps`` and ``timings`` (``wall_s``, ``data_wait_s``, ``data_wait_frac``,
        ``val_s``, ``checkpoint_s``, ``steps_per_s``, ``total_elapsed_s``) of this run of the
        process (a resume starts another).

        Raises:
            TrainingError: on divergence (see ``max_bad_steps``), a bad model output, a checkpoint
                that does not fit, or (without ``resume``) an output folder that already holds
                a checkpoint.
        """
        c = self.conf
        steps = int(c["steps"])
        loaded = self._load_or_check(resume)
        self.bad_streak, self.train_loss_acc = 0, [0.0, 0]
        if loaded is not None:
            _, model_state, st = loaded
            self._load_state(model_state, st)
        else:
            seed_globals(derive_seed(TAG_RANK, int(c["seed"]), self.env.rank))
        start = self.step
        self.t_val = self.t_ckpt = self.t_wait = 0.0
        self._t_start = time.perf_counter()
        self.tb = None
        metrics = None
        if self.main:
            ckpt.refresh_views(self.out_dir)
            ckpt.prune(self.out_dir)
            metrics = MetricsLog(self.out_dir, keep_until=start)
            self.tb = open_tensorboard(self.out_dir, purge_step=start if start else None)
        if loaded is not None and self.validate is not None:
            before = loaded[2]["conf"]
            changed = {k: (before.get(k), c[k]) for k in SELECTION_KEYS if before.get(k) != c[k]}
            if changed:
                self._reselect_best(changed)
        if start >= steps:
            if start > steps:
                log.warning(
                    "checkpoint is at step %d, beyond steps=%d: nothing to do", start, steps
                )
            if self.main and loaded is not None:
                ckpt.write_card(self.out_dir, self.card_dict())
            return self._summary(start)

        if start == 0 and c["validate_at_start"] and self.validate is not None:
            self._validate_start(metrics)
        self.model.train()
        pbar = tqdm(
            total=steps,
            initial=start,
            desc="train",
            dynamic_ncols=True,
            disable=not (self.main and c["progress"]),
        )
        log_every, val_every = int(c["log_every"]), int(c["val_every"])
        ck_every = int(c["checkpoint_every"])
        acc: dict[str, float] = {}
        acc_n = acc_skipped = 0
        acc_wait = 0.0
        t_interval = time.perf_counter()
        non_blocking = self.device.type == "cuda"
        try:
            it = iter(self._loader(start))
            while self.step < steps:
                lr = self.optimizer.param_groups[0]["lr"]
                tw = time.perf_counter()
                batch = next(it)
                wait = time.perf_counter() - tw
                self.t_wait += wait
                acc_wait += wait
                batch = to_device(batch, self.device, non_blocking)
                stats = self._train_step(batch)
                self.step += 1
                s = self.step
                if stats is None:
                    acc_skipped += 1
                else:
                    for k, v in stats.items():
                        acc[k] = acc.get(k, 0.0) + v
                    acc_n += 1
                    self.train_loss_acc[0] += stats["loss"]
                    self.train_loss_acc[1] += 1

                row: dict[str, Any] = {}
                if (log_every and s % log_every == 0) or s == steps:
                    keys = sorted(acc)
                    vec = torch.tensor(
                        [acc[k] for k in keys] + [acc_n, acc_skipped, acc_wait], dtype=torch.float64
                    )
                    if self.env.enabled:  # mean over ranks (equal slices: = global batch mean)
                        vec = dist_utils.all_reduce_sum(vec) / self.env.world_size
                    now = time.perf_counter()
                    n_done = acc_n + acc_skipped
                    row = {
                        "step": s,
                        "time": round(self.elapsed_prior + now - self._t_start, 3),
                        "epoch": round(s * int(c["batch_size"]) / len(self.train_set), 4),
                        "lr": lr,
                        **{k: float(vec[i]) / max(1.0, float(vec[-3])) for i, k in enumerate(keys)},
                        "skipped": int(round(float(vec[-2]))),
                        "data_wait_s": round(float(vec[-1]), 4),
                        "data_frac": round(float(vec[-1]) / max(now - t_interval, 1e-9), 4),
                        "step_s": round((now - t_interval) / max(n_done, 1), 5),
                    }
                    pbar.set_postfix(
                        loss=f"{row['loss']:.4g}" if "loss" in row else "nan", lr=f"{lr:.3g}"
                    )
                    acc, acc_n, acc_skipped, acc_wait = {}, 0, 0, 0.0
                    t_interval = now

                is_val = (val_every and s % val_every == 0) or s == steps
                if is_val:
                    tv = time.perf_counter()
                    val = self._run_validation()
                    self.t_val += time.perf_counter() - tv
                    train_loss = torch.tensor(
                        [self.train_loss_acc[0], float(self.train_loss_acc[1])],
                        dtype=torch.float64,
                    )
                    train_loss = dist_utils.all_reduce_sum(train_loss)
                    mean_train = float(train_loss[0] / train_loss[1]) if train_loss[1] else None
                    self.train_loss_acc = [0.0, 0]
                    if val is not None:
                        self.last_val, self.last_val_step = val, s
                        row.setdefault("step", s)
                        row.setdefault(
                            "time", round(self.elapsed_prior + self._elapsed_this_run(), 3)
                        )
                        row.update({f"val/{k}": v for k, v in val.items()})
                    improved = self._update_best(val, mean_train)
                    self._checkpoint(improved, validated=val is not None)
                elif ck_every and s % ck_every == 0:
                    self._checkpoint(False)

                if row and self.main:
                    assert metrics is not None
                    metrics.append(row)
                    if self.tb is not None:
                        log_scalars(self.tb, row, s)
                pbar.update(1)
        finally:
            pbar.close()
            if self.tb is not None:
                self.tb.close()
        return self._summary(start)

    def _validate_start(self, metrics: MetricsLog | None) -> None:
        """Validate the starting weights; they become ``best`` (step 0) and the value that a
        later checkpoint must beat (``best.start_value``); a step-0 checkpoint holds them."""
        tv = time.perf_counter()
        val = self._run_validation()
        self.t_val += time.perf_counter() - tv
        if val is None:
            return
        key = self.conf["best_metric"]
        if key not in val:
            raise TrainingError(
                f"best_metric '{key}' is not among the validation metrics "
                f"({', '.join(val) or 'none'}); set best_metric to one of them"
            )
        self.last_val, self.last_val_step = val, 0
        value = float(val[key])
        if math.isfinite(value):
            self.best.update(value=value, step=0, source="validate (start)", top=value)
            self.best["start_value"] = value
        self._checkpoint(math.isfinite(value), validated=True)
        if self.main and metrics is not None:
            metrics.append({"step": 0, "time": 0.0, **{f"val/{k}": v for k, v in val.items()}})

    def _reselect_best(self, changes: Mapping[str, tuple[Any, Any]]) -> None:
        """Choose ``best`` again after a resume changed the selection keys ``changes`` (``{key:
        (before, now)}``), without training: the rule is replayed (:func:`replay_best`) on the
        validation values of ``metrics.jsonl`` and ``best`` points at the kept weights
        (``train.keep_validated``) of the step it picks."""
        said = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changes.items())
        result: Any = None
        if self.main:
            key = self.conf["best_metric"]
            logged = [h for h in validation_history(self.out_dir) if h["step"] <= self.step]
            values = [(h["step"], float(h[key])) for h in logged
                      if isinstance(h.get(key), numbers.Real)]  # fmt: skip
            kept = (ckpt.read_pointer(self.out_dir) or {}).get("validated") or {}
            missing = [s for s, _ in values if str(s) not in kept]
            if not values or values[0][0] != 0 or missing:
                result = (
                    f"{self.out_dir}: the rule that picks best changed ({said}), but "
                    + (f"the weights of validated steps {missing} were not kept "
                       "(train.keep_validated was off)" if missing else
                       f"metrics.jsonl has no val/{key} of the starting weights (step 0)")
                    + ", so best cannot be chosen again without training; resume with the "
                    "run's own values, or train afresh into another folder"
                )  # fmt: skip
            else:
                result = replay_best(values, self.conf["best_mode"], self.conf["best_tolerance"])
                if result["step"] != self.best.get("step"):
                    ckpt.point_best_at(self.out_dir, int(result["step"]))
                log.warning("the rule that picks best changed (%s): best is chosen again among "
                            "%d kept validated checkpoints: step %s (was %s)", said, len(values),
                            result["step"], self.best.get("step"))  # fmt: skip
        result = dist_utils.broadcast_object(result)
        if isinstance(result, str):
            raise TrainingError(result)
        self.best.update(result, source="validate (chosen again: " + said + ")")
        self._checkpoint(False)

    def _summary(self, start: int) -> dict:
        wall = self._elapsed_this_run()
        done = self.step - start
        return {
            "steps": self.step,
            "steps_this_run": done,
            "best": dict(self.best),
            "last_val": self.last_val,
            "last_val_step": self.last_val_step,
            "skipped_steps": self.skipped_total,
            "out_dir": str(self.out_dir),
            "device": str(self.device),
            "amp": self.amp_name,
            "world_size": self.env.world_size,
            "timings": {
                "wall_s": round(wall, 3),
                "data_wait_s": round(self.t_wait, 3),
                "data_wait_frac": round(self.t_wait / wall, 4) if wall > 0 else 0.0,
                "val_s": round(self.t_val, 3),
                "checkpoint_s": round(self.t_ckpt, 3),
                "steps_per_s": round(done / wall, 3) if wall > 0 else 0.0,
                "total_elapsed_s": round(self.elapsed_prior + wall, 3),
            },
        }
