"""``adapt confidence``: train a fine-tuned LightGlue's confidence heads for its own layers.

LightGlue stops early (``depth_confidence``) and prunes points (``width_confidence``) by asking
``token_confidence[i]`` whether each keypoint's layer-``i`` prediction already equals the final
one. Fine-tuning changes the layers but never trains those heads, so their answers are stale
(:func:`adapt.jobs.export.lightglue_run_settings` then turns early exit and pruning off). This
retrains only the heads, with LightGlue's recipe (glue-factory ``TokenConfidence.loss``): a
binary cross-entropy on "the argmax of layer ``i``'s assignment row (column) equals the final
layer's", on detached descriptors, for layers ``0 .. n-2``, over real (unpadded) keypoints.
Every other weight stays bit-identical, so the matches with early exit and pruning off do not
change; the card records ``confidence_heads.trained`` and the export then keeps LightGlue's
settings.

The training pairs are the checkpoint's own (its card's recipe and instances, from the render
and feature caches).
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from synth.config import Check

#: Training settings of :func:`train_confidence`.
CONFIDENCE_DEFAULTS: dict[str, Any] = {
    "steps": 300,
    "lr": 1e-3,  # Adam; the heads are 1 linear layer each
    "batch_size": 4,
    "seed": 0,
}


#: Value checks of :data:`CONFIDENCE_DEFAULTS`.
CONFIDENCE_CHECKS = {
    "steps": Check("int", low=1),
    "lr": Check("float", above=0),
    "batch_size": Check("int", low=1),
    "seed": Check("int", low=0),
}


class ConfidenceError(ValueError):
    """A checkpoint whose confidence heads cannot be trained here."""


def confidence_targets(
    la_now: Tensor, la_final: Tensor, mask0: Tensor, mask1: Tensor
) -> tuple[Tensor, Tensor]:
    """Whether each keypoint's best assignment at a layer equals the final layer's.

    Args:
        la_now, la_final: B x (N+1) x (M+1) log assignments (last row/column: dustbin).
        mask0, mask1: B x N / B x M bool, real keypoints.

    Returns:
        B x N and B x M float targets (1 = same argmax, dustbin included as a choice).
    """
    same0 = la_now[:, :-1, :].argmax(-1) == la_final[:, :-1, :].argmax(-1)
    same1 = la_now[:, :, :-1].argmax(-2) == la_final[:, :, :-1].argmax(-2)
    return (same0 & mask0).float(), (same1 & mask1).float()


def confidence_loss(model: Any, pred: dict[str, Any], mask0: Tensor, mask1: Tensor) -> Tensor:
    """Mean over layers ``0..n-2`` of the masked BCE of the heads' logits (one scalar).

    ``pred`` is a training-mode forward of :class:`adapt.models.lightglue.LightGlue` (it holds
    ``log_assignment_layers`` and ``descriptor_layers``).
    """
    layers, descs = pred["log_assignment_layers"], pred["descriptor_layers"]
    final = layers[-1].detach()
    total = 0.0
    for i, head in enumerate(model.net.token_confidence):
        t0, t1 = confidence_targets(layers[i].detach(), final, mask0, mask1)
        linear = head.token[0]  # the logit; the head's sigmoid is for inference
        d0, d1 = descs[i]
        for d, t, m in ((d0, t0, mask0), (d1, t1, mask1)):
            logit = linear(d.detach()).squeeze(-1)
            bce = F.binary_cross_entropy_with_logits(logit, t, reduction="none")
            total = total + (bce * m).sum() / m.sum().clamp(min=1) / 2
    return total / len(model.net.token_confidence)


def train_confidence(
    ckpt: str | Path,
    meshes: str | Path,
    out: str | Path,
    conf: dict[str, Any] | None = None,
    which: str = "best",
    progress: bool = True,
) -> dict[str, Any]:
    """Train the confidence heads of LightGlue checkpoint ``ckpt`` on its training pairs (the
    objects under ``meshes`` its card names) and write a new checkpoint folder ``out``.

    Returns the ``confidence_heads`` entry of the new card (steps, loss at start/end, the heads'
    accuracy on the validation pairs before/after).
    """
    from tqdm.auto import tqdm

    from adapt.core.weights import sha256_file
    from adapt.jobs.finetune import FinetuneJob
    from adapt.pairs.rendered import collate
    from adapt.training.checkpoint import load_weights, save_weights, write_card
    from adapt.training.checkpoint_folder import build_matcher, checkpoint_card, checkpoint_weights
    from adapt.training.lock import run_lock
    from synth.config import check_values, merge
    from synth.outputs import check_output_dir

    c = check_values(merge(CONFIDENCE_DEFAULTS, conf or {}, where="confidence."),
                     CONFIDENCE_CHECKS)  # fmt: skip
    card = checkpoint_card(ckpt)
    if card["matcher"]["name"] != "lightglue" or card["matcher"]["conf"]["guidance"] != "none":
        raise ConfidenceError(f"{ckpt}: only unguided LightGlue checkpoints have confidence heads")
    if "recipe" not in card or "instances" not in card:
        raise ConfidenceError(f"{ckpt}: the card has no recipe/instances to rebuild its pairs from")
    weights = checkpoint_weights(ckpt, which)
    out = check_output_dir(out, "--out")
    if (out / "card.json").exists():
        raise ConfidenceError(f"{out} already holds a checkpoint; choose another --out")
    job = FinetuneJob(meshes, card["recipe"], out, progress=progress)
    got = [r.mesh_id for r in job.train_objs]
    if got != card["instances"]["train"]:
        raise ConfidenceError(
            f"--meshes {meshes} gives training objects {got[:3]}..., the card names "
            f"{card['instances']['train'][:3]}...: pass the folder the checkpoint was trained on"
        )
    job.prepare()
    model = build_matcher(card)
    load_weights(weights, model, strict=True)
    heads = list(model.net.token_confidence.parameters())
    for p in model.parameters():
        p.requires_grad_(False)
    for p in heads:
        p.requires_grad_(True)
    opt = torch.optim.Adam(heads, lr=float(c["lr"]))
    rng = np.random.default_rng(int(c["seed"]))
    pairs = job.train_pairs
    before = head_accuracy(model, job.val_pairs or pairs)
    losses = []
    start = time.time()
    model.train()
    for _ in tqdm(range(int(c["steps"])), desc="confidence heads", disable=not progress):
        idx = rng.choice(len(pairs), min(int(c["batch_size"]), len(pairs)), replace=False)
        batch = collate([pairs[int(i)] for i in idx])
        with torch.no_grad():
            pred = model(batch)
        loss = confidence_loss(model, pred, batch["mask0"], batch["mask1"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    entry = {
        "trained": True,
        "steps": int(c["steps"]),
        "conf": c,
        "from": {"weights": str(weights), "sha256": sha256_file(weights)},
        "train_pairs": len(pairs),
        "loss_first": losses[0] if losses else None,
        "loss_last": float(np.mean(losses[-10:])) if losses else None,
        "accuracy_before": before,
        "accuracy_after": head_accuracy(model, job.val_pairs or pairs),
        "seconds": round(time.time() - start, 1),
    }
    model.eval()
    with run_lock(out):
        if (out / "card.json").exists():  # another run finished into it meanwhile
            raise ConfidenceError(f"{out} already holds a checkpoint; choose another --out")
        save_weights(out / "best.safetensors", model.state_dict())
        new_card = copy.deepcopy(card)
        new_card["confidence_heads"] = entry
        write_card(out, new_card)
    return entry


def head_accuracy(model: Any, pairs: Any) -> float:
    """Fraction (%) of real keypoints, over all layers 0..n-2 and ``pairs``, where the head's
    answer (confidence > 0.5) is right about "same prediction as the final layer"."""
    from adapt.pairs.rendered import collate

    was_training = model.training
    model.train()
    right = total = 0.0
    with torch.no_grad():
        for i in range(len(pairs)):
            batch = collate([pairs[i]])
            pred = model(batch)
            final = pred["log_assignment_layers"][-1]
            for k, head in enumerate(model.net.token_confidence):
                t = confidence_targets(pred["log_assignment_layers"][k], final, batch["mask0"],
                                       batch["mask1"])  # fmt: skip
                for d, tk, m in zip(
                    pred["descriptor_layers"][k], t, (batch["mask0"], batch["mask1"])
                ):
                    said = head.token(d).squeeze(-1) > 0.5
                    right += float(((said == tk.bool()) & m).sum())
                    total += float(m.sum())
    model.train(was_training)
    return 100.0 * right / max(total, 1.0)
