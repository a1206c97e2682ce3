"""Staging journal of the episode being recorded (``<root>/.ultrahit/staging/episode-NNNNNN/``).

Contents, every file written atomically (see :mod:`ultrahit.core.atomic`):

* ``header.json``: episode index, :class:`~ultrahit.data.meta.EpisodeMeta`, start time. The
  folder is created under a temp name and renamed once the header is in it, so a journal
  folder always has a header.
* ``part-NNNNNN.parquet``: the frames recorded so far, one part per flush (PNG-encoded
  images, numeric values, timestamp, frame index, task, per-frame image histograms).
* ``commit.json``: written by ``save_episode`` once the episode's final row (metadata and
  statistics) and its target files are decided. From then on the save can be finished by
  any later writer (roll forward); without it the episode is unfinished and the next writer
  recovers or discards it as told.

Removing a journal first renames it into ``.ultrahit/trash/`` (atomic), so a journal is never
seen half-deleted.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ..core.atomic import atomic_write_json, atomic_write_parquet, fsync_dir
from .layout import STAGING_DIR, TRASH_DIR, DatasetFormatError

HEADER = "header.json"
COMMIT = "commit.json"


class EpisodeJournal:
    """One staging folder; see the module docstring for its contents."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            self.header: dict[str, Any] = json.loads((self.path / HEADER).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetFormatError(f"staging journal {self.path} has no readable {HEADER}: {e}") from e
        self.episode_index = int(self.header["episode_index"])

    @classmethod
    def create(cls, root: Path, episode_index: int, header: dict[str, Any]) -> EpisodeJournal:
        """Create the journal of episode ``episode_index`` with ``header`` (JSON-able)."""
        staging = Path(root) / STAGING_DIR
        staging.mkdir(parents=True, exist_ok=True)
        final = staging / f"episode-{episode_index:06d}"
        if final.exists():
            raise DatasetFormatError(f"a staging journal for episode {episode_index} already exists: {final}")
        tmp = staging / f".episode-{episode_index:06d}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        atomic_write_json(tmp / HEADER, {**header, "episode_index": episode_index})
        os.rename(tmp, final)
        fsync_dir(staging)
        return cls(final)

    def part_paths(self) -> list[Path]:
        """Frame parts in recording order."""
        return sorted(self.path.glob("part-*.parquet"))

    def write_part(self, table: pa.Table) -> Path:
        """Append a part (atomically); returns its path."""
        parts = self.part_paths()
        number = int(parts[-1].stem.split("-")[1]) + 1 if parts else 0
        path = self.path / f"part-{number:06d}.parquet"
        atomic_write_parquet(path, table, compression="none")
        return path

    def num_frames(self) -> int:
        """Frames stored in the parts (reads parquet footers only)."""
        return sum(pq.read_metadata(p).num_rows for p in self.part_paths())

    def read_frames(self) -> pa.Table | None:
        """All staged frames as one table, checked to be frames 0..n-1; ``None`` if no part."""
        parts = self.part_paths()
        if not parts:
            return None
        table = pa.concat_tables([pq.read_table(p) for p in parts])
        idx = table.column("frame_index").to_pylist()
        if idx != list(range(len(idx))):
            raise DatasetFormatError(f"staging journal {self.path}: frame indices are not 0..{len(idx) - 1}")
        return table

    def write_commit(self, plan: dict[str, Any]) -> None:
        """Record the decided save (see module docstring)."""
        atomic_write_json(self.path / COMMIT, plan)

    def read_commit(self) -> dict[str, Any] | None:
        """The save plan, or ``None`` while the episode is unfinished."""
        path = self.path / COMMIT
        if not path.exists():
            return None
        return json.loads(path.read_text(encoding="utf-8"))

    def remove(self, root: Path) -> None:
        """Delete the journal (rename into the trash first, then delete the trash copy)."""
        trash = Path(root) / TRASH_DIR
        trash.mkdir(parents=True, exist_ok=True)
        target = trash / f"{self.path.name}-{uuid.uuid4().hex[:8]}"
        os.rename(self.path, target)
        fsync_dir(self.path.parent)
        shutil.rmtree(target, ignore_errors=True)


def list_journals(root: Path, clean: bool = False) -> list[EpisodeJournal]:
    """Journals under ``root``, by episode index.

    With ``clean`` (only while holding the writer lock), temp folders left by an interrupted
    :meth:`EpisodeJournal.create` are deleted; they never held frames.
    """
    staging = Path(root) / STAGING_DIR
    if not staging.is_dir():
        return []
    out = []
    for p in sorted(staging.iterdir()):
        if p.name.startswith("."):
            if clean:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        elif p.is_dir():
            out.append(EpisodeJournal(p))
    return out


def empty_trash(root: Path) -> None:
    """Delete whatever an interrupted :meth:`EpisodeJournal.remove` left in the trash."""
    trash = Path(root) / TRASH_DIR
    if trash.is_dir():
        shutil.rmtree(trash, ignore_errors=True)
