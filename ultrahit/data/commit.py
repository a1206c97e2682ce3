"""Saving a staged episode into the dataset: plan first, then idempotent steps.

:func:`plan_commit` decides everything about the save (episode row with statistics, task
list, target data and metadata files) without touching the dataset; the writer stores the
plan in the journal. :func:`apply_commit` then performs the steps, each of which first checks
whether it is already done, so a save interrupted at any point is finished by running
:func:`apply_commit` again with the same plan (see :mod:`ultrahit.data.writer`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..core.atomic import atomic_write_parquet
from . import stats as _stats
from .journal import EpisodeJournal
from .layout import DatasetFormatError, FileRef
from .meta import EpisodeMeta, episodes_table
from .schema import DatasetSchema


class _Config(Protocol):
    episodes_per_meta_file: int
    row_group_size: int


class CommitTarget(Protocol):
    """What a save needs of the dataset it goes into (:class:`~ultrahit.data.DatasetWriter`
    provides it). A protocol rather than the writer class, so that this module does not
    import the writer that imports it."""

    root: Path
    schema: DatasetSchema
    config: _Config
    chunks_size: int
    data_files_size_in_mb: float
    rows: list[dict[str, Any]]
    tasks: list[str]

    @property
    def num_episodes(self) -> int: ...

    @property
    def total_frames(self) -> int: ...

    def write_dataset_meta(self) -> None:
        """Rewrite tasks, stats and info from ``rows`` and ``tasks``."""

PLAN_VERSION = 1
# Rough bytes per frame of the non-image columns, for the file-size rule.
_ROW_OVERHEAD_BYTES = 200


def data_ref(row: dict[str, Any]) -> FileRef:
    """Data file of an episode row."""
    return FileRef(row["data/chunk_index"], row["data/file_index"])


def meta_ref(row: dict[str, Any]) -> FileRef:
    """Episodes-metadata file of an episode row."""
    return FileRef(row["meta/episodes/chunk_index"], row["meta/episodes/file_index"])


def _episode_stats(writer: CommitTarget, frames: pa.Table, episode_index: int, from_index: int,
                   task_index: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    n = frames.num_rows
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, ft in writer.schema.features.items():
        if ft.is_image:
            hist = np.asarray(frames.column(f"__hist__/{key}").combine_chunks().flatten().to_numpy())
            # [3, 1, 1] even for a one-channel image: LeRobot's tools need it (see stats.py)
            out[key] = _stats.as_rgb_stats(_stats.image_stats_from_histograms(hist.reshape(n, ft.shape[2], 256)))
        else:
            out[key] = _stats.numeric_stats(_column_values(frames, key, ft.shape[0]))
    out["timestamp"] = _stats.numeric_stats(frames.column("timestamp").to_numpy().reshape(n, 1))
    out["frame_index"] = _stats.numeric_stats(np.arange(n).reshape(n, 1))
    out["episode_index"] = _stats.numeric_stats(np.full((n, 1), episode_index))
    out["index"] = _stats.numeric_stats(np.arange(from_index, from_index + n).reshape(n, 1))
    out["task_index"] = _stats.numeric_stats(task_index.reshape(n, 1))
    return out


def _column_values(table: pa.Table, key: str, dim: int) -> np.ndarray:
    """Numeric column as ``[n, dim]`` numpy array (scalar or fixed-size-list column)."""
    col = table.column(key).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return np.asarray(col.flatten().to_numpy(zero_copy_only=False)).reshape(len(col), dim)
    return np.asarray(col.to_numpy(zero_copy_only=False)).reshape(len(col), 1)


def _stage2_start(writer: CommitTarget, frames: pa.Table, given: int | None) -> int:
    if "label.stage" not in writer.schema.features:
        return -1 if given is None else int(given)
    stage = _column_values(frames, "label.stage", 1)[:, 0]
    where = np.flatnonzero(stage == 2)
    derived = int(where[0]) if where.size else -1
    if given is not None and int(given) != derived:
        raise ValueError(f"stage2_start_frame={given} disagrees with label.stage, where stage 2 starts at "
                         f"frame {derived} (-1: never); omit it to use the label")
    return derived


def plan_commit(writer: CommitTarget, journal: EpisodeJournal, frames: pa.Table, meta: EpisodeMeta,
                success: bool, stage2_start_frame: int | None, recovered: bool) -> dict[str, Any]:
    """Decide the save of ``journal``'s episode; JSON-able, nothing is written."""
    ep = journal.episode_index
    if ep != writer.num_episodes:
        raise DatasetFormatError(f"journal is for episode {ep} but the next episode index is {writer.num_episodes}")
    n = frames.num_rows
    frame_tasks = frames.column("task").to_pylist()
    tasks = list(writer.tasks)
    for t in frame_tasks:
        if t not in tasks:
            tasks.append(t)
    task_of = {t: i for i, t in enumerate(tasks)}
    task_index = np.array([task_of[t] for t in frame_tasks], dtype=np.int64)
    from_index = writer.total_frames
    stage2 = _stage2_start(writer, frames, stage2_start_frame)

    # data file: append to the last one unless that would pass the size limit
    last = writer.rows[-1] if writer.rows else None
    dref = data_ref(last) if last else FileRef(0, 0)
    rows_in_data = sum(r["length"] for r in writer.rows if data_ref(r) == dref)
    path = dref.data_path(writer.root)
    if last is not None and path.exists():
        image_bytes = sum(frames.column(k).combine_chunks().nbytes for k in writer.schema.image_keys)
        new_mb = (image_bytes + n * _ROW_OVERHEAD_BYTES) / 2**20
        if path.stat().st_size / 2**20 + new_mb > writer.data_files_size_in_mb:
            dref, rows_in_data = dref.next(writer.chunks_size), 0
    mref = meta_ref(last) if last else FileRef(0, 0)
    rows_in_meta = sum(1 for r in writer.rows if meta_ref(r) == mref)
    if rows_in_meta >= writer.config.episodes_per_meta_file:
        mref, rows_in_meta = mref.next(writer.chunks_size), 0

    row: dict[str, Any] = {
        "episode_index": ep,
        "tasks": list(dict.fromkeys(frame_tasks)),
        "length": n,
        "data/chunk_index": dref.chunk,
        "data/file_index": dref.file,
        "dataset_from_index": from_index,
        "dataset_to_index": from_index + n,
        "success": bool(success),
        "stage2_start_frame": stage2,
        "subject_id": meta.subject_id,
        "subject_json": meta.subject_json,
        "start_condition": meta.start_condition,
        "motion_json": meta.motion_json,
        "operator": meta.operator,
        "notes": meta.notes,
        "split": meta.split,
        "software_version": meta.software_version,
        "recorded_at": journal.header.get("recorded_at", ""),
        "recovered": bool(recovered),
        "meta/episodes/chunk_index": mref.chunk,
        "meta/episodes/file_index": mref.file,
    }
    ep_stats = _episode_stats(writer, frames, ep, from_index, task_index)
    return {
        "version": PLAN_VERSION,
        "row": row,
        "stats": _stats.to_jsonable(ep_stats),
        "tasks": tasks,
        "data_rows_before": rows_in_data,
        "meta_rows_before": rows_in_meta,
    }


def data_table(writer: CommitTarget, frames: pa.Table, plan: dict[str, Any]) -> pa.Table:
    """The episode's rows in the final data-file layout."""
    row = plan["row"]
    n = frames.num_rows
    task_of = {t: i for i, t in enumerate(plan["tasks"])}
    cols: list[pa.Array] = []
    names = [f"frame-{i:06d}.png" for i in range(n)]
    schema = writer.schema.arrow_schema()
    for key, ft in writer.schema.features.items():
        col = frames.column(key).combine_chunks()
        if ft.is_image:
            col = pa.StructArray.from_arrays([col, pa.array(names, type=pa.string())], names=["bytes", "path"])
        cols.append(col.cast(schema.field(key).type))
    cols.append(frames.column("timestamp").combine_chunks().cast(pa.float32()))
    cols.append(pa.array(np.arange(n, dtype=np.int64)))
    cols.append(pa.array(np.full(n, row["episode_index"], dtype=np.int64)))
    cols.append(pa.array(np.arange(row["dataset_from_index"], row["dataset_to_index"], dtype=np.int64)))
    cols.append(pa.array(np.array([task_of[t] for t in frames.column("task").to_pylist()], dtype=np.int64)))
    return pa.Table.from_arrays(cols, schema=schema)


def apply_commit(writer: CommitTarget, journal: EpisodeJournal, plan: dict[str, Any],
                 frames: pa.Table | None) -> None:
    """Perform (or finish) the planned save, then delete the journal."""
    if plan.get("version") != PLAN_VERSION:
        raise DatasetFormatError(f"{journal.path}: unknown commit plan version {plan.get('version')!r}")
    stats = _stats.from_jsonable(plan["stats"])
    # a plan left by an older writer may hold grey-image statistics of shape [1, 1, 1]
    stats = {k: (_stats.as_rgb_stats(v) if k in writer.schema.image_keys else v) for k, v in stats.items()}
    row = {**plan["row"], "stats": stats}
    ep = row["episode_index"]
    if ep > writer.num_episodes:
        raise DatasetFormatError(f"{journal.path}: plan for episode {ep} but the dataset has {writer.num_episodes}")
    already_listed = ep < writer.num_episodes
    if not already_listed:
        if frames is None:
            raise DatasetFormatError(f"{journal.path}: commit plan without staged frames")
        _write_data(writer, data_ref(row), data_table(writer, frames, plan), plan["data_rows_before"], ep)
        mref = meta_ref(row)
        same_file = [r for r in writer.rows if meta_ref(r) == mref]
        if len(same_file) != plan["meta_rows_before"]:
            raise DatasetFormatError(f"episodes file {mref.episodes_path(writer.root)} has {len(same_file)} rows, "
                                     f"plan expected {plan['meta_rows_before']}")
        atomic_write_parquet(mref.episodes_path(writer.root), episodes_table([*same_file, row], writer.schema),
                             compression="snappy")
        writer.rows.append(row)
    writer.tasks = list(plan["tasks"])
    writer.write_dataset_meta()
    journal.remove(writer.root)


def _write_data(writer: CommitTarget, ref: FileRef, new: pa.Table, rows_before: int, ep: int) -> None:
    path: Path = ref.data_path(writer.root)
    if path.exists():
        try:
            present = pq.read_table(path, columns=["episode_index"]).column("episode_index").to_numpy()
        except (pa.ArrowInvalid, OSError) as e:
            raise DatasetFormatError(f"data file {path} cannot be read: {e}") from e
        if np.any(present == ep):
            return  # done before the interruption
        if len(present) != rows_before:
            raise DatasetFormatError(f"data file {path} has {len(present)} rows, expected {rows_before} "
                                     "(rows not listed in the episodes table); refusing to modify it")
        old = pq.read_table(path).cast(new.schema)
        table = pa.concat_tables([old, new])
    else:
        if rows_before != 0:
            raise DatasetFormatError(f"data file {path} is missing but should hold {rows_before} rows")
        table = new
    atomic_write_parquet(path, table, row_group_size=writer.config.row_group_size, compression="snappy")
