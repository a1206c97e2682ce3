"""The runtime history of a learned policy: the frames of the current stage and the actions taken,
each frame preprocessed as in training and encoded at most once per encoder.

Padding follows training exactly (``ultrahit.data.sequences`` with
``restart_at_stage_change``, as ``ultrahit.training.data.windows`` builds the windows): a window
of ``T`` positions ending at the newest frame; positions before the stage's first frame repeat
that first frame and carry the pad action; the action at a real position is the action taken
after that frame (a stop is the pad action); the newest position has no action input (the
model adds the pad token itself). The history restarts when the stage changes, since training
windows never reach back across the stage change.

Preprocessing is ``ultrahit.training.data.FrameTable.load``'s: the grey ``uint8`` image is
area-resized to the encoder's input size, rounded back to ``uint8`` values and divided by 255
(:func:`preprocess`).

Frames, features and actions are NumPy arrays, whichever backend runs the networks (torch or
ONNX Runtime): the history calls ``encode(key, frames) -> features``, nothing else.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ...models.frames import resize_levels

__all__ = ["FeatureHistory", "preprocess"]


def preprocess(image: np.ndarray, img_size: int) -> np.ndarray:
    """One grey frame ``uint8 [H, W]`` (or ``[H, W, 1]``) -> ``float32 [1, 1, S, S]`` in [0, 1],
    exactly as training prepares it (area resize, rounded to ``uint8`` levels, / 255)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[-1] == 1:
        img = img[..., 0]
    if img.ndim != 2:
        raise ValueError(f"expected a grey image [H, W] or [H, W, 1], got shape {list(np.shape(image))}")
    out = resize_levels(img[None], img_size)
    out /= np.float32(255.0)
    return out


@dataclass
class _Frame:
    images: dict[int, np.ndarray]  # input size -> [1, 1, S, S]
    features: dict[str, np.ndarray] = field(default_factory=dict)  # encoder key -> [F]
    action: int | None = None  # action taken after this frame (None: not yet, or a stop)


class FeatureHistory:
    """The last ``length`` frames of the current stage with per-encoder cached features.

    Args:
        length: the window length ``T``.
        sizes: encoder key -> its input size; every key is encoded lazily, when a model first
            asks for it, and each frame at most once per key.
        encode: ``(key, frames [N, 1, S, S]) -> features [N, F]``, the run's encoders
            (:meth:`~.run_folder.RuntimeModels.encode`).
        pad_action: the pad token id (12).
    """

    def __init__(self, length: int, sizes: dict[str, int], encode: Callable[[str, np.ndarray], np.ndarray],
                 pad_action: int = 12) -> None:
        if length < 1:
            raise ValueError(f"length must be at least 1, got {length}")
        self.length = length
        self.encoder_sizes = dict(sizes)
        self._encode = encode
        self.pad_action = pad_action
        self.sizes = sorted(set(self.encoder_sizes.values()))
        self.encoded_frames = {k: 0 for k in self.encoder_sizes}  # frames encoded so far, per key (a check)
        self.reset()

    def reset(self) -> None:
        """Forget every frame (a new scan or a new stage)."""
        self._frames: deque[_Frame] = deque(maxlen=self.length)
        self._seen = 0  # frames pushed since the reset (the window pads while < length)

    def __len__(self) -> int:
        return self._seen

    def snapshot(self) -> tuple[list[_Frame], int, int | None]:
        """The window as it is now (frames are shared, their actions copied): for :meth:`restore`."""
        return list(self._frames), self._seen, (self._frames[-1].action if self._frames else None)

    def restore(self, snap: tuple[list[_Frame], int, int | None]) -> None:
        """Go back to a :meth:`snapshot` (cached features are kept)."""
        frames, self._seen, last_action = snap
        self._frames = deque(frames, maxlen=self.length)
        if self._frames:
            self._frames[-1].action = last_action

    def push(self, image: np.ndarray) -> None:
        """Add the newest frame (preprocessed once per input size, not yet encoded)."""
        imgs = {s: preprocess(image, s) for s in self.sizes}
        self._frames.append(_Frame(imgs))
        self._seen += 1

    def push_features(self, features: dict[str, np.ndarray]) -> None:
        """Add the newest frame as features already computed for every encoder key (a policy
        fed the simulator's state has no image to encode)."""
        missing = sorted(set(self.encoder_sizes) - set(features))
        if missing:
            raise ValueError(f"push_features needs a feature for every encoder key; missing {', '.join(missing)}")
        self._frames.append(_Frame({}, {k: np.asarray(v, dtype=np.float32) for k, v in features.items()}))
        self._seen += 1

    def set_action(self, action: int | None) -> None:
        """Record the action taken after the newest frame (``None`` or a stop: the pad token)."""
        if not self._frames:
            raise RuntimeError("no frame in the history yet")
        self._frames[-1].action = action

    def _window(self) -> list[_Frame]:
        if not self._frames:
            raise RuntimeError("no frame in the history yet; push() one first")
        frames = list(self._frames)
        # Before the stage's first frame: repeat it (the first frame is still held while padding).
        return [frames[0]] * (self.length - len(frames)) + frames

    def _n_pad(self) -> int:
        return self.length - len(self._frames)

    def features(self, key: str, newest_only: bool = False) -> np.ndarray:
        """Window features ``[1, T, F]`` (or ``[1, F]`` of the newest frame) of encoder ``key``;
        frames not yet encoded by it are encoded now, together, once."""
        window = [self._frames[-1]] if newest_only else self._window()
        todo = list({id(f): f for f in window if key not in f.features}.values())
        if todo:
            size = self.encoder_sizes[key]
            feats = self._encode(key, np.concatenate([f.images[size] for f in todo]))
            for f, v in zip(todo, feats):
                f.features[key] = v
            self.encoded_frames[key] += len(todo)
        if newest_only:
            return window[0].features[key][None]
        return np.stack([f.features[key] for f in window])[None]

    def frames(self, key: str) -> np.ndarray:
        """The window's preprocessed frames ``[1, T, 1, S, S]`` for encoder ``key`` (for the
        re-encoding reference path: benchmarks and tests)."""
        size = self.encoder_sizes[key]
        return np.concatenate([f.images[size] for f in self._window()])[None]

    def action_history(self) -> np.ndarray:
        """Past actions of the window ``[1, T-1]`` (pad token on padded positions and stops)."""
        window, n_pad = self._window(), self._n_pad()
        acts = [self.pad_action if (i < n_pad or f.action is None) else int(f.action)
                for i, f in enumerate(window[:-1])]
        return np.array([acts], dtype=np.int64).reshape(1, len(acts))
