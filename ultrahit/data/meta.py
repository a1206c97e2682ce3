"""Episode metadata, the episodes table (``meta/episodes/...``) and the tasks table.

Each saved episode is one row of the episodes table: LeRobot's columns (``episode_index``,
``tasks``, ``length``, ``data/chunk_index``, ``data/file_index``, ``dataset_from_index``,
``dataset_to_index``, ``stats/<feature>/<stat>``, ``meta/episodes/chunk_index``,
``meta/episodes/file_index``) followed by this project's columns, see :data:`EXTRA_COLUMNS`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .layout import EPISODES_DIR, SPLITS, TASKS_PATH, DatasetFormatError
from .schema import DatasetSchema
from .stats import STAT_KEYS

DEFAULT_TASK = "Scan the right internal carotid artery: bifurcation, then ICA longitudinal view"


def _software_version() -> str:
    try:
        from ultrahit import __version__
        return f"ultrahit {__version__}"
    except ImportError:  # package used outside the project tree
        return "ultrahit (unknown version)"


def _json_text(value: Any, what: str) -> str:
    """A JSON string from a JSON string or a JSON-able object; error names the field."""
    if isinstance(value, str):
        try:
            json.loads(value)
        except json.JSONDecodeError as e:
            raise ValueError(f"{what} must be valid JSON text or a dict/list; {e}") from e
        return value
    try:
        return json.dumps(value, sort_keys=True)
    except TypeError as e:
        raise ValueError(f"{what} must be JSON-serialisable: {e}") from e


@dataclass
class EpisodeMeta:
    """What the caller knows about an episode when it starts.

    Attributes:
        subject_id: identifier of the (simulated or real) subject.
        subject_json: the subject's parameters as JSON text (or a dict, converted).
        start_condition: how the scan started, e.g. ``"good"`` or ``"poor"``.
        motion_json: the patient-motion schedule as JSON text (or a list/dict, converted).
        operator: ``"expert-sim"`` for the simulated expert, else the person's name.
        notes: free text.
        split: ``"train"``, ``"val"`` or ``"test"``.
        task: the LeRobot task string of the episode's frames.
        software_version: version of the recording software (default: this package's).
    """

    subject_id: str = ""
    subject_json: Any = "{}"
    start_condition: str = ""
    motion_json: Any = "[]"
    operator: str = "expert-sim"
    notes: str = ""
    split: str = "train"
    task: str = DEFAULT_TASK
    software_version: str = field(default_factory=_software_version)

    def validated(self) -> EpisodeMeta:
        """A copy with JSON fields as text; raises ``ValueError`` naming the bad field."""
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        if not isinstance(self.operator, str) or not self.operator.strip():
            raise ValueError("operator must be 'expert-sim' or a person's name, got an empty value")
        if not isinstance(self.task, str) or not self.task.strip():
            raise ValueError("task must be a non-empty string")
        for name in ("subject_id", "start_condition", "notes", "software_version"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name} must be a string, got {type(getattr(self, name)).__name__}")
        return EpisodeMeta(
            subject_id=self.subject_id,
            subject_json=_json_text(self.subject_json, "subject_json"),
            start_condition=self.start_condition,
            motion_json=_json_text(self.motion_json, "motion_json"),
            operator=self.operator,
            notes=self.notes,
            split=self.split,
            task=self.task,
            software_version=self.software_version,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for the staging journal)."""
        return asdict(self)


# Our columns of the episodes table, with their arrow types.
EXTRA_COLUMNS: dict[str, pa.DataType] = {
    "success": pa.bool_(),
    "stage2_start_frame": pa.int64(),   # frame index where stage 2 starts; -1: never reached
    "subject_id": pa.string(),
    "subject_json": pa.string(),
    "start_condition": pa.string(),
    "motion_json": pa.string(),
    "operator": pa.string(),
    "notes": pa.string(),
    "split": pa.string(),
    "software_version": pa.string(),
    "recorded_at": pa.string(),         # ISO 8601 UTC time the episode started
    "recovered": pa.bool_(),            # saved by crash recovery, not by save_episode
}
# Values for datasets written by other tools (e.g. LeRobot itself), which lack our columns.
EXTRA_DEFAULTS: dict[str, Any] = {
    "success": None, "stage2_start_frame": -1, "subject_id": "", "subject_json": "{}", "start_condition": "",
    "motion_json": "[]", "operator": "", "notes": "", "split": "train", "software_version": "", "recorded_at": "",
    "recovered": False,
}
CORE_COLUMNS: dict[str, pa.DataType] = {
    "episode_index": pa.int64(),
    "tasks": pa.list_(pa.string()),
    "length": pa.int64(),
    "data/chunk_index": pa.int64(),
    "data/file_index": pa.int64(),
    "dataset_from_index": pa.int64(),
    "dataset_to_index": pa.int64(),
}
TAIL_COLUMNS: dict[str, pa.DataType] = {
    "meta/episodes/chunk_index": pa.int64(),
    "meta/episodes/file_index": pa.int64(),
}


def _stat_type(is_image: bool, stat: str) -> pa.DataType:
    if stat == "count":
        return pa.list_(pa.int64())
    if is_image:  # [C, 1, 1] nested lists, like LeRobot
        return pa.list_(pa.list_(pa.list_(pa.float64())))
    return pa.list_(pa.float64())


def episodes_arrow_schema(schema: DatasetSchema) -> pa.Schema:
    """Arrow schema of an episodes-metadata parquet file for datasets of ``schema``."""
    fields = [pa.field(k, t) for k, t in {**CORE_COLUMNS, **EXTRA_COLUMNS}.items()]
    for key, ft in schema.all_features().items():
        for stat in STAT_KEYS:
            fields.append(pa.field(f"stats/{key}/{stat}", _stat_type(ft.is_image, stat)))
    fields += [pa.field(k, t) for k, t in TAIL_COLUMNS.items()]
    return pa.schema(fields)


def episodes_table(rows: Sequence[Mapping[str, Any]], schema: DatasetSchema) -> pa.Table:
    """Episodes table from rows (``row["stats"]`` = ``{feature: {stat: array}}``)."""
    arrow_schema = episodes_arrow_schema(schema)
    columns: dict[str, list[Any]] = {f.name: [] for f in arrow_schema}
    for row in rows:
        for name in columns:
            if name.startswith("stats/"):
                _, key, stat = name.split("/")
                columns[name].append(np.asarray(row["stats"][key][stat]).tolist())
            else:
                columns[name].append(row[name])
    return pa.Table.from_pydict(columns, schema=arrow_schema)


def read_episode_rows(root: Path) -> list[dict[str, Any]]:
    """All rows of ``meta/episodes/*/*.parquet`` in file order, stats parsed back to arrays."""
    paths = sorted((Path(root) / EPISODES_DIR).glob("*/*.parquet"))
    rows: list[dict[str, Any]] = []
    for path in paths:
        try:
            table = pq.read_table(path)
        except (pa.ArrowInvalid, OSError) as e:
            raise DatasetFormatError(f"episodes file {path} cannot be read: {e}") from e
        for rec in table.to_pylist():
            row: dict[str, Any] = {"stats": {}, **EXTRA_DEFAULTS}
            for name, value in rec.items():
                if name.startswith("stats/"):
                    _, key, stat = name.split("/")
                    dtype = np.int64 if stat == "count" else np.float64
                    arr = np.asarray(value, dtype=dtype)
                    if arr.ndim == 3 and arr.shape[0] == 1:
                        # a grey image's statistics from before they were given per RGB channel
                        # (LeRobot's convention, see stats.py): repeat them, so that episodes old
                        # and new aggregate together
                        arr = np.repeat(arr, 3, axis=0)
                    row["stats"].setdefault(key, {})[stat] = arr
                elif name in EXTRA_DEFAULTS and value is None:
                    continue  # keep the default (null written by another tool)
                else:
                    row[name] = value
            rows.append(row)
    for i, row in enumerate(rows):
        if row["episode_index"] != i:
            raise DatasetFormatError(
                f"episodes table of {root} is out of order: row {i} has episode_index {row['episode_index']}")
    return rows


def tasks_table(tasks: Sequence[str]) -> pa.Table:
    """The tasks table as LeRobot writes it with pandas: index = task string, column task_index."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.string())],
                       metadata={"pandas": json.dumps(pandas_meta)})
    return pa.Table.from_pydict({"task_index": list(range(len(tasks))), "__index_level_0__": list(tasks)},
                                schema=schema)


def read_tasks(root: Path) -> list[str]:
    """Task strings in task_index order (empty list when the table does not exist yet)."""
    path = Path(root) / TASKS_PATH
    if not path.exists():
        return []
    table = pq.read_table(path)
    name_col = "__index_level_0__" if "__index_level_0__" in table.column_names else "task"
    if name_col not in table.column_names:
        raise DatasetFormatError(f"{path} has no task column (columns {table.column_names})")
    pairs = sorted(zip(table.column("task_index").to_pylist(), table.column(name_col).to_pylist(), strict=True))
    if [i for i, _ in pairs] != list(range(len(pairs))):
        raise DatasetFormatError(f"{path}: task_index values are not 0..{len(pairs) - 1}")
    return [t for _, t in pairs]
