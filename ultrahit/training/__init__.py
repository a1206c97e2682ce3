"""``ultrahit train``: the training recipes of the UltraHiT hierarchy and the E2E baseline.

* :func:`train_run` trains a run folder (all models or one) from a dataset and a preset.
* :data:`PRESETS` / :func:`get_preset`: ``paper``, ``cpu``, ``tiny``; :func:`read_preset` reads
  the one a run folder records.
* :class:`FrameTable`: a dataset's frames decoded and resized once, with labels.

The names are loaded on first use (PEP 562): the CLI builds its parser from
``training.presets`` (:mod:`ultrahit.cli.train`) without importing torch, so ``ultrahit --help`` and the
commands that never train stay fast and keep working whatever the training code's state.
"""
from __future__ import annotations

from ..core.lazy import lazy_names

_HOME = {"FrameTable": "data", "TrainingDataError": "data", "dataset_fingerprint": "data",
         "PRESETS": "presets", "TrainPreset": "presets", "get_preset": "presets", "read_preset": "presets",
         "train_run": "run"}

__all__ = sorted(_HOME)
__getattr__, __dir__ = lazy_names(__name__, globals(), _HOME)
