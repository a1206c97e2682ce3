"""Encoder cost benchmark: training and inference frames/s of the image encoders at small sizes.

    .venv/bin/python bench/bench_encoders.py [--kinds resnet_small,resnet_cifar] [--sizes 48,64]
                                             [--batch 64] [--seconds 4] [--threads 1]

For every encoder kind and input side, times optimizer steps of the encoder plus a linear
22-output head (smooth-L1 on random targets: what ``ultrahit pretrain`` does per batch, without
the data loading and augmentation) and forward passes in eval mode (what caching features and a
runtime decision cost), on random frames. Prints a table with each kind's ratio to the first kind
at the same size, the final feature map's side and the parameter count. One thread by default:
the shared 2-core machine trains with one (``TrainPreset.threads``). Nothing is asserted.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ultrahit.models.encoders import EncoderConfig, ImageEncoder  # noqa: E402


def _rate(fn, batch: int, seconds: float) -> float:
    """Frames/s of ``fn()`` (one batch) over at least ``seconds``, after two warm-up calls."""
    fn()
    fn()
    n, t0 = 0, time.perf_counter()
    while n < 3 or time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n * batch / (time.perf_counter() - t0)


def measure(kind: str, size: int, batch: int, seconds: float) -> dict[str, float]:
    """Train and inference frames/s, final map side and parameters of one encoder at one size."""
    torch.manual_seed(0)
    enc = ImageEncoder(EncoderConfig(kind, size))
    head = torch.nn.Linear(enc.out_dim, 22)
    opt = torch.optim.Adam(list(enc.parameters()) + list(head.parameters()), lr=1e-3)
    x, y = torch.rand(batch, 1, size, size), torch.randn(batch, 22)

    def train_step() -> None:
        loss = F.smooth_l1_loss(head(enc(x)), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    enc.train()
    train = _rate(train_step, batch, seconds)
    enc.eval()
    xi = torch.rand(256, 1, size, size)
    with torch.no_grad():
        infer = _rate(lambda: enc(xi), 256, seconds)
        fmap = enc.net.forward_features(xi[:1]).shape[-1]
    return {"train": train, "infer": infer, "map": fmap, "params": sum(p.numel() for p in enc.parameters())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", default="resnet_small,resnet_cifar", help="encoder kinds; the first is the reference")
    ap.add_argument("--sizes", default="48,64", help="input sides in pixels")
    ap.add_argument("--batch", type=int, default=64, help="training batch (the cpu preset's 64)")
    ap.add_argument("--seconds", type=float, default=4.0, help="timed seconds per measurement")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as training does (ultrahit.training.loop)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    sizes = [int(s) for s in args.sizes.split(",")]
    print(f"{args.threads} thread(s), batch {args.batch}, torch {torch.__version__}")
    print("| kind | px | final map | params | train frames/s | x ref | inference frames/s | x ref |")
    print("|---|---|---|---|---|---|---|---|")
    for size in sizes:
        ref = None
        for kind in kinds:
            r = measure(kind, size, args.batch, args.seconds)
            ref = ref or r
            print(f"| {kind} | {size} | {r['map']}x{r['map']} | {r['params'] / 1e6:.2f} M | {r['train']:.0f} | "
                  f"{r['train'] / ref['train']:.2f} | {r['infer']:.0f} | {r['infer'] / ref['infer']:.2f} |",
                  flush=True)


if __name__ == "__main__":
    main()
