"""Recorded episodes, replayed: the console's dataset read back through the project's reader.

What is replayed is exactly what was saved: every value comes from
:class:`ultrahit.data.DatasetReader` (the frame's PNG bytes as stored, the numeric columns
as stored), never from the recorder's memory or a re-render. The REST API
(:mod:`server.api.routers.recordings`) and the viser replay tab (:mod:`server.viser.replay`)
both read through one :class:`ReplayLibrary`.

The reader is opened lazily and reopened only when ``meta/info.json`` changes (a save rewrites
it), so browsing a recording costs nothing on the simulation thread and little anywhere: the
numeric columns are loaded once per dataset version, the images one parquet row group at a time.
The recorder may save an episode while a replay reads; a reader opened in the middle of a save
(a half-written table) is retried once and otherwise answered with a 409.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ultrahit.core.actions import ACTIONS, ROUTINE
from ultrahit.data import NO_ACTION, ULTRASOUND_IMAGE_KEY, DatasetFormatError, DatasetReader
from ultrahit.data.layout import INFO_PATH
from ultrahit.data.schema import ACTION_KEY, STATE_KEY

from .errors import Conflict, NotFound
from .recorder import LIST_COLUMNS

log = logging.getLogger(__name__)

#: Prefix of the label features (``label.stage``, ``label.gate``, ...); the replay shows them all.
LABEL_PREFIX = "label."


def action_name(index: int) -> str:
    """The name of a stored action index (``stop`` for the stop frame's ``NO_ACTION``)."""
    return "stop" if int(index) == NO_ACTION else ACTIONS[int(index)].name


def _json_number(v: Any) -> float | int | None:
    """A stored number as JSON carries it: ints stay ints, NaN ("not available") is null."""
    if isinstance(v, (np.integer, int)) and not isinstance(v, bool):
        return int(v)
    if isinstance(v, (np.bool_, bool)):
        return int(bool(v))
    f = float(v)
    return None if not math.isfinite(f) else f


@dataclass(frozen=True)
class ReplayFrame:
    """One saved frame of an episode, as stored.

    ``png`` is the dataset's own PNG bytes of the ultrasound image (not re-encoded); ``image``
    is it decoded (``uint8 [H, W]``). ``pose`` is the probe pose in the world frame
    (``x, y, z, qw, qx, qy, qz``), ``force_torque`` the wrist sensor's reading, both from
    ``observation.state``. ``labels`` holds every ``label.*`` feature under its short name
    (shape-[1] features as numbers, vectors as ``{element name: value}``; NaN as ``None``).
    """

    episode_index: int
    frame_index: int
    length: int
    timestamp: float
    png: bytes
    image: np.ndarray
    pose: np.ndarray
    force_torque: np.ndarray
    action: int
    labels: dict[str, Any] = field(default_factory=dict)

    @property
    def stage(self) -> int:
        return int(self.labels.get("stage") or 1)

    @property
    def is_stop(self) -> bool:
        return self.action == NO_ACTION

    def action_view(self) -> dict[str, Any]:
        """``{index, name, stop, routine}``: routine is the stage's routine motion (the
        Corrective Gate's 0); a stop is neither routine nor corrective."""
        name = action_name(self.action)
        return {"index": self.action, "name": name, "stop": self.is_stop,
                "routine": None if self.is_stop else name == ROUTINE.get(self.stage)}

    def public(self, with_image: bool = True) -> dict[str, Any]:
        """The frame as the REST API answers it (``image.png_base64``: the stored bytes)."""
        import base64
        out: dict[str, Any] = {
            "episode_index": self.episode_index, "frame_index": self.frame_index, "length": self.length,
            "timestamp": self.timestamp, "action": self.action_view(), "labels": self.labels,
            "pose": {"frame": "world", "position_m": [float(v) for v in self.pose[:3]],
                     "wxyz": [float(v) for v in self.pose[3:7]]},
            "force_torque": [_json_number(v) for v in self.force_torque],
        }
        h, w = self.image.shape[:2]
        image: dict[str, Any] = {"media_type": "image/png", "height": int(h), "width": int(w),
                                 "url": f"/api/recordings/{self.episode_index}/frames/{self.frame_index}/image.png"}
        if with_image:
            image["png_base64"] = base64.b64encode(self.png).decode("ascii")
        out["image"] = image
        return out


class ReplayLibrary:
    """Read-only access to the console's dataset for replay (any thread; one lock)."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        self._lock = threading.Lock()
        self._reader: DatasetReader | None = None
        self._key: tuple[int, int] | None = None

    # --- the reader, current -----------------------------------------------------------------
    def _version(self) -> tuple[int, int] | None:
        try:
            st = (self.root / INFO_PATH).stat()
        except FileNotFoundError:
            return None
        return st.st_mtime_ns, st.st_size

    def _current(self) -> DatasetReader | None:
        """The reader of the dataset as saved now (``None``: nothing saved yet). Caller holds
        the lock."""
        key = self._version()
        if key is None:
            self._reader, self._key = None, None
            return None
        if self._reader is not None and key == self._key:
            return self._reader
        for attempt in (0, 1):
            try:
                self._reader, self._key = DatasetReader(self.root), key
                return self._reader
            except (DatasetFormatError, OSError, ValueError) as e:
                if attempt:
                    raise Conflict(f"the dataset {self.root} cannot be read now ({e}); it may be being "
                                   "saved: try again") from None
                time.sleep(0.2)  # a save in progress rewrites the tables: once more
                key = self._version() or key
        return None  # (not reached)

    def _episode_row(self, reader: DatasetReader | None, episode_index: int) -> dict[str, Any]:
        if reader is None:
            raise NotFound(f"no recordings yet in {self.root}")
        try:
            return reader.episode(int(episode_index))
        except KeyError:
            have = reader.episode_indices
            span = f"0..{max(have)}" if have else "none"
            raise NotFound(f"no episode {episode_index} in {self.root} (saved episodes: {span})") from None

    # --- what a client asks ------------------------------------------------------------------
    def episodes(self) -> list[dict[str, Any]]:
        """The saved episodes (newest last): the recorder's listing columns."""
        with self._lock:
            reader = self._current()
            return [] if reader is None else [{k: r.get(k) for k in LIST_COLUMNS} for r in reader.episodes]

    def episode(self, episode_index: int) -> dict[str, Any]:
        """One episode's metadata and its steps (no images): per frame the timestamp, action
        (index and name), stage, gate and stop label -- what a scrubber or timeline needs."""
        with self._lock:
            reader = self._current()
            row = self._episode_row(reader, episode_index)
            assert reader is not None
            pos = reader.episode_positions(int(episode_index))
            sl = slice(pos.start, pos.stop)
            col = {k: reader.column(k)[sl] for k in ("timestamp", ACTION_KEY)}
            labels = {k[len(LABEL_PREFIX):]: reader.column(k)[sl] for k in reader.schema.numeric_keys
                      if k.startswith(LABEL_PREFIX) and reader.schema.features[k].shape == (1,)}
            fps = reader.fps
        meta = {k: row.get(k) for k in LIST_COLUMNS}
        actions = [int(a) for a in col[ACTION_KEY]]
        return {**meta, "fps": fps, "steps": {
            "timestamp": [float(t) for t in col["timestamp"]],
            "action": actions, "action_name": [action_name(a) for a in actions],
            **{name: [_json_number(v) for v in values] for name, values in labels.items()}}}

    def frame(self, episode_index: int, frame_index: int) -> ReplayFrame:
        """Frame ``frame_index`` (0-based, within the episode) of an episode, as saved."""
        with self._lock:
            reader = self._current()
            row = self._episode_row(reader, episode_index)
            assert reader is not None
            positions = reader.episode_positions(int(episode_index))
            n = int(row["length"])
            if not 0 <= int(frame_index) < n:
                raise NotFound(f"episode {episode_index} has frames 0..{n - 1}; no frame {frame_index}")
            p = positions[int(frame_index)]
            try:
                png = reader.image_bytes(ULTRASOUND_IMAGE_KEY, reader.global_index(p))
                image = reader.image(ULTRASOUND_IMAGE_KEY, p)[:, :, 0]
            except (OSError, pa.ArrowException, DatasetFormatError) as e:
                # (Saves replace files atomically, so an open reader keeps reading what it
                # opened; this is a damaged file: reopen next time, refuse now.)
                self._reader, self._key = None, None
                raise Conflict(f"episode {episode_index} frame {frame_index} cannot be read: {e}") from None
            state = np.asarray(reader.column(STATE_KEY)[p], dtype=np.float64)
            labels: dict[str, Any] = {}
            for key in reader.schema.numeric_keys:
                if not key.startswith(LABEL_PREFIX):
                    continue
                ft = reader.schema.features[key]
                v = reader.column(key)[p]
                if ft.shape == (1,):
                    labels[key[len(LABEL_PREFIX):]] = _json_number(v)
                else:
                    names = ft.names or tuple(str(i) for i in range(ft.shape[0]))
                    labels[key[len(LABEL_PREFIX):]] = {nm: _json_number(x) for nm, x in zip(names, v)}
            return ReplayFrame(episode_index=int(episode_index), frame_index=int(frame_index), length=n,
                               timestamp=float(reader.column("timestamp")[p]), png=png, image=image,
                               pose=state[:7].copy(), force_torque=state[7:13].copy(),
                               action=int(reader.column(ACTION_KEY)[p]), labels=labels)
