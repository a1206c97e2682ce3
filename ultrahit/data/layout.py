"""On-disk layout of a LeRobot v3.0 dataset, as written by this package.

::

    <root>/
      meta/info.json                                  codebase_version "v3.0", fps, features, totals
      meta/stats.json                                 dataset statistics (see ``stats``)
      meta/tasks.parquet                              task string (pandas index) -> task_index
      meta/episodes/chunk-000/file-000.parquet        one row per saved episode
      data/chunk-000/file-000.parquet                 frames; several episodes per file
      .ultrahit/                                      not part of LeRobot's format (ignored by it)
          writer.lock                                 held (flock) by the one open writer
          staging/episode-NNNNNN/                     journal of the episode being recorded
          trash/                                      journals being deleted
          cache/                                      decoded-frame caches of the sequence sampler

A data file holds whole episodes, in increasing ``index`` order; a new file is started once
the current one would exceed ``data_files_size_in_mb``, and a new chunk folder every
``chunks_size`` files, as in LeRobot.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .schema import DatasetSchema

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DATA_DIR = "data"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = DATA_DIR + "/" + CHUNK_FILE + ".parquet"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
PRIVATE_DIR = ".ultrahit"
STAGING_DIR = PRIVATE_DIR + "/staging"
TRASH_DIR = PRIVATE_DIR + "/trash"
CACHE_DIR = PRIVATE_DIR + "/cache"
LOCK_PATH = PRIVATE_DIR + "/writer.lock"

DEFAULT_CHUNKS_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_MB = 100
SPLITS = ("train", "val", "test")


class DatasetFormatError(ValueError):
    """The folder is not a dataset this package can read, or its files disagree."""


@dataclass(frozen=True, order=True)
class FileRef:
    """Position of a parquet file: ``chunk-{chunk}/file-{file}``."""

    chunk: int
    file: int

    def next(self, chunks_size: int) -> FileRef:
        """The following file position (a new chunk after ``chunks_size`` files)."""
        if self.file + 1 >= chunks_size:
            return FileRef(self.chunk + 1, 0)
        return FileRef(self.chunk, self.file + 1)

    def data_path(self, root: Path) -> Path:
        """Path of this data file under ``root``."""
        return Path(root) / DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)

    def episodes_path(self, root: Path) -> Path:
        """Path of this episodes-metadata file under ``root``."""
        return Path(root) / EPISODES_PATH.format(chunk_index=self.chunk, file_index=self.file)


def build_info(
    schema: DatasetSchema,
    fps: float,
    *,
    total_episodes: int,
    total_frames: int,
    total_tasks: int,
    splits: dict[str, Any],
    robot_type: str | None,
    chunks_size: int,
    data_files_size_in_mb: float,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The content of ``meta/info.json`` (key order as LeRobot writes it)."""
    info: dict[str, Any] = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": total_episodes,
        "total_frames": total_frames,
        "total_tasks": total_tasks,
        "chunks_size": chunks_size,
        "data_files_size_in_mb": data_files_size_in_mb,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": splits,
        "data_path": DATA_PATH,
        "video_path": None,
        "features": schema.to_info_features(),
    }
    if extra:
        info["ultrahit"] = extra
    return info


def splits_block(episode_splits: list[str]) -> dict[str, str]:
    """``info.json`` ``splits``: ``{"train": "0:40", "val": "40:45"}``.

    A split whose episodes are not contiguous is written as comma-separated ranges
    (``"0:10,15:20"``); the per-episode ``split`` column of the episodes table is the
    authoritative source.
    """
    ranges: dict[str, list[str]] = {}
    start = 0
    for i in range(1, len(episode_splits) + 1):
        if i == len(episode_splits) or episode_splits[i] != episode_splits[start]:
            ranges.setdefault(episode_splits[start], []).append(f"{start}:{i}")
            start = i
    return {name: ",".join(r) for name, r in ranges.items()}


def read_info(root: Path) -> dict[str, Any]:
    """Load ``meta/info.json`` and check it is a v3.0 dataset."""
    path = Path(root) / INFO_PATH
    if not path.is_file():
        raise DatasetFormatError(f"{root} is not a dataset: {INFO_PATH} is missing")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise DatasetFormatError(f"{path} is not valid JSON: {e}") from e
    except UnicodeDecodeError as e:
        raise DatasetFormatError(f"{path} is not UTF-8 text: {e}") from e
    if not isinstance(info, dict):
        raise DatasetFormatError(f"{path} must hold a JSON object (LeRobot's info: codebase_version, fps, "
                                 f"features, ...), got a JSON {type(info).__name__}")
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise DatasetFormatError(
            f"{root} has codebase_version {version!r}; only {CODEBASE_VERSION!r} is supported "
            "(convert older LeRobot datasets with LeRobot's own converter)")
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise DatasetFormatError(f"{path} has no 'features' object (feature name -> dtype, shape, names); "
                                 f"got {type(features).__name__ if features is not None else 'nothing'}")
    bad = [k for k, ft in features.items() if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft]
    if bad:
        raise DatasetFormatError(f"{path}: features {bad} lack 'dtype' and 'shape'")
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise DatasetFormatError(f"{path}: 'fps' must be a positive number, got {fps!r}")
    if any(ft.get("dtype") == "video" for ft in features.values()):
        raise DatasetFormatError(f"{root} stores video features; this package reads lossless image features only")
    return info
