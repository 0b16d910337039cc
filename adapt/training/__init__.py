"""The generic training engine: :class:`Trainer`, checkpoints and ``torchrun`` support.

Used by ``adapt finetune`` and ``adapt pretrain`` alike; it knows nothing of matchers, features
or evaluation (see :mod:`adapt.training.engine` for the model/data contract). The modules, each
importing only those listed before it: ``checkpoint`` and ``distributed`` (output folder,
``torchrun``), ``seeding``, ``loading`` (data order), ``optim`` (what is trained and how),
``metrics_log``, and ``engine`` (the :class:`Trainer` that puts them together).
"""

from .checkpoint import (
    CheckpointError,
    WeightsError,
    load_checkpoint,
    load_weights,
    read_card,
    save_weights,
)
from .distributed import DistEnv, is_main_process
from .engine import Trainer, TrainingError
from .loading import StepBatchSampler
from .optim import lr_factor, lr_groups, select_trainable

__all__ = [
    "CheckpointError",
    "DistEnv",
    "StepBatchSampler",
    "Trainer",
    "TrainingError",
    "WeightsError",
    "is_main_process",
    "load_checkpoint",
    "load_weights",
    "lr_factor",
    "lr_groups",
    "read_card",
    "save_weights",
    "select_trainable",
]
