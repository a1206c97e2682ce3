"""``ultrahit train``: the training recipes of the UltraHiT hierarchy and the E2E baseline.

* :func:`train_run` trains a run folder (all models or one) from a dataset and a preset.
* :data:`PRESETS` / :func:`get_preset`: ``paper``, ``cpu``, ``tiny``.
* :class:`FrameTable`: a dataset's frames decoded and resized once, with labels.
"""
from .data import FrameTable, TrainingDataError, dataset_fingerprint
from .presets import PRESETS, TrainPreset, get_preset
from .run import MODEL_CHOICES, train_run

__all__ = ["MODEL_CHOICES", "PRESETS", "FrameTable", "TrainPreset", "TrainingDataError", "dataset_fingerprint",
           "get_preset", "train_run"]
