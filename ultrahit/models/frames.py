"""The one frame preparation of every model input, shared by training and the runtime policies.

Grey ``uint8`` frames are area-resized to the encoder's input size and rounded back to
``uint8`` levels; training stores those levels (``training.data.FrameTable``) and the runtime
divides them by 255 (``policies.learned.history.preprocess``). Keeping both on this function is
what guarantees that a deployed policy sees exactly the pixels it was trained on.

It is NumPy, not torch, so that a policy running its networks on ONNX Runtime prepares its
frames without importing torch. The area resize is PyTorch's (``F.interpolate(mode="area")``,
i.e. adaptive average pooling: output cell ``i`` averages input rows ``floor(i H / S)`` to
``ceil((i + 1) H / S)``), computed from exact integer bin sums and divided in float32 as
PyTorch's kernel divides (``sum / kh / kw``), so the rounded levels are the same bits
(``tests/models/test_frames.py`` compares the two).
"""
from __future__ import annotations

import numpy as np

__all__ = ["resize_levels"]


def _bins(n: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Start (inclusive) and end (exclusive) input index of each of ``s`` adaptive-pooling bins."""
    i = np.arange(s)
    return (i * n) // s, -((-(i + 1) * n) // s)


def resize_levels(frames: np.ndarray, img_size: int) -> np.ndarray:
    """``uint8 [N, H, W]`` -> ``float32 [N, 1, S, S]`` of rounded 0..255 levels (area resize)."""
    x = np.asarray(frames)
    if x.ndim != 3:
        raise ValueError(f"resize_levels expects frames [N, H, W], got shape {list(x.shape)}")
    if x.dtype != np.uint8:
        raise ValueError(f"resize_levels expects uint8 grey levels (what the renderer and the datasets hold), "
                         f"got {x.dtype}")
    n, h, w = x.shape
    if (h, w) == (img_size, img_size):
        return x.astype(np.float32)[:, None]
    # Summed-area table: every bin's sum is exact, whatever its size (int32 holds 255 * H * W
    # up to 8.4 M pixels, at half the memory of int64).
    acc = np.int32 if h * w * 255 < 2**31 else np.int64
    c = np.zeros((n, h + 1, w + 1), acc)
    np.cumsum(x, axis=1, dtype=acc, out=c[:, 1:, 1:])
    np.cumsum(c[:, 1:, 1:], axis=2, out=c[:, 1:, 1:])
    r0, r1 = _bins(h, img_size)
    c0, c1 = _bins(w, img_size)
    rows_hi, rows_lo = c[:, r1], c[:, r0]
    sums = rows_hi[:, :, c1] - rows_lo[:, :, c1] - rows_hi[:, :, c0] + rows_lo[:, :, c0]
    kh = (r1 - r0).astype(np.float32)[:, None]
    kw = (c1 - c0).astype(np.float32)[None, :]
    out = sums.astype(np.float32) / kh / kw
    return np.clip(np.rint(out), 0, 255, out=out)[:, None]
