"""Training passes of a ``cpu``-preset gate on one core with float32 subnormal weights, with and
without flushing them to zero (what :func:`ultrahit.training.loop.fit` now does).

Adam's weight decay shrinks weights that get no gradient (unused action-embedding rows, pad
positions) until they are subnormal, and a CPU computes on subnormals with microcode. A gate
trained from scratch on the 87,204-frame DAgger aggregate held 250,765 of them after 4 epochs,
and its training fell from 606 to 150 samples/s. This benchmark rebuilds that state without a
trained run: a ``fraction`` of each weight matrix is set to subnormal values, then the same
batches (forward and backward, no optimiser step, so the weights stay as they are) are timed
with ``torch.set_flush_denormal`` off and on, in one process. It prints a table with the ratio.
The ratio depends on how many weights are subnormal and where they sit: spread evenly (8 %,
this benchmark's default) it is far larger than the 4.0x measured on the real gate, whose
subnormals sat in a few matrices.

    .venv/bin/python bench/bench_subnormal.py [--fraction 0.08] [--steps 20]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from ultrahit.models import CausalTransformerPolicy  # noqa: E402
from ultrahit.training.presets import get_preset  # noqa: E402
from ultrahit.training.recipes import policy_config  # noqa: E402


def make_model(fraction: float, seed: int = 0) -> CausalTransformerPolicy:
    """The cpu preset's stage-1 gate (T = 5) with ``fraction`` of every weight subnormal."""
    torch.manual_seed(seed)
    model = CausalTransformerPolicy(policy_config(get_preset("cpu"), "gate", 1, 5))
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad and p.dim() >= 2:
                mask = torch.rand_like(p) < fraction
                p[mask] = 1e-39 * torch.sign(torch.randn_like(p[mask]))
    return model


def steps_per_s(model: CausalTransformerPolicy, flush: bool, steps: int, batch: int = 64) -> float:
    """Samples per second of ``steps`` forward + backward passes on fixed random feature windows
    (no optimiser step: it would move the subnormal weights away from where training keeps them)."""
    torch.set_flush_denormal(flush)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(batch, 5, model.config.encoder.out_dim, generator=g)
    acts = torch.randint(0, 13, (batch, 4), generator=g)
    for i in range(steps + 2):
        if i == 2:
            t0 = time.perf_counter()
        loss = model.forward_features(feats, acts).logsumexp(-1).mean()
        model.zero_grad(set_to_none=True)
        loss.backward()
    return steps * batch / (time.perf_counter() - t0)


def count_subnormal(model: torch.nn.Module) -> int:
    return sum(int(((p.abs() < torch.finfo(torch.float32).tiny) & (p != 0)).sum()) for p in model.parameters())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fraction", type=float, default=0.08,
                    help="share of each weight matrix made subnormal (0.08: about the measured gate's)")
    ap.add_argument("--steps", type=int, default=20)
    a = ap.parse_args()
    if not 0.0 <= a.fraction <= 1.0:
        raise SystemExit(f"--fraction must be in [0, 1], got {a.fraction}")
    torch.set_num_threads(1)
    rows = []
    for flush in (False, True):
        model = make_model(a.fraction)  # the same weights for both, rebuilt: Adam changes them
        n = count_subnormal(model)
        rows.append((flush, n, steps_per_s(model, flush, a.steps)))
    torch.set_flush_denormal(False)
    print(f"cpu-preset gate (T = 5), batch 64, forward + backward, 1 CPU thread, {a.steps} steps; "
          f"{a.fraction:.0%} of each weight subnormal")
    print(f"{'subnormals':>12} {'flushed':>8} {'samples/s':>10}")
    for flush, n, sps in rows:
        print(f"{n:>12,} {str(flush):>8} {sps:>10.0f}")
    print(f"ratio flushed / not flushed: {rows[1][2] / rows[0][2]:.1f}x")


if __name__ == "__main__":
    main()
