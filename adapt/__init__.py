"""omniglue-adapt's matcher side; the Python API (:mod:`adapt.api`) is importable from here:
``adapt.load``, ``adapt.finetune``, ``adapt.evaluate``.

They are resolved on first use, so ``import adapt.cli`` (or any submodule) does not import torch
through this file.
"""

from __future__ import annotations

from typing import Any

_API = ("load", "finetune", "evaluate", "Matcher")


def __getattr__(name: str) -> Any:
    if name in _API:
        from adapt import api

        return getattr(api, name)
    raise AttributeError(f"module 'adapt' has no attribute {name!r}")


__all__ = list(_API)
