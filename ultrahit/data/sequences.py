"""Fixed-length history windows for sequence models (numpy only, no torch).

Sampling rule. The samples are the frames ``t`` of the selected episodes (optionally only
frames whose ``label.stage`` is in ``stages``), in dataset order. Sample ``t`` holds:

* frames ``t-T+1 .. t`` (``T = length``) of the same episode: images of every image key
  (``[T, H, W, C]`` uint8) and, if present, ``observation.state`` (``[T, 13]``). Positions
  before the episode start (or before the current stage's first frame with
  ``restart_at_stage_change``) repeat that first frame; ``frame_mask`` (``[T]`` bool) is False
  there. Windows never cross an episode boundary.
* ``action_history`` (``[T-1]`` int64): the actions taken at frames ``t-T+1 .. t-1``, i.e. the
  action that followed each earlier frame of the window; ``pad_action`` where the position is
  padding (``action_history_mask`` False) or the stored action is ``NO_ACTION`` (a stop frame).
  The model's last token (step ``t``) has no action input: that is what it predicts.
* the targets of step ``t``: ``action`` and every ``label.*`` feature (shape-[1] features as
  scalars), plus ``index``, ``episode_index``, ``frame_index``.

``sampler[i]`` returns one sample, ``sampler.get_batch(indices)`` a batch with a leading
dimension (much faster per sample). Images are decoded once into a
:mod:`~ultrahit.data.frame_cache` array.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .frame_cache import CacheMode, load_frames
from .layout import SPLITS
from .reader import DatasetReader
from .schema import ACTION_KEY, NO_ACTION, NUM_ACTIONS, STATE_KEY


@dataclass(frozen=True)
class SequenceConfig:
    """What the sampler returns and which steps it samples.

    Attributes:
        length: window length T (5, the paper's choice).
        image_keys: image features in the window (``None``: all image features).
        state_key: numeric feature also given per window frame (``None`` to leave out; ignored
            if the dataset lacks it).
        action_key: the action feature.
        pad_action: action id for padded history positions (12 = one past the 12 actions,
            the paper's learned pad token).
        stages: sample only steps whose ``label.stage`` is one of these (``None``: all).
        splits: sample only episodes of these splits (``None``: all).
        episodes: sample only these episode indices (``None``: all).
        successful_only: skip episodes saved with ``success=False``.
        include_recovered: include episodes saved by crash recovery (default False).
        restart_at_stage_change: windows also do not reach back across the stage-1 to
            stage-2 change inside an episode.
        cache: ``"memory"`` or ``"disk"`` (see :mod:`~ultrahit.data.frame_cache`).
        cache_dir: folder of disk caches (default ``<root>/.ultrahit/cache``).
        decode_threads: threads used to decode the PNGs once.
    """

    length: int = 5
    image_keys: tuple[str, ...] | None = None
    state_key: str | None = STATE_KEY
    action_key: str = ACTION_KEY
    pad_action: int = NUM_ACTIONS
    stages: tuple[int, ...] | None = None
    splits: tuple[str, ...] | None = None
    episodes: tuple[int, ...] | None = None
    successful_only: bool = False
    include_recovered: bool = False
    restart_at_stage_change: bool = False
    cache: CacheMode = "memory"
    cache_dir: Path | None = None
    decode_threads: int = 1

    def __post_init__(self) -> None:
        if self.length < 1:
            raise ValueError(f"length must be >= 1, got {self.length}")
        if self.splits is not None and any(s not in SPLITS for s in self.splits):
            raise ValueError(f"splits must be among {SPLITS}, got {self.splits}")
        if self.pad_action in range(NUM_ACTIONS):
            raise ValueError(f"pad_action {self.pad_action} collides with a real action id 0..{NUM_ACTIONS - 1}")


class SequenceSampler:
    """History windows over a dataset; see the module docstring for the rule."""

    def __init__(self, dataset: str | os.PathLike[str] | DatasetReader,
                 config: SequenceConfig | None = None) -> None:
        self.config = cfg = config or SequenceConfig()
        reader = dataset if isinstance(dataset, DatasetReader) else DatasetReader(dataset)
        if reader.splits is not None:
            reader = DatasetReader(reader.root)  # global indexing needs every episode
        self.reader = reader
        feats = reader.schema.features
        self.image_keys = tuple(cfg.image_keys) if cfg.image_keys is not None else reader.schema.image_keys
        for k in self.image_keys:
            if k not in feats or not feats[k].is_image:
                raise KeyError(f"{k!r} is not an image feature; images: {list(reader.schema.image_keys)}")
        if cfg.action_key not in feats:
            raise KeyError(f"action feature {cfg.action_key!r} not in the dataset ({list(feats)})")
        self.state_key = cfg.state_key if cfg.state_key in feats else None
        self.label_keys = tuple(k for k in feats if k.startswith("label."))
        if cfg.stages is not None and "label.stage" not in feats:
            raise KeyError("stages filter given but the dataset has no label.stage feature")

        n = reader.total_frames_all
        self._actions = reader.column(cfg.action_key).astype(np.int64)
        self._labels = {k: reader.column(k) for k in self.label_keys}
        self._state = reader.column(self.state_key) if self.state_key else None
        self._episode = reader.column("episode_index")
        self._frame_index = reader.column("frame_index")
        seg_start = np.empty(n, dtype=np.int64)
        chosen = np.zeros(n, dtype=bool)
        stage = self._labels.get("label.stage")
        for r in reader.all_episode_rows:
            lo, hi = r["dataset_from_index"], r["dataset_to_index"]
            seg_start[lo:hi] = lo
            s2 = r.get("stage2_start_frame", -1)
            if cfg.restart_at_stage_change and s2 is not None and s2 > 0:
                seg_start[lo + s2:hi] = lo + s2
            if self._episode_selected(r):
                chosen[lo:hi] = True
        if cfg.stages is not None and stage is not None:
            chosen &= np.isin(stage, cfg.stages)
        self._seg_start = seg_start
        self.steps = np.flatnonzero(chosen).astype(np.int64)
        self._frames = {k: load_frames(reader, k, cfg.cache, cfg.cache_dir, cfg.decode_threads)
                        for k in self.image_keys}
        T = cfg.length
        self._offsets = np.arange(-(T - 1), 1, dtype=np.int64)

    def _episode_selected(self, row: dict[str, Any]) -> bool:
        cfg = self.config
        if cfg.splits is not None and row["split"] not in cfg.splits:
            return False
        if cfg.episodes is not None and row["episode_index"] not in cfg.episodes:
            return False
        if cfg.successful_only and not row.get("success", True):
            return False
        if not cfg.include_recovered and row.get("recovered", False):
            return False
        return True

    def __len__(self) -> int:
        return int(len(self.steps))

    def window(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Dataset indices of sample ``i``'s window (``[T]``, padding repeats the first frame)
        and its mask (True = real frame)."""
        idx, mask = self._windows(np.array([self._step(i)]))
        return idx[0], mask[0]

    def _step(self, i: int) -> int:
        n = len(self.steps)
        j = int(i) + n if int(i) < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"sample {i} out of range 0..{n - 1}")
        return int(self.steps[j])

    def _windows(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raw = t[:, None] + self._offsets[None, :]
        start = self._seg_start[t][:, None]
        return np.maximum(raw, start), raw >= start

    def get_batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
        """Samples ``indices`` stacked along a leading batch dimension ``B``."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = len(self.steps)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"sample indices must lie in -{n}..{n - 1}")
        t = self.steps[idx]
        win, mask = self._windows(t)
        out: dict[str, np.ndarray] = {}
        for k, frames in self._frames.items():
            out[k] = frames[win.reshape(-1)].reshape(len(t), len(self._offsets), *frames.shape[1:])
        if self._state is not None:
            out[self.state_key] = self._state[win]  # type: ignore[index]
        out["frame_mask"] = mask
        hist_idx, hist_mask = win[:, :-1], mask[:, :-1]
        hist = self._actions[hist_idx]
        hist = np.where(hist_mask & (hist != NO_ACTION), hist, self.config.pad_action)
        out["action_history"] = hist
        out["action_history_mask"] = hist_mask
        out["action"] = self._actions[t]
        for k, v in self._labels.items():
            out[k] = v[t]
        out["index"] = t
        out["episode_index"] = self._episode[t]
        out["frame_index"] = self._frame_index[t]
        return out

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        """One sample (no batch dimension)."""
        batch = self.get_batch([self._step_position(i)])
        return {k: v[0] for k, v in batch.items()}

    def _step_position(self, i: int) -> int:
        self._step(i)  # range check
        return int(i)
