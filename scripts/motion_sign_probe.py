"""Does seeing the motion tell the sign of an offset that one frame does not?

Closed loop, the stage-2 estimates of the out-of-plane offset (``s2_dx``) and of the pitch
(``s2_pitch``) have the wrong sign far more often at the poses the policy reaches than on the
expert's frames (``scripts/trace_scan.py``, its ``on_policy_errors.json``). A sonographer who
cannot tell which side of the vessel the image plane is on moves the probe and watches whether
the vessel widens or narrows. This probe asks whether a network can do the same from the data:
it fine-tunes a perception's encoder to the signs of the chosen features from

* ``single``: the current frame alone (the perception's own input), and
* ``pair``: the current frame, the previous frame of the same scan and stage, and the action
  taken between them (one constant input plane per action; the first frame of a stage is its
  own previous frame, under the "no action" plane),

the same epochs from the same weights (the new input channels start at zero, so ``pair``
starts as ``single``), and scores both on the rollout frames (``operator: policy-rollout``) of
held-out anatomies of a DAgger aggregate: the poses a policy reaches, on anatomies neither
probe trained on. Only frames where the true value is beyond the rule's tolerance count (the
sign matters there). ``OUT/motion_sign_probe.json`` holds the wrong-sign shares per epoch and
``OUT/motion_sign_probe.png`` plots them.

Usage:
    python scripts/motion_sign_probe.py DAGGER_DATA --perception P --out OUT [--epochs 2]
        [--features s2_dx,s2_pitch] [--threads 1]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ultrahit.core.actions import ACTIONS
from ultrahit.data.schema import EXPERT_STATE_FEATURES
from ultrahit.models import load_pretrained
from ultrahit.training.data import FrameTable
from ultrahit.training.perceived import perception_folder
from ultrahit.training.pretrain import SIGN_BEYOND, SIGNED

MODES = ("single", "pair")
NO_ACTION = len(ACTIONS)  #: the plane of a stage's first frame, which no action led to
ROLLOUT = "policy-rollout"


def previous_frames(episode: np.ndarray, stage: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of each frame's previous frame in the same episode and stage, itself for the first;
    the action executed between them, :data:`NO_ACTION` for the first)."""
    idx = np.arange(len(episode))
    before = np.maximum(idx - 1, 0)
    same = (idx > 0) & (episode[before] == episode) & (stage[before] == stage)
    between = np.where(same, action[before], NO_ACTION)
    # A recorded stop (or any code outside the motions) moved nothing: the "no action" plane.
    between = np.where((between >= 0) & (between < NO_ACTION), between, NO_ACTION)
    return np.where(same, before, idx), between.astype(np.int64)


def held_out(subject: np.ndarray, rollout: np.ndarray) -> np.ndarray:
    """Per frame: whether its anatomy is held out, half of the anatomies with rollout frames
    (by a CRC of the id, so the split does not depend on the order or on Python's hash seed)."""
    rolled = set(subject[rollout].tolist())
    return np.array([s in rolled and zlib.crc32(s.encode()) % 2 == 0 for s in subject.tolist()])


class SignProbe(nn.Module):
    """A perception's encoder with a fresh head: one sign logit per feature."""

    def __init__(self, encoder: nn.Module, mode: str, n_out: int) -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.mode = mode
        if mode == "pair":
            # The previous frame and the action planes enter the first convolution with zero
            # weights: the probe starts as the single-frame encoder and learns what they add.
            old = encoder.conv1
            conv = nn.Conv2d(2 + NO_ACTION + 1, old.out_channels, old.kernel_size, old.stride, old.padding,
                             bias=False)
            with torch.no_grad():
                conv.weight.zero_()
                conv.weight[:, :1] = old.weight
            encoder.conv1 = conv
        self.encoder = encoder
        self.head = nn.Linear(encoder.num_features, n_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(x))


def inputs(frames: np.ndarray, idx: np.ndarray, prev: np.ndarray, action: np.ndarray, mode: str) -> torch.Tensor:
    """The probe's input for frames ``idx``: centred as the encoders centre them."""
    x = (torch.from_numpy(frames[idx]).float().div_(255.0)[:, None] - 0.5) / 0.25
    if mode == "single":
        return x
    xp = (torch.from_numpy(frames[prev[idx]]).float().div_(255.0)[:, None] - 0.5) / 0.25
    planes = torch.zeros(len(idx), NO_ACTION + 1, *x.shape[-2:])
    planes[torch.arange(len(idx)), torch.from_numpy(action[idx])] = 1.0
    return torch.cat([x, xp, planes], 1)


def run_probe(frames: np.ndarray, target: np.ndarray, prev: np.ndarray, action: np.ndarray, train: np.ndarray,
              test: np.ndarray, encoder: nn.Module, mode: str, epochs: int, seed: int = 0,
              log=print) -> list[dict[str, float]]:
    """Fine-tune a :class:`SignProbe` on the frames ``train`` to the signs of ``target`` ``[N, K]``
    (where ``|target| > SIGN_BEYOND``); per epoch, the wrong-sign share of each feature on ``test``."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = SignProbe(encoder, mode, target.shape[1])
    opt = torch.optim.Adam(model.parameters(), 3e-4, weight_decay=1e-4)
    big = np.abs(target) > SIGN_BEYOND
    out, t0 = [], time.time()
    for epoch in range(epochs):
        model.train()
        order = rng.permutation(train)
        for b in range(0, len(order), 64):
            ix = order[b:b + 64]
            y = torch.from_numpy((target[ix] > 0).astype(np.float32))
            m = torch.from_numpy(big[ix].astype(np.float32))
            loss = (F.binary_cross_entropy_with_logits(model(inputs(frames, ix, prev, action, mode)), y,
                                                       reduction="none") * m).sum() / m.sum().clamp_min(1.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            chunks = [model(inputs(frames, test[b:b + 512], prev, action, mode)).numpy()
                      for b in range(0, len(test), 512)]
        logits = np.concatenate(chunks) if chunks else np.zeros((0, target.shape[1]), np.float32)
        wrong = {}
        for k in range(target.shape[1]):
            sel = big[test, k]
            wrong[k] = float(np.mean((logits[sel, k] > 0) != (target[test][sel, k] > 0))) if sel.any() else float("nan")
        out.append(wrong)
        log(f"{mode} epoch {epoch + 1}/{epochs}: wrong sign " + ", ".join(f"{v:.3f}" for v in wrong.values())
            + f" ({time.time() - t0:.0f} s)")
    return out


def plot(res: dict[str, Any], path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    feats = res["features"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    w = 0.8 / len(MODES)
    for i, mode in enumerate(MODES):
        last = res["modes"][mode][-1]
        ax.bar(np.arange(len(feats)) + i * w, [last[f] for f in feats], w, label=mode)
    ax.set_xticks(np.arange(len(feats)) + w * (len(MODES) - 1) / 2, feats)
    ax.set_ylabel("wrong sign (held-out rollout frames)")
    ax.set_title(f"{res['test_frames']} frames of {res['held_out_anatomies']} held-out anatomies", fontsize=9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", help="a DAgger aggregate (`ultrahit dagger --out`/data): demonstrations and rollouts")
    ap.add_argument("--perception", required=True, help="the pretrain folder (or pretrained_model) to start from")
    ap.add_argument("--out", required=True)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--features", default="s2_dx,s2_pitch", help=f"signed features, of {', '.join(SIGNED)}")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    feats = [f.strip() for f in a.features.split(",") if f.strip()]
    bad = [f for f in feats if f not in SIGNED]
    if bad or not feats:
        ap.error(f"--features: {', '.join(bad) or 'none given'} not signed features; allowed: {', '.join(SIGNED)}")
    if a.epochs < 1:
        ap.error("--epochs must be >= 1")
    try:
        folder = perception_folder(a.perception, "--perception")
    except ValueError as e:
        ap.error(str(e))
    torch.set_num_threads(a.threads)
    src = load_pretrained(folder)
    size = src.config.encoder.img_size
    state = FrameTable.load(a.data, size, inputs="expert_state")
    images = FrameTable.load(a.data, size)
    episode = state.reader.column("episode_index").astype(np.int64)
    rollout_eps = {int(r["episode_index"]) for r in state.reader.all_episode_rows if r.get("operator") == ROLLOUT}
    rollout = np.isin(episode, sorted(rollout_eps))
    if not rollout.any():
        ap.error(f"{a.data} has no rollout episodes (operator {ROLLOUT!r}): give a DAgger aggregate")
    prev, action = previous_frames(episode, state.stage, state.action)
    held = held_out(state.subject.astype(str), rollout)
    cols = [EXPERT_STATE_FEATURES.index(f) for f in feats]
    stages = {int(f[1]) for f in feats}
    target = state.frames[:, cols]
    use = np.isin(state.stage, sorted(stages)) & (np.abs(target) > SIGN_BEYOND).any(1)
    train = np.flatnonzero(use & ~held & (state.split == "train"))
    test = np.flatnonzero(use & held & rollout)
    print(f"{len(train)} train frames, {len(test)} held-out rollout frames of {len(set(state.subject[held]))} "
          f"anatomies", flush=True)
    res: dict[str, Any] = {"data": str(a.data), "perception": str(folder), "features": feats, "epochs": a.epochs,
                           "train_frames": int(len(train)), "test_frames": int(len(test)),
                           "held_out_anatomies": len(set(state.subject[held].tolist())), "modes": {}}
    for mode in MODES:
        enc = load_pretrained(folder).encoder.net  # fresh weights for each mode
        per_epoch = run_probe(images.frames, target, prev, action, train, test, enc, mode, a.epochs)
        res["modes"][mode] = [{f: w[k] for k, f in enumerate(feats)} for w in per_epoch]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "motion_sign_probe.json").write_text(json.dumps(res, indent=1))
    plot(res, out / "motion_sign_probe.png")
    print("| mode | " + " | ".join(f"{f} wrong sign" for f in feats) + " |")
    print("|---|" + "---|" * len(feats))
    for mode in MODES:
        print(f"| {mode} | " + " | ".join(f"{res['modes'][mode][-1][f]:.3f}" for f in feats) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
