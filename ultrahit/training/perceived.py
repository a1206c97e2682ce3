"""Heads trained on what a perception estimates, not on the exact state (``perceived_by``).

A ``--preset state`` run trains the hierarchy's heads on the simulator's exact state features.
Composed with a perception (``ultrahit compose``), those heads are fed the perception's
estimates instead, and closed loop those estimates can be far worse at the poses the policy
itself reaches than at the expert's (``scripts/trace_scan.py`` measures by how much, in its
``on_policy_errors.json``). Heads that learned on exact values read such an estimate as the truth.
With ``perceived_by`` the table's state features are replaced, frame by frame, by the estimates
that perception makes from the frame's image (what the heads will be fed at run time), the
measured features (force, stage steps, stage) staying the dataset's and the labels the expert's:
on a DAgger aggregate the heads then learn what to do on the perception's own reading of the
states the policy reaches (Ross et al. 2011 train the learner on its own observations; the
privileged expert is the teacher, as in Chen et al. 2019).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..models.io import CONFIG_NAME, weights_fingerprint
from .data import FrameTable

__all__ = ["PERCEIVED_CACHE", "estimated_features", "perceived_table", "perception_folder"]

PRETRAINED = "pretrained_model"
PERCEIVED_CACHE = "perceived_state.npz"  #: in the run folder: the estimates every family's call reuses


def perception_folder(path: str | Path, what: str = "perceived_by") -> Path:
    """The ``pretrained_model`` folder ``path`` names (itself, or its pretrain folder's); a clear
    error, naming the option ``what`` that gave it, when there is none."""
    folder = Path(path)
    if (folder / PRETRAINED / CONFIG_NAME).is_file():
        folder = folder / PRETRAINED
    if not (folder / CONFIG_NAME).is_file():
        raise ValueError(f"{what} {path}: no {PRETRAINED}/{CONFIG_NAME} and no {CONFIG_NAME} there; give the folder "
                         f"`ultrahit pretrain --out` wrote (or its {PRETRAINED})")
    return folder


def estimated_features(table: FrameTable, perception: Any, batch: int = 512) -> np.ndarray:
    """The state features ``perception`` (a
    :class:`~ultrahit.policies.learned.perception.StatePerception`) estimates from each frame of
    the dataset of ``table`` (an ``expert_state`` table, whose measured features, force, stage
    steps and stage, fill those columns), decoded at the perception's own input size."""
    images = FrameTable.load(table.root, perception.img_size, table.source_size)
    n = len(table.frames)
    if len(images.frames) != n:
        raise ValueError(f"the dataset {table.root} gave {len(images.frames)} images for {n} state rows")
    out = np.empty((n, table.frames.shape[1]), dtype=np.float32)
    for lo in range(0, n, batch):
        idx = np.arange(lo, min(lo + batch, n))
        out[idx] = perception.batch_features(images.tensor(idx), table.frames[idx])
    return out


def perceived_table(table: FrameTable, perception: str | Path, device: torch.device, stage_masked: bool,
                    batch: int = 512, log=print, cache: Path | None = None) -> tuple[FrameTable, dict[str, str]]:
    """``table`` (an ``expert_state`` table) with its state features estimated by ``perception``
    from each frame's image, measured features kept, the other stage's set to 0 when
    ``stage_masked``; and the record of which perception it was (path and weights fingerprint).

    ``cache``: an ``.npz`` file the estimates are kept in (a run's families are trained by one
    call each, and decoding every frame is most of the cost); used only when it was made from
    the same dataset, perception weights and masking, else made again."""
    from ..policies.expert_rule import mask_other_stage
    from ..policies.learned.run import load_perception_model
    if table.inputs != "expert_state":
        raise ValueError("perceived_by replaces the expert's state features; the table holds images")
    folder = perception_folder(perception)
    rec = {"perceived_by": str(folder), "perceived_by_fingerprint": weights_fingerprint(folder)}
    key = f"{table.fingerprint}:{rec['perceived_by_fingerprint']}:{int(stage_masked)}"
    if cache is not None and cache.is_file():
        with np.load(cache) as z:
            if str(z["key"]) == key and z["frames"].shape == table.frames.shape:
                log(f"perceived_by {folder}: the estimates of {len(table.frames)} frames read from {cache}")
                return replace(table, frames=z["frames"]), rec
    est = load_perception_model(folder, device, torch.float32, f"perceived_by {perception}")
    out = estimated_features(table, est, batch)
    n = len(out)
    if stage_masked:  # as the policy masks them at run time
        out = mask_other_stage(out, table.stage)
    diff = np.abs(out - table.frames).mean(0)
    log(f"perceived_by {folder}: {n} frames' state features estimated from their images "
        f"(mean absolute difference to the exact values {float(diff.mean()):.3f})")
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_name(cache.name + ".tmp.npz")
        np.savez(tmp, frames=out, key=np.array(key))
        tmp.replace(cache)
    return replace(table, frames=out), rec
