"""Crash-safe file writes: temp file in the same folder, fsync, atomic ``os.replace``.

A process killed at any instant leaves either the old file or the new one at the final
path, never a torn file. What it can leave behind is a temp file whose name starts with
``.`` and contains :data:`TEMP_MARK`; such names never end in ``.parquet`` or ``.json``, so
neither this package nor LeRobot (which globs ``*/*.parquet``) ever reads them, and
:func:`remove_stale_temp_files` deletes them when a writer next opens the dataset.
"""

from __future__ import annotations

import json
import logging
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import pyarrow as pa
import pyarrow.parquet as pq

log = logging.getLogger(__name__)

TEMP_MARK = ".tmp-"


def fsync_dir(path: Path) -> None:
    """fsync a directory so that a rename or new entry inside it survives a power cut."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temp_path_for(path: Path) -> Path:
    """A unique hidden temp name next to ``path`` (same filesystem, so replace is atomic)."""
    return path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}")


def is_temp_file(path: Path) -> bool:
    """True for names made by :func:`temp_path_for`."""
    return path.name.startswith(".") and TEMP_MARK in path.name


def atomic_write(path: Path, write: Callable[[IO[bytes]], None]) -> None:
    """Write ``path`` atomically: ``write(f)`` fills a temp file, which is fsynced and renamed.

    Raises whatever ``write`` raises; the temp file is then removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Atomically replace ``path`` with ``data``."""
    atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path: Path, obj: Any) -> None:
    """Atomically replace ``path`` with ``obj`` as indented JSON (NaN written as ``NaN``)."""
    data = json.dumps(obj, indent=4, ensure_ascii=False).encode("utf-8")
    atomic_write_bytes(path, data)


def atomic_write_parquet(path: Path, table: pa.Table, **write_kwargs: Any) -> None:
    """Atomically replace ``path`` with ``table`` as parquet (``write_kwargs`` go to ``pq.write_table``)."""
    atomic_write(path, lambda f: pq.write_table(table, f, **write_kwargs))


def remove_stale_temp_files(root: Path) -> list[Path]:
    """Delete temp files left under ``root`` by killed writers; return what was removed.

    Only call this while holding the dataset's writer lock, so that no live writer's temp
    file is removed.
    """
    removed: list[Path] = []
    for p in Path(root).rglob(f".*{TEMP_MARK}*"):
        if p.is_file() and is_temp_file(p):
            p.unlink(missing_ok=True)
            removed.append(p)
    if removed:
        log.info("removed %d temp file(s) left by an interrupted writer under %s", len(removed), root)
    return removed
