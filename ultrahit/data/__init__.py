"""Demonstration datasets: LeRobot v3.0 layout, lossless images, crash-safe writing.

Public API:

* :class:`DatasetSchema`, :class:`Feature`, :func:`ultrasound_schema`, :data:`DEFAULT_SCHEMA`
* :class:`DatasetWriter` (+ :class:`WriterConfig`, :class:`EpisodeMeta`)
* :class:`DatasetReader`
* :class:`SequenceSampler` (+ :class:`SequenceConfig`)
* :func:`import_ultrabot_csv`, :func:`export_ultrabot_csv`

Nothing here imports the simulation or the robot.
"""

from .layout import DatasetFormatError
from .meta import DEFAULT_TASK, EpisodeMeta
from .reader import DatasetReader
from .schema import (
    DEFAULT_SCHEMA,
    LABEL_ACTION_KEY,
    NO_ACTION,
    NUM_ACTIONS,
    ULTRASOUND_IMAGE_KEY,
    DatasetSchema,
    Feature,
    SchemaError,
    rollout_schema,
    ultrasound_schema,
)
from .sequences import SequenceConfig, SequenceSampler
from .ultrabot_csv import export_ultrabot_csv, import_ultrabot_csv
from .writer import DatasetLockedError, DatasetWriter, IncompleteEpisodeError, WriterConfig

__all__ = [
    "DEFAULT_SCHEMA", "DEFAULT_TASK", "LABEL_ACTION_KEY", "NO_ACTION", "NUM_ACTIONS", "ULTRASOUND_IMAGE_KEY",
    "DatasetFormatError", "DatasetLockedError", "DatasetReader", "DatasetSchema", "DatasetWriter",
    "EpisodeMeta", "Feature", "IncompleteEpisodeError", "SchemaError", "SequenceConfig",
    "SequenceSampler", "WriterConfig", "export_ultrabot_csv", "import_ultrabot_csv", "rollout_schema",
    "ultrasound_schema",
]
