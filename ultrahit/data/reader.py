"""Read-only access to a LeRobot v3.0 dataset written by :class:`~ultrahit.data.DatasetWriter`
(or by LeRobot itself, for image features).

The episodes table is the source of truth: only episodes listed there are visible, and data
rows past the last listed episode (left by an interrupted save, which the next writer
finishes) are ignored. The reader never writes.

Numeric columns of all visible frames are loaded at open (small); images are read on demand
one parquet row group at a time, with a small cache.
"""

from __future__ import annotations

import json
import logging
import os
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import stats as _stats
from .images import decode_png
from .layout import SPLITS, STAGING_DIR, STATS_PATH, DatasetFormatError, FileRef, read_info
from .meta import read_episode_rows, read_tasks
from .schema import DatasetSchema

log = logging.getLogger(__name__)

_ROW_GROUP_CACHE = 8


class _DataFile:
    """One data parquet file: global index range and row-group boundaries."""

    def __init__(self, path: Path, first_index: int, num_rows: int) -> None:
        self.path = path
        self.first_index = first_index
        self.num_rows = num_rows  # committed rows (file may hold more)
        try:
            self.pf = pq.ParquetFile(path)
        except (pa.ArrowInvalid, OSError) as e:
            raise DatasetFormatError(f"data file {path} cannot be read: {e}") from e
        if self.pf.metadata.num_rows < num_rows:
            raise DatasetFormatError(f"data file {path} has {self.pf.metadata.num_rows} rows; "
                                     f"the episodes table lists {num_rows}")
        sizes = [self.pf.metadata.row_group(i).num_rows for i in range(self.pf.num_row_groups)]
        self.group_starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


class DatasetReader:
    """Read a dataset; optionally only the episodes of some splits.

    Positions (``frame(i)``, ``column(key)``) count frames of the selected episodes in
    dataset order; ``global_index(i)`` gives the dataset's ``index`` of position ``i``.
    """

    def __init__(self, root: str | os.PathLike[str], splits: str | Iterable[str] | None = None) -> None:
        self.root = Path(root)
        self.info: dict[str, Any] = read_info(self.root)
        self.schema = DatasetSchema.from_info_features(self.info["features"])
        self.fps = float(self.info["fps"])
        self.tasks: list[str] = read_tasks(self.root)
        self._rows = read_episode_rows(self.root)
        staging = self.root / STAGING_DIR
        if staging.is_dir() and any(p.is_dir() and not p.name.startswith(".") for p in staging.iterdir()):
            log.warning("%s has an unsaved or half-saved episode in staging; it is not visible here "
                        "until a DatasetWriter opens the dataset", self.root)
        if isinstance(splits, str):
            splits = (splits,)
        if splits is not None:
            splits = tuple(splits)
            bad = [s for s in splits if s not in SPLITS]
            if bad:
                raise ValueError(f"unknown splits {bad}; allowed: {SPLITS}")
        self.splits = splits
        self._selected = [r for r in self._rows if splits is None or r["split"] in splits]
        self._open_files()
        self._load_numeric()
        self._cache: OrderedDict[tuple[int, int, str], list[bytes]] = OrderedDict()

    # -- loading -------------------------------------------------------------------------------
    def _open_files(self) -> None:
        by_ref: dict[FileRef, list[dict[str, Any]]] = {}
        for r in self._rows:
            by_ref.setdefault(FileRef(r["data/chunk_index"], r["data/file_index"]), []).append(r)
        self._files: list[_DataFile] = []
        self._file_of_episode: dict[int, int] = {}
        for ref in sorted(by_ref):
            eps = by_ref[ref]
            first = eps[0]["dataset_from_index"]
            expect = first
            for r in eps:
                if r["dataset_from_index"] != expect:
                    raise DatasetFormatError(f"episodes in {ref.data_path(self.root)} are not contiguous")
                expect = r["dataset_to_index"]
                self._file_of_episode[r["episode_index"]] = len(self._files)
            self._files.append(_DataFile(ref.data_path(self.root), first, expect - first))

    def _load_numeric(self) -> None:
        """Numeric columns of the selected frames, concatenated in dataset order."""
        ranges = [np.arange(r["dataset_from_index"], r["dataset_to_index"]) for r in self._selected]
        self._global = np.concatenate(ranges).astype(np.int64) if ranges else np.zeros(0, np.int64)
        self._ep_start_pos: dict[int, int] = {}
        pos = 0
        for r in self._selected:
            self._ep_start_pos[r["episode_index"]] = pos
            pos += r["length"]
        feats = self.schema.all_features()
        keys = [k for k, f in feats.items() if not f.is_image]
        parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        selected_eps = {r["episode_index"] for r in self._selected}
        for f in self._files:
            table = f.pf.read(columns=keys).slice(0, f.num_rows)
            ep_col = table.column("episode_index").to_numpy()
            keep = np.isin(ep_col, list(selected_eps))
            if not keep.any():
                continue
            idx = np.flatnonzero(keep)
            for k in keys:
                col = table.column(k).combine_chunks()
                dim = feats[k].shape[0]
                if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
                    arr = np.asarray(col.flatten().to_numpy(zero_copy_only=False)).reshape(len(col), dim)
                else:
                    arr = np.asarray(col.to_numpy(zero_copy_only=False)).reshape(len(col), 1)
                parts[k].append(arr[idx].astype(feats[k].numpy_dtype, copy=False))
        self._numeric = {k: (np.concatenate(v) if v else np.zeros((0, feats[k].shape[0]), feats[k].numpy_dtype))
                         for k, v in parts.items()}
        if not np.array_equal(self._numeric["index"][:, 0], self._global):
            raise DatasetFormatError(f"{self.root}: data-file 'index' values disagree with the episodes table")

    # -- metadata ---------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        """Selected episodes."""
        return len(self._selected)

    @property
    def num_frames(self) -> int:
        """Frames of the selected episodes."""
        return int(len(self._global))

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """Metadata rows of the selected episodes (without statistics)."""
        return [{k: v for k, v in r.items() if k != "stats"} for r in self._selected]

    @property
    def episode_indices(self) -> list[int]:
        """Indices of the selected episodes."""
        return [r["episode_index"] for r in self._selected]

    def episode(self, episode_index: int) -> dict[str, Any]:
        """Metadata of one episode (must be selected), statistics included under ``stats``."""
        return self._selected[self._selected_pos(episode_index)]

    @property
    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """``meta/stats.json`` as numpy arrays (statistics of the whole dataset)."""
        return _stats.from_jsonable(json.loads((self.root / STATS_PATH).read_text(encoding="utf-8")))

    def _selected_pos(self, episode_index: int) -> int:
        for i, r in enumerate(self._selected):
            if r["episode_index"] == episode_index:
                return i
        raise KeyError(f"episode {episode_index} is not in this reader (selected: "
                       f"{len(self._selected)} episodes, splits={self.splits})")

    # -- frame access -----------------------------------------------------------------------------
    def global_index(self, position: int) -> int:
        """Dataset ``index`` of selected frame ``position``."""
        return int(self._global[self._check_pos(position)])

    def _check_pos(self, position: int) -> int:
        n = self.num_frames
        p = int(position)
        if p < 0:
            p += n
        if not 0 <= p < n:
            raise IndexError(f"frame position {position} out of range 0..{n - 1}")
        return p

    def column(self, key: str) -> np.ndarray:
        """A numeric feature for all selected frames: ``[num_frames]`` for shape-[1] features,
        else ``[num_frames, n]``."""
        if key not in self._numeric:
            raise KeyError(f"{key!r} is not a numeric feature; numeric features: {list(self._numeric)}")
        arr = self._numeric[key]
        return arr[:, 0] if self.schema.all_features()[key].shape == (1,) else arr

    def image_bytes(self, key: str, global_index: int) -> bytes:
        """Stored (PNG) bytes of image ``key`` at dataset index ``global_index``."""
        ft = self.schema.features.get(key)
        if ft is None or not ft.is_image:
            raise KeyError(f"{key!r} is not an image feature; images: {list(self.schema.image_keys)}")
        fi = self._file_index_of(global_index)
        f = self._files[fi]
        row = global_index - f.first_index
        g = int(np.searchsorted(f.group_starts, row, side="right") - 1)
        ck = (fi, g, key)
        group = self._cache.get(ck)
        if group is None:
            col = f.pf.read_row_group(g, columns=[key]).column(key).combine_chunks()
            group = col.field("bytes").to_pylist()
            self._cache[ck] = group
            if len(self._cache) > _ROW_GROUP_CACHE:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(ck)
        return group[row - int(f.group_starts[g])]

    def _file_index_of(self, global_index: int) -> int:
        for i, f in enumerate(self._files):
            if f.first_index <= global_index < f.first_index + f.num_rows:
                return i
        raise IndexError(f"dataset index {global_index} is not in any saved episode")

    def image(self, key: str, position: int) -> np.ndarray:
        """Decoded image ``uint8 [H, W, C]`` of selected frame ``position``."""
        ft = self.schema.features[key]
        return decode_png(self.image_bytes(key, self.global_index(position)), ft.shape[2])

    def frame(self, position: int) -> dict[str, Any]:
        """All features of selected frame ``position``: images decoded, shape-[1] features as
        numpy scalars, vectors as arrays."""
        p = self._check_pos(position)
        feats = self.schema.all_features()
        out: dict[str, Any] = {}
        for key, ft in feats.items():
            if ft.is_image:
                out[key] = self.image(key, p)
            else:
                v = self._numeric[key][p]
                out[key] = v[0] if ft.shape == (1,) else v.copy()
        out["task"] = self.tasks[int(out["task_index"])] if self.tasks else ""
        return out

    def episode_positions(self, episode_index: int) -> range:
        """Positions (as used by :meth:`frame`) of one selected episode's frames."""
        row = self._selected[self._selected_pos(episode_index)]
        start = self._ep_start_pos[episode_index]
        return range(start, start + row["length"])

    def episode_frames(self, episode_index: int, decode_images: bool = True) -> dict[str, np.ndarray]:
        """All frames of one selected episode, stacked: ``[length, ...]`` per feature."""
        row = self._selected[self._selected_pos(episode_index)]
        start = self._ep_start_pos[episode_index]
        sl = slice(start, start + row["length"])
        out: dict[str, np.ndarray] = {}
        for key, ft in self.schema.all_features().items():
            if ft.is_image:
                if decode_images:
                    out[key] = np.stack([self.image(key, p) for p in range(sl.start, sl.stop)])
            else:
                arr = self._numeric[key][sl]
                out[key] = arr[:, 0].copy() if ft.shape == (1,) else arr.copy()
        return out

    def iter_image_groups(self, key: str) -> Iterator[tuple[int, list[bytes]]]:
        """Yield ``(first_global_index, [png bytes, ...])`` per parquet row group, covering
        every saved frame in dataset order (all episodes, regardless of split selection)."""
        for f in self._files:
            for g in range(f.pf.num_row_groups):
                lo = int(f.group_starts[g])
                if lo >= f.num_rows:
                    break
                col = f.pf.read_row_group(g, columns=[key]).column(key).combine_chunks()
                data = col.field("bytes").to_pylist()[: f.num_rows - lo]
                yield f.first_index + lo, data

    @property
    def total_frames_all(self) -> int:
        """Frames of all saved episodes (ignoring the split selection)."""
        return int(self._rows[-1]["dataset_to_index"]) if self._rows else 0

    @property
    def all_episode_rows(self) -> list[dict[str, Any]]:
        """Metadata of all saved episodes, statistics included (ignoring the split selection)."""
        return self._rows
