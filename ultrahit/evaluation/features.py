"""Image features for the paper's feature-cosine-similarity metric.

The paper extracts features with the encoder of the pre-trained Stop Model. That encoder comes
from a training run folder (``RUN/stop/pretrained_model/``, the layout of ``ultrahit train``);
anything with the :class:`FeatureEncoder` shape can stand in (tests use a tiny one). Without an
encoder the metric is reported as "n/a (no encoder)", never made up.
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

#: Where a run folder keeps the Stop Model (``ultrahit train``'s layout), tried in this order.
STOP_MODEL_DIRS = ("stop/pretrained_model", "pretrained_model", ".")


@runtime_checkable
class FeatureEncoder(Protocol):
    """Grey frames ``uint8 [N, H, W]`` -> feature vectors ``float [N, F]``."""

    name: str  # recorded in the report's settings, so runs with different encoders never mix

    def encode(self, frames: np.ndarray) -> np.ndarray: ...


class StopModelEncoder:
    """The pooled image features of a trained Stop Model (``model.encode``), on the CPU.

    Frames are scaled to [0, 1] and area-resized to the encoder's input size, as the training
    data is (``ultrahit.training.data``).
    """

    def __init__(self, model, img_size: int, name: str, batch: int = 64):
        self.model, self.img_size, self.name, self.batch = model, int(img_size), name, batch

    def encode(self, frames: np.ndarray) -> np.ndarray:
        import torch
        import torch.nn.functional as F
        x = np.asarray(frames)
        if x.ndim != 3:
            raise ValueError(f"frames must be [N, H, W] grey images, got shape {list(x.shape)}")
        out = []
        with torch.no_grad():
            for i in range(0, len(x), self.batch):
                t = torch.from_numpy(np.ascontiguousarray(x[i:i + self.batch])).float().div_(255.0).unsqueeze(1)
                if t.shape[-2:] != (self.img_size, self.img_size):
                    t = F.interpolate(t, size=(self.img_size, self.img_size), mode="area")
                out.append(self.model.encode(t).float().cpu().numpy())
        return np.concatenate(out, axis=0)


def _stop_model_folder(run: Path) -> Path:
    for sub in STOP_MODEL_DIRS:
        if (run / sub / "config.json").is_file():
            return run / sub
    raise ValueError(f"{run} holds no Stop Model: looked for "
                     + ", ".join(str(run / s / "config.json") for s in STOP_MODEL_DIRS))


def load_run_encoder(run: str | Path) -> FeatureEncoder:
    """The Stop Model's encoder of a training run folder; clear errors for a bad folder."""
    run = Path(run)
    if not run.is_dir():
        raise ValueError(f"encoder run folder {run} does not exist")
    folder = _stop_model_folder(run)
    try:
        from ..models.io import load_pretrained  # (lazy: torch loads only when an encoder is asked for)
    except ImportError as e:
        raise ValueError(f"cannot load the Stop Model of {run}: the learning stack (ultrahit.models) "
                         f"is not available in this checkout ({e})") from None
    import torch
    torch.set_num_threads(1)  # one per worker process: the workers already use every core
    model = load_pretrained(folder, map_location="cpu")
    if getattr(getattr(model, "encoder", None), "privileged", False):
        # Heads trained on the expert's state have no image encoder of their own; a composed run's
        # perception is the network that reads its images.
        perception = run / "perception" / "pretrained_model"
        if not (perception / "config.json").is_file():
            raise ValueError(f"the Stop Model of {run} reads the simulator's state (preset state), not images; "
                             f"give as the feature encoder a run trained on images, or none")
        model, folder = load_pretrained(perception, map_location="cpu"), perception
        size = model.config.encoder.img_size
        return StopModelEncoder(model, size, name=f"perception:{folder.resolve()}")
    if not hasattr(model, "encode"):
        raise ValueError(f"{folder} holds a {type(model).__name__} without an encode() method")
    size = getattr(getattr(getattr(model, "config", None), "encoder", None), "img_size", None)
    if size is None:
        raise ValueError(f"{folder}: cannot tell the encoder's input size (config.encoder.img_size)")
    return StopModelEncoder(model, size, name=f"stop-model:{folder.resolve()}")
