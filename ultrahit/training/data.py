"""Training data: every frame of a dataset decoded and resized once, and history windows.

:class:`FrameTable` holds the dataset's frames at the model's input size (``uint8 [N, S, S]``,
global dataset index) and the per-frame labels; :func:`windows` builds the sequence samples of
one split and stage with the project's :class:`~ultrahit.data.SequenceSampler` (windows never
cross an episode or the stage change). Training then encodes each distinct frame of a batch
once (:func:`unique_frames`) or uses features cached for every frame.

A table loaded with ``inputs="expert_state"`` holds, in place of the frames, the privileged
expert's state features of every frame (``float32 [N, F]``, from ``label.expert_state``): what
the decision-ceiling runs train the same heads on. Its images are never decoded.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..data import DatasetReader, SequenceConfig, SequenceSampler
from ..data.frame_cache import iter_decoded
from ..data.schema import ACTION_KEY, EXPERT_STATE_KEY, LABEL_ACTION_KEY, ULTRASOUND_IMAGE_KEY
from ..models.frames import resize_levels

INPUTS = ("image", "expert_state")  #: what a FrameTable holds per frame

REQUIRED_FEATURES = (ULTRASOUND_IMAGE_KEY, ACTION_KEY, "label.stage", "label.gate", "label.stop",
                     "label.distances", "label.view_scores")


class TrainingDataError(ValueError):
    """The dataset cannot train or evaluate this model (missing features, wrong size, empty split)."""


def dataset_fingerprint(root: Path) -> str:
    """Short hash of the dataset's ``info.json`` and episode table (what was recorded, not where)."""
    h = hashlib.sha256()
    root = Path(root)
    h.update((root / "meta" / "info.json").read_bytes())
    for p in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def pick_train_subjects(train_subjects: Sequence[str], n: int, seed: int = 0, where: str = "the data") -> list[str]:
    """The ``n`` anatomies ``train_subjects=n`` keeps of these training subject ids (repeats
    allowed): the first ``n`` of a seeded permutation of the sorted distinct ids, so the set
    for a smaller ``n`` is inside that of a larger one. ``where`` names the data in the error."""
    subjects = sorted(set(train_subjects))
    if not 1 <= n <= len(subjects):
        raise TrainingDataError(f"train_subjects {n}: {where} has {len(subjects)} training anatomies "
                                f"(give 1..{len(subjects)}, or leave it out for all)")
    order = np.random.default_rng(seed).permutation(len(subjects))
    return sorted(subjects[i] for i in order[:n])


@dataclass
class FrameTable:
    """All frames of a dataset at the model input size, with their labels (global index)."""

    root: Path
    frames: np.ndarray  # uint8 [N, S, S] (inputs "image") or float32 [N, F] (inputs "expert_state")
    source_size: tuple[int, int]
    split: np.ndarray  # str per frame
    subject: np.ndarray  # str per frame
    stage: np.ndarray
    gate: np.ndarray
    stop: np.ndarray
    action: np.ndarray  # executed action (the history the sequence models read)
    distances: np.ndarray  # float32 [N, 6]
    view_scores: np.ndarray  # float32 [N, 2]
    reader: DatasetReader
    fingerprint: str
    label_action: np.ndarray | None = None  # expert's action where it differs (policy rollouts)
    contact_force: np.ndarray | None = None  # axial F/T force (N) from observation.state
    state: np.ndarray | None = None  # observation.state [N, 13]
    inputs: str = "image"

    def in_force_band(self, band: tuple[float, float]) -> np.ndarray:
        """Frames whose recorded contact force is inside ``band`` (all, if the state is absent):
        outside it the runtime's force guard acts, not the learned heads."""
        if self.contact_force is None:
            return np.ones(len(self.frames), dtype=bool)
        inside = (self.contact_force >= band[0]) & (self.contact_force <= band[1])
        return inside | self.state_missing

    @property
    def state_missing(self) -> np.ndarray:
        """Frames whose ``observation.state`` is all zeros: nothing was recorded (a pose always
        has a unit quaternion), as in imported or synthetic datasets."""
        if self.state is None:
            return np.ones(len(self.frames), dtype=bool)
        return ~np.any(self.state != 0, axis=1)

    @property
    def target_action(self) -> np.ndarray:
        """The action to learn: ``label.action`` where the dataset has it (DAgger rollouts), else
        the executed ``action`` (expert demonstrations, where the two are the same)."""
        return self.action if self.label_action is None else self.label_action

    @classmethod
    def load(cls, root: str | Path, img_size: int, expected_source_size: tuple[int, int] | None = None,
             decode_threads: int = 2, inputs: str = "image",
             decode_episode: Callable[[dict], bool] | None = None, stage_masked: bool = False) -> "FrameTable":
        """Decode every frame once and resize it (area) to ``img_size``; check what is needed.
        ``inputs="expert_state"``: the expert's state features instead (no image decoded).
        ``decode_episode``: given an episode's metadata row, whether its frames are decoded;
        the others' frames stay black (for a caller that drops them, such as a subset draw).
        ``stage_masked`` (with ``inputs="expert_state"``): each frame's features of the other
        stage are 0 (a preset's ``stage_features``)."""
        if inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {', '.join(INPUTS)}, got {inputs!r}")
        root = Path(root)
        if not (root / "meta" / "info.json").is_file():
            raise TrainingDataError(f"{root} is not a dataset (meta/info.json is missing)")
        reader = DatasetReader(root)
        feats = reader.schema.features
        missing = [k for k in REQUIRED_FEATURES if k not in feats]
        if missing:
            raise TrainingDataError(f"dataset {root} lacks the feature(s) {', '.join(missing)} that training needs "
                                    f"(needed: {', '.join(REQUIRED_FEATURES)}); record it with `ultrahit generate`")
        h, w, c = feats[ULTRASOUND_IMAGE_KEY].shape
        if expected_source_size is not None and (h, w) != tuple(expected_source_size):
            raise TrainingDataError(f"dataset {root} has {h}x{w} images but the model was trained on "
                                    f"{expected_source_size[0]}x{expected_source_size[1]} images")
        if h != w or h < img_size or c != 1:
            raise TrainingDataError(f"dataset {root} has {h}x{w}x{c} images; training needs square grayscale "
                                    f"images of at least the model input size {img_size}")
        n = reader.total_frames_all
        if inputs == "expert_state":
            if EXPERT_STATE_KEY not in feats:
                raise TrainingDataError(f"dataset {root} has no {EXPERT_STATE_KEY}, which a model on the expert's "
                                        f"state trains on; record one with `ultrahit generate` (it stores it)")
            from ..policies.expert_rule import state_features
            frames = state_features(reader.column(EXPERT_STATE_KEY))
        else:
            wanted = None
            if decode_episode is not None:
                wanted = np.zeros(n, dtype=bool)
                for r in reader.all_episode_rows:
                    if decode_episode(r):
                        wanted[r["dataset_from_index"]:r["dataset_to_index"]] = True
            frames = cls._decode(reader, n, img_size, decode_threads, wanted)
        split = np.empty(n, dtype=object)
        subject = np.empty(n, dtype=object)
        for r in reader.all_episode_rows:
            split[r["dataset_from_index"]:r["dataset_to_index"]] = r["split"]
            subject[r["dataset_from_index"]:r["dataset_to_index"]] = r["subject_id"]
        col = reader.column
        stage = col("label.stage").astype(np.int64)
        if stage_masked:
            if inputs != "expert_state":
                raise ValueError("stage_masked applies to the expert's state features (inputs='expert_state')")
            from ..policies.expert_rule import mask_other_stage
            frames = mask_other_stage(frames, stage)
        label_action = col(LABEL_ACTION_KEY).astype(np.int64) if LABEL_ACTION_KEY in feats else None
        # observation.state holds the F/T force at 7..9; the sensor's z points out of the patient.
        state = col("observation.state").astype(np.float32) if "observation.state" in feats else None
        force = None if state is None else -state[:, 9]
        return cls(root, frames, (h, w), split, subject, stage,
                   col("label.gate").astype(np.int64), col("label.stop").astype(np.int64),
                   col(ACTION_KEY).astype(np.int64), col("label.distances").astype(np.float32),
                   col("label.view_scores").astype(np.float32), reader, dataset_fingerprint(root), label_action,
                   force, state, inputs)

    @staticmethod
    def _decode(reader: DatasetReader, n: int, img_size: int, threads: int,
                wanted: np.ndarray | None = None) -> np.ndarray:
        """Every frame (those ``wanted``), decoded and area-resized to ``img_size`` (``uint8 [n, S, S]``)."""
        # Resized group by group as they are decoded: the full-size frames of a large aggregate
        # (DAgger: 62k frames of 256^2 = 4 GB) are never all in memory at once.
        frames = np.empty((n, img_size, img_size), dtype=np.uint8)
        for lo, raw in iter_decoded(reader, ULTRASOUND_IMAGE_KEY, threads, wanted):
            for a in range(0, len(raw), 512):
                chunk = raw[a:a + 512, :, :, 0]
                frames[lo + a:lo + a + len(chunk)] = resize_levels(chunk, img_size)[:, 0].astype(np.uint8)
        return frames

    def indices(self, split: str | tuple[str, ...], stage: int | None = None) -> np.ndarray:
        """Global indices of the frames of a split or splits (and stage); an empty one is an error."""
        m = np.isin(self.split, list(_splits(split)))
        if stage is not None:
            m &= self.stage == stage
        idx = np.flatnonzero(m)
        if idx.size == 0:
            what = f"split {split!r}" + (f", stage {stage}" if stage is not None else "")
            have = sorted(set(self.split.tolist()))
            raise TrainingDataError(f"dataset {self.root} has no frames in {what} (splits present: {', '.join(have)})")
        return idx

    def keep_train_subjects(self, n: int, seed: int = 0) -> list[str]:
        """Keep the training frames of ``n`` of the training anatomies only: the others' frames
        move to the split ``unused`` (val frames are untouched). The draw is a seeded
        permutation of the sorted subject ids, so the ``n`` kept for a smaller ``n`` are among
        those of a larger one. Returns the kept ids."""
        kept = pick_train_subjects(self.subject[self.split == "train"].tolist(), n, seed, f"dataset {self.root}")
        drop = (self.split == "train") & ~np.isin(self.subject, kept)
        self.split = np.where(drop, "unused", self.split)
        return kept

    def subjects_by_split(self) -> dict[str, set[str]]:
        """Subject ids of each split (used to prove no subject is in two splits)."""
        return {s: set(self.subject[self.split == s].tolist()) for s in sorted(set(self.split.tolist()))}

    def tensor(self, idx: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
        """Frames ``idx`` as float ``[n, 1, S, S]`` in [0, 1] (state features ``[n, F]`` for a
        table of ``inputs="expert_state"``)."""
        if self.inputs == "expert_state":
            return torch.from_numpy(self.frames[np.asarray(idx)]).to(device)
        return torch.from_numpy(self.frames[np.asarray(idx)]).to(device).float().div_(255.0)[:, None]


@dataclass
class WindowSet:
    """Sequence samples of one split and stage: window frame indices and step targets."""

    window: np.ndarray  # int64 [M, T] global frame indices (padding repeats the first frame)
    action_history: np.ndarray  # int64 [M, T-1], pad token where padded
    step: np.ndarray  # int64 [M] global index of the predicted step
    prev_action: np.ndarray  # int64 [M] action taken after the previous frame (-1 if none)

    def __len__(self) -> int:
        return len(self.step)

    def subset(self, keep: np.ndarray) -> "WindowSet":
        return WindowSet(self.window[keep], self.action_history[keep], self.step[keep], self.prev_action[keep])


def _splits(split: str | tuple[str, ...]) -> tuple[str, ...]:
    return (split,) if isinstance(split, str) else tuple(split)


def windows(table: FrameTable, split: str | tuple[str, ...], stage: int, length: int,
            pad_action: int = 12) -> WindowSet:
    """History windows of length ``length`` for every frame of ``split`` (one or several) in ``stage``."""
    table.indices(split, stage)  # clear error on an empty split
    cfg = SequenceConfig(length=length, image_keys=(), state_key=None, stages=(stage,), splits=_splits(split),
                         restart_at_stage_change=True, pad_action=pad_action)
    sampler = SequenceSampler(table.reader, cfg)
    n = len(sampler)
    batch = sampler.get_batch(np.arange(n))
    win = np.stack([sampler.window(i)[0] for i in range(n)]) if n else np.zeros((0, length), np.int64)
    step = batch["index"].astype(np.int64)
    prev = np.full(n, -1, dtype=np.int64)
    if length > 1:
        h, hm = batch["action_history"][:, -1], batch["action_history_mask"][:, -1]
        prev = np.where(hm & (h < pad_action), h, -1)
    else:
        before = step - 1
        same = ((before >= 0) & (table.reader.column("episode_index")[np.maximum(before, 0)] ==
                                 table.reader.column("episode_index")[step])
                & (table.stage[np.maximum(before, 0)] == stage))
        prev = np.where(same, table.action[np.maximum(before, 0)], -1)
    return WindowSet(win.astype(np.int64), batch["action_history"].astype(np.int64), step, prev)


def unique_frames(window: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distinct frame indices of a batch of windows, inverse map ``[B, T]``): encode each once."""
    u, inv = np.unique(window.reshape(-1), return_inverse=True)
    return u, inv.reshape(window.shape)


def fingerprint_json(obj: object) -> str:
    """Stable short hash of a JSON-able object (configs)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]
