"""Decoded-frame cache: every saved frame of one image feature as ``uint8 [N, H, W, C]``.

PNG decoding happens once. ``mode="memory"`` keeps the array in RAM; ``mode="disk"`` writes a
``.npy`` file under ``<root>/.ultrahit/cache/`` (temp name, fsync, atomic rename) and
memory-maps it, so later runs and worker processes share it through the page cache. The
file name carries a fingerprint of the saved episodes, so a dataset that gained episodes
gets a fresh cache (stale files of that feature are deleted).
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterator, Literal

import numpy as np

from ..core.atomic import fsync_dir, temp_path_for
from .images import decode_png
from .layout import CACHE_DIR
from .reader import DatasetReader

log = logging.getLogger(__name__)

CacheMode = Literal["memory", "disk"]


def fingerprint(reader: DatasetReader, key: str) -> str:
    """Short hash of what the cache of ``key`` depends on (episodes, their files, image shape)."""
    h = hashlib.sha1()
    h.update(repr(reader.schema.features[key].to_info()).encode())
    for r in reader.all_episode_rows:
        h.update(repr((r["episode_index"], r["length"], r["dataset_from_index"],
                       r["data/chunk_index"], r["data/file_index"])).encode())
    return h.hexdigest()[:16]


def iter_decoded(reader: DatasetReader, key: str, threads: int = 1,
                 wanted: np.ndarray | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(first_global_index, uint8 [n, H, W, C])`` per parquet row group, in dataset order.

    At most ``2 * threads`` groups are decoded ahead, so a consumer that shrinks each group
    (a resize) never holds more than a few groups of full-size frames. ``wanted`` (bool per
    global frame index) leaves the frames it marks ``False`` undecoded, as zeros: decoding is
    most of the cost, so a caller that uses a subset of a large dataset pays for that subset.
    """
    ft = reader.schema.features.get(key)
    if ft is None or not ft.is_image:
        raise KeyError(f"{key!r} is not an image feature; images: {list(reader.schema.image_keys)}")
    channels = ft.shape[2]

    if wanted is not None:
        wanted = np.asarray(wanted, dtype=bool)
        if wanted.shape != (reader.total_frames_all,):
            raise ValueError(f"wanted must hold one flag per saved frame ({reader.total_frames_all}), "
                             f"got shape {wanted.shape}")

    def work(item: tuple[int, list[bytes]]) -> tuple[int, np.ndarray]:
        start, blobs = item
        if wanted is None:
            return start, (np.stack([decode_png(b, channels) for b in blobs]) if blobs
                           else np.empty((0, *ft.shape), np.uint8))
        out = np.zeros((len(blobs), *ft.shape), np.uint8)
        for i in np.flatnonzero(wanted[start:start + len(blobs)]):
            out[i] = decode_png(blobs[i], channels)
        return start, out

    groups = reader.iter_image_groups(key)
    if threads <= 1:
        yield from map(work, groups)
        return
    # cv2.imdecode releases the GIL, so threads decode in parallel; Executor.map would submit
    # every group at once, hence the bounded queue.
    with ThreadPoolExecutor(max_workers=threads) as pool:
        pending: deque = deque()
        for item in groups:
            pending.append(pool.submit(work, item))
            if len(pending) >= 2 * threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def _decode_into(out: np.ndarray, reader: DatasetReader, key: str, threads: int) -> None:
    for start, arr in iter_decoded(reader, key, threads):
        out[start:start + len(arr)] = arr


def load_frames(reader: DatasetReader, key: str, mode: CacheMode = "memory",
                cache_dir: Path | None = None, threads: int = 1) -> np.ndarray:
    """All saved frames of image ``key``, indexed by dataset ``index``.

    Args:
        mode: ``"memory"`` or ``"disk"`` (see module docstring).
        cache_dir: folder of disk caches (default ``<root>/.ultrahit/cache``).
        threads: decoding threads (1 keeps a shared 2-core machine usable).
    """
    ft = reader.schema.features.get(key)
    if ft is None or not ft.is_image:
        raise KeyError(f"{key!r} is not an image feature; images: {list(reader.schema.image_keys)}")
    if mode not in ("memory", "disk"):
        raise ValueError(f"cache mode must be 'memory' or 'disk', got {mode!r}")
    shape = (reader.total_frames_all, *ft.shape)
    if mode == "memory":
        out = np.empty(shape, dtype=np.uint8)
        _decode_into(out, reader, key, threads)
        return out
    folder = Path(cache_dir) if cache_dir is not None else reader.root / CACHE_DIR
    folder.mkdir(parents=True, exist_ok=True)
    safe_key = key.replace("/", "_")
    path = folder / f"{safe_key}-{fingerprint(reader, key)}.npy"
    if path.exists():
        arr = np.load(path, mmap_mode="r")
        if arr.shape == shape and arr.dtype == np.uint8:
            return arr
        log.warning("frame cache %s has shape %s, expected %s; rebuilding", path, arr.shape, shape)
    tmp = temp_path_for(path)
    try:
        mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=shape)
        _decode_into(mm, reader, key, threads)
        mm.flush()
        del mm
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(folder)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    for old in folder.glob(f"{safe_key}-*.npy"):
        if old != path:
            old.unlink(missing_ok=True)
    return np.load(path, mmap_mode="r")
