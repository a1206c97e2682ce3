"""Crash-safe writer of LeRobot v3.0 datasets.

Usage::

    with DatasetWriter(root, DEFAULT_SCHEMA, fps=1.5) as w:        # new dataset
        w.start_episode(EpisodeMeta(subject_id="s001", split="train"))
        for frame in frames:
            w.add_frame(frame)                                     # dict: feature -> value
        w.save_episode(success=True)

    w = DatasetWriter.open(root)                                   # append to an existing one

Crash safety (a SIGKILL at any instant):

* Saved episodes are never rewritten in place: every file is replaced atomically
  (:mod:`ultrahit.core.atomic`), so no file under ``data/`` or ``meta/`` is ever torn.
* Frames of the episode being recorded go to a staging journal (:mod:`ultrahit.data.journal`)
  every ``flush_every_frames`` frames or ``flush_interval_s`` seconds, so a kill loses at
  most the frames recorded since the last flush.
* ``save_episode`` writes a commit plan into the journal before touching the dataset, then
  (1) rewrites the data file with the episode appended, (2) the episodes-metadata file,
  (3) ``tasks.parquet``, ``stats.json``, ``info.json``, (4) deletes the journal. Each step
  checks whether it was already done, so the next :meth:`DatasetWriter.open` finishes an
  interrupted save (roll forward). The episodes table is the source of truth: an episode
  exists once its row is there; readers ignore data rows past the last saved episode.
* An episode without a commit plan (killed while recording) is handled on the next open
  according to ``on_incomplete``: ``"save"`` (default: saved with ``success=False``,
  ``recovered=True`` and a note), ``"discard"``, ``"resume"`` (becomes the current episode
  again) or ``"raise"``. Each case is logged.
* A ``flock`` on ``.ultrahit/writer.lock`` keeps a second writer out; the kernel drops it
  when the process dies.

A writer is not thread-safe; use it from one thread.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import logging
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..core.atomic import atomic_write_json, atomic_write_parquet, remove_stale_temp_files
from . import stats as _stats
from .commit import apply_commit, meta_ref, plan_commit
from .images import encode_png
from .journal import EpisodeJournal, empty_trash, list_journals
from .layout import (
    DEFAULT_CHUNKS_SIZE,
    DEFAULT_DATA_FILE_SIZE_MB,
    INFO_PATH,
    LOCK_PATH,
    PRIVATE_DIR,
    STAGING_DIR,
    STATS_PATH,
    TASKS_PATH,
    DatasetFormatError,
    build_info,
    read_info,
    splits_block,
)
from .meta import EpisodeMeta, episodes_table, read_episode_rows, read_tasks, tasks_table
from .schema import DatasetSchema, SchemaError

log = logging.getLogger(__name__)

OnIncomplete = Literal["save", "discard", "resume", "raise"]


class DatasetLockedError(RuntimeError):
    """Another writer has the dataset open."""


class IncompleteEpisodeError(RuntimeError):
    """An unfinished episode was found and ``on_incomplete="raise"`` was given."""


@dataclass(frozen=True)
class WriterConfig:
    """Writer tuning; defaults suit recording at ~1.5 Hz as well as bulk simulation.

    Attributes:
        flush_every_frames: frames buffered in memory before they go to the journal (16).
        flush_interval_s: also flush when the oldest buffered frame is this old (2.0 s).
        png_fast: encode PNGs with Huffman-only coding + Sub filter (True: fastest and, for
            speckle, smallest; see ``images.encode_png``); False uses zlib ``png_compression``.
        png_compression: zlib level 0..9 used when ``png_fast`` is False (all lossless).
        data_files_size_in_mb: start a new data file beyond this size (100, LeRobot's default;
            only used when creating a dataset: ``DatasetWriter.open`` takes its own).
        chunks_size: files per ``chunk-XXX`` folder (1000; only used when creating).
        episodes_per_meta_file: episode rows per episodes-metadata file (1000).
        row_group_size: parquet row group of data files, frames (64; small groups make
            random frame access cheap).
    """

    flush_every_frames: int = 16
    flush_interval_s: float = 2.0
    png_fast: bool = True
    png_compression: int = 1
    data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_MB
    chunks_size: int = DEFAULT_CHUNKS_SIZE
    episodes_per_meta_file: int = 1000
    row_group_size: int = 64

    def __post_init__(self) -> None:
        if self.flush_every_frames < 1:
            raise ValueError(f"flush_every_frames must be >= 1, got {self.flush_every_frames}")
        if self.flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be > 0, got {self.flush_interval_s}")
        if not 0 <= self.png_compression <= 9:
            raise ValueError(f"png_compression must be 0..9, got {self.png_compression}")
        if self.data_files_size_in_mb <= 0 or self.chunks_size < 1 or self.episodes_per_meta_file < 1:
            raise ValueError("data_files_size_in_mb, chunks_size and episodes_per_meta_file must be positive")
        if self.row_group_size < 1:
            raise ValueError(f"row_group_size must be >= 1, got {self.row_group_size}")


@dataclass
class _Current:
    """State of the episode being recorded."""

    journal: EpisodeJournal
    meta: EpisodeMeta
    num_frames: int = 0
    last_timestamp: float = -np.inf
    buffer: list[dict[str, Any]] | None = None
    buffer_since: float = 0.0


class DatasetWriter:
    """Records episodes into a LeRobot v3.0 dataset; see the module docstring."""

    def __init__(self, root: str | os.PathLike[str], schema: DatasetSchema, fps: float, *,
                 robot_type: str | None = "ultrahit-sim", config: WriterConfig | None = None) -> None:
        """Create a new, empty dataset at ``root`` (use :meth:`open` to append).

        Args:
            schema: the recorded features (e.g. :data:`~ultrahit.data.DEFAULT_SCHEMA`).
            fps: frames per second of the recording (decision steps: ~1.5 in the paper);
                default timestamps are ``frame_index / fps``.

        Raises:
            FileExistsError: ``root`` already holds a dataset or other files.
            ValueError: ``fps`` is not positive.
        """
        root = Path(root)
        if not isinstance(schema, DatasetSchema):
            raise TypeError(f"schema must be a DatasetSchema (e.g. DEFAULT_SCHEMA), got {type(schema).__name__}")
        if not isinstance(fps, (int, float)) or not np.isfinite(fps) or fps <= 0:
            raise ValueError(f"fps must be a positive number of frames per second, got {fps!r}")
        if (root / INFO_PATH).exists():
            raise FileExistsError(f"{root} already holds a dataset; use DatasetWriter.open({str(root)!r}) to append")
        if root.exists() and any(root.iterdir()):
            raise FileExistsError(f"{root} exists and is not empty; refusing to create a dataset there")
        self._setup(root, schema, float(fps), robot_type, config or WriterConfig())
        self.chunks_size = self.config.chunks_size
        self.data_files_size_in_mb = self.config.data_files_size_in_mb
        self.rows: list[dict[str, Any]] = []
        self.tasks: list[str] = []
        self.write_dataset_meta()

    @classmethod
    def open(cls, root: str | os.PathLike[str], schema: DatasetSchema | None = None,
             fps: float | None = None, *, config: WriterConfig | None = None,
             on_incomplete: OnIncomplete = "save",
             data_files_size_in_mb: float | None = None) -> DatasetWriter:
        """Open an existing dataset to append episodes, finishing or recovering a crashed save.

        Args:
            schema, fps: if given, must equal the dataset's (else ``SchemaError`` /
                ``ValueError``, and nothing is changed).
            on_incomplete: what to do with an episode that was being recorded when the last
                writer died (see module docstring).
            data_files_size_in_mb: start new data files beyond this size from now on (the
                dataset's own ``info.json`` value when ``None``). A save rewrites the current
                data file, so its size bounds what each save reads and holds in memory; files
                already written stay as they are.
        """
        root = Path(root)
        if data_files_size_in_mb is not None and not (isinstance(data_files_size_in_mb, (int, float))
                                                      and np.isfinite(data_files_size_in_mb)
                                                      and data_files_size_in_mb > 0):
            raise ValueError(f"data_files_size_in_mb must be a positive number of MB, got {data_files_size_in_mb!r}")
        if on_incomplete not in ("save", "discard", "resume", "raise"):
            raise ValueError(f"on_incomplete must be save, discard, resume or raise; got {on_incomplete!r}")
        info = read_info(root)
        disk_schema = DatasetSchema.from_info_features(info["features"])
        if schema is not None and (diff := schema.differences(disk_schema)):
            raise SchemaError(f"{root} was written with a different schema; refusing to append. "
                              f"Differences (given vs dataset): {'; '.join(diff)}")
        if fps is not None and float(fps) != float(info["fps"]):
            raise ValueError(f"{root} is recorded at fps={info['fps']}, not {fps}; refusing to append")
        self = cls.__new__(cls)
        self._setup(root, disk_schema, float(info["fps"]), info.get("robot_type"), config or WriterConfig())
        self.chunks_size = int(info.get("chunks_size", DEFAULT_CHUNKS_SIZE))
        self.data_files_size_in_mb = float(data_files_size_in_mb if data_files_size_in_mb is not None
                                           else info.get("data_files_size_in_mb", DEFAULT_DATA_FILE_SIZE_MB))
        try:
            self.rows = read_episode_rows(root)
            self.tasks = read_tasks(root)
            self._recover(on_incomplete)
            self._upgrade_grey_image_stats()
            info = read_info(root)  # recovery may have rewritten it
            if info.get("total_episodes") != len(self.rows) or info.get("total_frames") != self.total_frames:
                log.warning("%s: info.json totals disagreed with the episodes table; rewriting them", root)
                self.write_dataset_meta()
        except BaseException:
            self._release_lock()
            raise
        return self

    # -- setup / lock -------------------------------------------------------------------------
    def _setup(self, root: Path, schema: DatasetSchema, fps: float, robot_type: str | None,
               config: WriterConfig) -> None:
        self.root = root
        self.schema = schema
        self.fps = fps
        self.robot_type = robot_type
        self.config = config
        self._current: _Current | None = None
        self._lock_fd: int | None = None
        (root / PRIVATE_DIR).mkdir(parents=True, exist_ok=True)
        fd = os.open(root / LOCK_PATH, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise DatasetLockedError(f"{root} is open in another writer (pid {holder}); close it first") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._lock_fd = fd
        for sub in ("data", "meta", STAGING_DIR):  # not the caches, which readers may be writing
            if (root / sub).is_dir():
                remove_stale_temp_files(root / sub)
        empty_trash(root)

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    # -- properties -----------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        """Saved episodes."""
        return len(self.rows)

    @property
    def total_frames(self) -> int:
        """Frames in saved episodes."""
        return int(self.rows[-1]["dataset_to_index"]) if self.rows else 0

    @property
    def recording(self) -> bool:
        """True between :meth:`start_episode` and :meth:`save_episode` / :meth:`discard_episode`."""
        return self._current is not None

    @property
    def current_num_frames(self) -> int:
        """Frames added to the episode being recorded (0 when none)."""
        return self._current.num_frames if self._current else 0

    # -- recording API --------------------------------------------------------------------------
    def start_episode(self, meta: EpisodeMeta | None = None, **fields: Any) -> int:
        """Begin a new episode; returns its index. ``fields`` override ``meta``'s attributes."""
        self._check_open()
        if self._current is not None:
            raise RuntimeError(f"episode {self._current.journal.episode_index} is still being recorded; "
                               "call save_episode() or discard_episode() first")
        meta = replace(meta or EpisodeMeta(), **fields).validated()
        header = {"meta": meta.to_dict(),
                  "recorded_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
        journal = EpisodeJournal.create(self.root, self.num_episodes, header)
        self._current = _Current(journal=journal, meta=meta, buffer=[])
        return journal.episode_index

    def add_frame(self, frame: Mapping[str, Any]) -> None:
        """Add one frame: every schema feature, plus optionally ``timestamp`` (s, increasing;
        default ``frame_index / fps``) and ``task`` (default: the episode's task)."""
        cur = self._require_current()
        values = self.schema.validate_frame(frame, extra_allowed=("timestamp", "task"))
        ts = float(values.pop("timestamp", cur.num_frames / self.fps))
        if not np.isfinite(ts) or ts <= cur.last_timestamp:
            raise ValueError(f"timestamp {ts} must be finite and greater than the previous one ({cur.last_timestamp})")
        task = values.pop("task", cur.meta.task)
        if not isinstance(task, str) or not task.strip():
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        row: dict[str, Any] = {"timestamp": ts, "frame_index": cur.num_frames, "task": task}
        for key, ft in self.schema.features.items():
            v = values[key]
            if ft.is_image:
                row[key] = encode_png(v, self.config.png_compression, self.config.png_fast)
                row[f"__hist__/{key}"] = _stats.image_histogram(v).reshape(-1).astype(np.int32)
            else:
                row[key] = v
        assert cur.buffer is not None
        if not cur.buffer:
            cur.buffer_since = time.monotonic()
        cur.buffer.append(row)
        cur.num_frames += 1
        cur.last_timestamp = ts
        if (len(cur.buffer) >= self.config.flush_every_frames
                or time.monotonic() - cur.buffer_since >= self.config.flush_interval_s):
            self.flush()

    def flush(self) -> None:
        """Move buffered frames of the current episode to its journal (no-op when none)."""
        cur = self._current
        if cur is None or not cur.buffer:
            return
        cur.journal.write_part(self._staging_table(cur.buffer))
        cur.buffer = []

    def save_episode(self, success: bool, *, stage2_start_frame: int | None = None,
                     notes: str | None = None) -> int:
        """Save the current episode; returns its index.

        Args:
            success: whether the scan reached its goal.
            stage2_start_frame: frame index where stage 2 starts; derived from ``label.stage``
                when the schema has it (a given value must agree), else ``-1`` if not given.
            notes: replaces the notes given at :meth:`start_episode`.
        """
        cur = self._require_current()
        if cur.num_frames == 0:
            raise ValueError("cannot save an episode without frames; call discard_episode()")
        if not isinstance(success, (bool, np.bool_)):
            raise TypeError(f"success must be a bool, got {type(success).__name__}")
        self.flush()
        meta = cur.meta if notes is None else replace(cur.meta, notes=str(notes))
        self._save_journal(cur.journal, meta, bool(success), stage2_start_frame, recovered=False)
        self._current = None
        return self.num_episodes - 1

    def discard_episode(self) -> None:
        """Drop the current episode and its journal."""
        cur = self._require_current()
        cur.journal.remove(self.root)
        self._current = None

    def close(self) -> None:
        """Release the dataset. An episode still being recorded stays in its journal (flushed)
        and is handled by the next :meth:`open` (see ``on_incomplete``)."""
        if self._lock_fd is None:
            return
        if self._current is not None:
            self.flush()
            log.warning("%s: episode %d (%d frames) was not saved; it stays in staging for the next open",
                        self.root, self._current.journal.episode_index, self._current.num_frames)
            self._current = None
        self._release_lock()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_lock_fd", None) is not None:
            self.close()

    # -- internals -------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._lock_fd is None:
            raise RuntimeError("the writer is closed")

    def _require_current(self) -> _Current:
        self._check_open()
        if self._current is None:
            raise RuntimeError("no episode is being recorded; call start_episode() first")
        return self._current

    def _staging_table(self, rows: list[dict[str, Any]]) -> pa.Table:
        cols: dict[str, pa.Array] = {}
        for key, ft in self.schema.features.items():
            if ft.is_image:
                cols[key] = pa.array([r[key] for r in rows], type=pa.binary())
                c = ft.shape[2]
                cols[f"__hist__/{key}"] = pa.array([r[f"__hist__/{key}"] for r in rows],
                                                   type=pa.list_(pa.int32(), c * 256))
            elif ft.shape == (1,):
                cols[key] = pa.array(np.array([r[key][0] for r in rows], dtype=ft.numpy_dtype))
            else:
                flat = np.stack([r[key] for r in rows]).reshape(-1)
                cols[key] = pa.FixedSizeListArray.from_arrays(pa.array(flat), ft.shape[0])
        cols["timestamp"] = pa.array(np.array([r["timestamp"] for r in rows], dtype=np.float32))
        cols["frame_index"] = pa.array(np.array([r["frame_index"] for r in rows], dtype=np.int64))
        cols["task"] = pa.array([r["task"] for r in rows], type=pa.string())
        return pa.table(cols)

    def _save_journal(self, journal: EpisodeJournal, meta: EpisodeMeta, success: bool,
                      stage2_start_frame: int | None, recovered: bool) -> None:
        frames = journal.read_frames()
        if frames is None or frames.num_rows == 0:
            raise ValueError(f"episode {journal.episode_index} has no frames in its journal")
        plan = plan_commit(self, journal, frames, meta, success, stage2_start_frame, recovered)
        journal.write_commit(plan)
        try:
            apply_commit(self, journal, plan, frames)
        except Exception as e:
            # The plan is on disk; retrying here from a half-applied state could pick other
            # files, so hand over to the roll-forward of the next open instead.
            self._current = None
            self._release_lock()
            raise RuntimeError(f"saving episode {journal.episode_index} of {self.root} failed midway ({e}); "
                               "the writer is closed. DatasetWriter.open() will finish the save.") from e

    def write_dataset_meta(self) -> None:
        """Rewrite tasks.parquet, stats.json and info.json from the episodes table (atomic each)."""
        atomic_write_parquet(self.root / TASKS_PATH, tasks_table(self.tasks))
        agg = _stats.aggregate([r["stats"] for r in self.rows]) if self.rows else {}
        atomic_write_json(self.root / STATS_PATH, _stats.to_jsonable(agg))
        info = build_info(
            self.schema, self.fps, total_episodes=len(self.rows), total_frames=self.total_frames,
            total_tasks=len(self.tasks), splits=splits_block([r["split"] for r in self.rows]),
            robot_type=self.robot_type, chunks_size=self.chunks_size,
            data_files_size_in_mb=self.data_files_size_in_mb,
            extra={"format_version": 1, "writer": "ultrahit.data.DatasetWriter"},
        )
        atomic_write_json(self.root / INFO_PATH, info)

    def _upgrade_grey_image_stats(self) -> None:
        """Rewrite episodes files whose grey-image statistics have shape ``[1, 1, 1]`` (written
        before they were given per RGB channel, which LeRobot's tools require; see
        :mod:`ultrahit.data.stats`). The rows were read repeated to 3 channels already; each
        file is replaced atomically, so a kill midway leaves old or new files, both readable."""
        keys = [f"stats/{k}/mean" for k in self.schema.image_keys]
        upgraded = False
        by_file: dict[Any, list[dict[str, Any]]] = {}
        for row in self.rows:
            by_file.setdefault(meta_ref(row), []).append(row)
        for ref, rows in by_file.items():
            path = ref.episodes_path(self.root)
            names = set(pq.read_schema(path).names)
            cols = [k for k in keys if k in names]
            if not cols:
                continue
            first = pq.read_table(path, columns=cols).slice(0, 1).to_pylist()[0]
            if any(v is not None and len(v) == 1 for v in first.values()):
                log.warning("%s: giving grey-image statistics per RGB channel (LeRobot's shape) in %s",
                            self.root, path)
                atomic_write_parquet(path, episodes_table(rows, self.schema), compression="snappy")
                upgraded = True
        if upgraded:
            self.write_dataset_meta()  # stats.json from the upgraded rows

    def _recover(self, on_incomplete: OnIncomplete) -> None:
        for journal in list_journals(self.root, clean=True):
            plan = journal.read_commit()
            ep = journal.episode_index
            if plan is not None:
                log.warning("%s: finishing the save of episode %d interrupted by a crash", self.root, ep)
                apply_commit(self, journal, plan, journal.read_frames())
                continue
            if ep != self.num_episodes:
                raise DatasetFormatError(
                    f"{journal.path} holds episode {ep} but the dataset has {self.num_episodes} episodes; "
                    "move that folder away to continue")
            n = journal.num_frames()
            meta = EpisodeMeta(**journal.header["meta"])
            what = f"{self.root}: episode {ep} was being recorded when the writer stopped ({n} frames staged)"
            if on_incomplete == "raise":
                raise IncompleteEpisodeError(f"{what}; open with on_incomplete='save', 'discard' or 'resume'")
            if on_incomplete == "discard" or n == 0:
                log.warning("%s; discarding it", what)
                journal.remove(self.root)
            elif on_incomplete == "save":
                log.warning("%s; saving it with success=False, recovered=True", what)
                note = f"[recovered after interruption: {n} staged frames kept]"
                meta = replace(meta, notes=f"{meta.notes} {note}".strip())
                self._save_journal(journal, meta, False, None, recovered=True)
            else:  # resume
                log.warning("%s; resuming it as the current episode", what)
                frames = journal.read_frames()
                assert frames is not None
                self._current = _Current(journal=journal, meta=meta, num_frames=n, buffer=[],
                                         last_timestamp=float(frames.column("timestamp")[-1].as_py()))
