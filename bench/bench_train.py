"""Training-throughput benchmark: how much encoding each frame once saves, in one run.

    .venv/bin/python bench/bench_train.py [--data datasets/expert] [--preset cpu] [--steps 6]

``--data`` is a dataset of expert demonstrations; the default, ``datasets/expert`` in the
repository, is what ``ultrahit generate --preset cpu --out datasets/expert`` writes.

Trains a Corrective Gate (stage 1, T = seq_len) for a few optimizer steps on batches drawn the
way ``ultrahit train`` draws them, three ways, and prints samples/s of each and the ratios:

- ``naive``: every window encodes its T frames (B x T encoder passes a step);
- ``batch-once``: each distinct frame of the batch is encoded once and the windows index the
  features (the end-to-end training path, preset ``paper``);
- ``cached``: features of every frame computed once up front with the frozen encoder, the heads
  train on them (preset ``cpu``; the up-front encoding time is included, amortised over the run's
  epochs as ``ultrahit train`` does).

Batches are drawn in contiguous episode order chunks ("contiguous") and shuffled ("shuffled",
what training does): windows of neighbouring steps share T-1 frames, shuffled ones rarely do.
Figures are printed; nothing is asserted.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ultrahit.models import CausalTransformerPolicy  # noqa: E402
from ultrahit.training import FrameTable, get_preset  # noqa: E402
from ultrahit.training.data import unique_frames, windows  # noqa: E402
from ultrahit.training.recipes import encode_all, policy_config  # noqa: E402


def run(table: FrameTable, preset, mode: str, order: str, steps: int, epochs_amortised: int) -> float:
    torch.manual_seed(0)
    cfg = replace(policy_config(preset, "gate", 1, preset.seq_len), encoder_ref=None)
    model = CausalTransformerPolicy(cfg)
    ws = windows(table, "train", 1, preset.seq_len)
    y = torch.from_numpy(table.gate[ws.step])
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    rng = np.random.default_rng(0)
    B = preset.optimiser.batch_size
    t0 = time.perf_counter()
    feats = None
    if mode == "cached":
        feats = encode_all(model.encoder, table, torch.device("cpu"))
        # the up-front pass is paid once per run: charge this benchmark its share of one epoch
        setup = (time.perf_counter() - t0) * (steps * B / len(ws)) / epochs_amortised
        t0 = time.perf_counter() - setup
    model.train()
    for s in range(steps):
        if order == "shuffled":
            b = rng.choice(len(ws), B, replace=False)
        else:
            lo = (s * B) % max(len(ws) - B, 1)
            b = np.arange(lo, lo + B)
        hist = torch.from_numpy(ws.action_history[b])
        if mode == "naive":
            x = table.tensor(ws.window[b].reshape(-1)).reshape(B, preset.seq_len, 1, preset.img_size, preset.img_size)
            logits = model(x, hist)
        elif mode == "batch-once":
            u, inv = unique_frames(ws.window[b])
            logits = model(table.tensor(u), hist, inverse=torch.from_numpy(inv))
        else:
            logits = model(feats[torch.from_numpy(ws.window[b])], hist)
        loss = F.cross_entropy(logits, y[b])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return steps * B / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="datasets/expert",
                    help="dataset of expert demonstrations (default: datasets/expert, made by "
                         "`ultrahit generate --preset cpu --out datasets/expert`)")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--batch", type=int, default=None, help="override the preset's batch size")
    args = ap.parse_args()
    preset = get_preset(args.preset)
    if args.batch:
        preset = get_preset(args.preset, {"optimiser.batch_size": args.batch})
    torch.set_num_threads(preset.threads)
    if not Path(args.data).is_dir():
        sys.exit(f"bench_train: no dataset at {args.data}; make one with "
                 f"`ultrahit generate --preset cpu --out {args.data}` or pass --data")
    table = FrameTable.load(args.data, preset.img_size)
    print(f"dataset {args.data}: {len(table.frames)} frames | preset {preset.name}: {preset.img_size} px, "
          f"T={preset.seq_len}, batch {preset.optimiser.batch_size}, "
          f"encoder {policy_config(preset, 'gate', 1, 5).encoder.kind}")
    for order in ("contiguous", "shuffled"):
        naive = run(table, preset, "naive", order, args.steps, preset.heads.epochs)
        once = run(table, preset, "batch-once", order, args.steps, preset.heads.epochs)
        cached = run(table, preset, "cached", order, args.steps, preset.heads.epochs)
        print(f"{order:>10}: naive {naive:8.1f} samples/s | batch-once {once:8.1f} samples/s "
              f"(x{once / naive:.2f}) | cached features {cached:8.1f} samples/s (x{cached / naive:.1f})")


if __name__ == "__main__":
    main()
