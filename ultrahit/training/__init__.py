"""``ultrahit train``: the training recipes of the UltraHiT hierarchy and the E2E baseline.

* :func:`train_run` trains a run folder (all models or one) from a dataset and a preset.
* :data:`PRESETS` / :func:`get_preset`: ``paper``, ``cpu``, ``tiny``.
* :class:`FrameTable`: a dataset's frames decoded and resized once, with labels.

The names are loaded on first use (PEP 562): the CLI builds its parser from
``training.presets`` and ``training.cli`` without importing torch, so ``ultrahit --help`` and the
commands that never train stay fast and keep working whatever the training code's state.
"""
from __future__ import annotations

import importlib
from typing import Any

_HOME = {"FrameTable": "data", "TrainingDataError": "data", "dataset_fingerprint": "data",
         "PRESETS": "presets", "TrainPreset": "presets", "get_preset": "presets",
         "MODEL_CHOICES": "run", "train_run": "run"}

__all__ = sorted(_HOME)


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_HOME[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME))
