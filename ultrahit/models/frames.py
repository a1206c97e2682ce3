"""The one frame preparation of every model input, shared by training and the runtime policies.

Grey ``uint8`` frames are area-resized to the encoder's input size and rounded back to
``uint8`` levels; training stores those levels (``training.data.FrameTable``) and the runtime
divides them by 255 (``policies.learned.history.preprocess``). Keeping both on this function is
what guarantees that a deployed policy sees exactly the pixels it was trained on.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["resize_levels"]


def resize_levels(frames: np.ndarray, img_size: int) -> torch.Tensor:
    """``uint8 [N, H, W]`` -> ``float [N, 1, S, S]`` of rounded 0..255 levels (area resize)."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).float()[:, None]
    if x.shape[-2:] != (img_size, img_size):
        x = F.interpolate(x, size=(img_size, img_size), mode="area")
    return x.round_().clamp_(0, 255)
