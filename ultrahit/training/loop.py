"""One training loop for every model: Adam + cosine, AMP on CUDA, DDP under torchrun, tqdm,
per-epoch validation, ``metrics.jsonl``, best checkpoint by a validation metric, ``--resume``.

Determinism across a resume: epoch ``e`` draws its batch order and dropout from seeds derived
from ``(seed, e)``, and the state is saved after every epoch, so a run killed mid-epoch and
resumed reproduces the uninterrupted run from the last finished epoch on.
"""
from __future__ import annotations

import json
import math
import os
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ..models.io import CheckpointError, config_to_dict, read_config, save_pretrained
from ..policies.learned.run import pick_device as resolve_device
from .state import load_state, save_state

StepFn = Callable[[nn.Module, np.ndarray], tuple[torch.Tensor, int, int]]
ValFn = Callable[[nn.Module], dict[str, float]]


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def dist_info() -> tuple[int, int]:
    """(rank, world size) under torchrun, else (0, 1)."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def pick_device(name: str = "auto") -> torch.device:
    """``auto``: CUDA (this rank's GPU under torchrun) when present, else CPU."""
    dev = resolve_device(name)  # the policies' check: an unknown or absent device is a ValueError
    if dev.type == "cuda" and dev.index is None:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return dev


@dataclass
class FitSpec:
    """What to train and how (the paper's recipe by default).

    Attributes:
        name: model name in logs (e.g. ``gate_s1_T5``).
        out: the model's folder in the run (``pretrained_model/``, ``training_state/``,
            ``metrics.jsonl`` go there).
        n_train: training samples per epoch (indices 0..n_train-1 are passed to the step).
        epochs / batch_size / lr / weight_decay / min_lr: Adam + cosine to ``min_lr``,
            stepped per epoch (paper: 10 / 256 / 1e-4 / 1e-3; release: 1e-6).
        select: validation metric (higher is better) that picks the saved model.
        sample_weights: per-sample weights for sampling with replacement (``None``: a
            shuffled pass over every sample).
        epoch_size: samples drawn per epoch (``None``: ``n_train``); fewer than ``n_train``
            without weights: the first of a fresh permutation each epoch.
        train_config: saved as ``train_config.json`` beside the weights.
    """

    name: str
    out: Path
    n_train: int
    epochs: int = 10
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-3
    min_lr: float = 1e-6
    seed: int = 0
    select: str = "accuracy"
    sample_weights: np.ndarray | None = None
    epoch_size: int | None = None
    train_config: dict[str, Any] = field(default_factory=dict)


def _check_resume_config(folder: Path, model: nn.Module) -> None:
    cfg_path = folder / "pretrained_model" / "config.json"
    if not cfg_path.is_file():
        return
    kind, cfg = read_config(folder / "pretrained_model")
    want = config_to_dict(model)
    if kind != want["type"]:
        raise CheckpointError(f"{folder} holds a {kind} checkpoint, not a {want['type']}: use another --out")
    if config_to_dict(type(model)(cfg)) != want:
        raise CheckpointError(f"{folder} was trained with another {kind} configuration; "
                              f"resume with the same preset or use another --out")


def fit(model: nn.Module, spec: FitSpec, step: StepFn, validate: ValFn, device: torch.device,
        resume: bool = False, on_step: Callable[[int, int], None] | None = None,
        log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train ``model`` and return ``{"best": val metrics of the saved model, ...}``.

    ``step(net, batch_indices)`` returns (loss, correct, count) for one batch; ``validate(model)``
    returns metrics on the validation split (it includes ``spec.select``). ``on_step(epoch,
    step)`` is called after every optimizer step (tests use it to kill a run mid-epoch).
    """
    rank, world = dist_info()
    # Adam's weight decay shrinks weights that get no gradient (unused action-embedding rows,
    # pad positions) into float32 subnormals, which the CPU computes with microcode, several
    # times slower (bench/bench_subnormal.py; docs/experiments/training-performance.md). Their
    # values (< 1.2e-38) never matter.
    torch.set_flush_denormal(True)
    out = Path(spec.out)
    out.mkdir(parents=True, exist_ok=True)
    has_state = (out / "training_state" / "latest.json").exists()
    if not resume and has_state:
        raise CheckpointError(f"{out} already holds a training run; pass --resume to continue it or use another --out")
    if not has_state and (out / "pretrained_model" / "model.safetensors").exists():
        # A shipped or DAgger model keeps its weights but not its training state: training
        # here would replace a finished model that nothing could bring back.
        raise CheckpointError(f"{out} already holds a trained model (pretrained_model/) and no training state to "
                              f"resume; training would replace it: use another --out (or delete {out} yourself)")
    _check_resume_config(out, model)
    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=spec.lr, weight_decay=spec.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(spec.epochs, 1), eta_min=spec.min_lr)
    info = load_state(out / "training_state", model, opt, sched) if resume else None
    start = int(info["epoch"]) + 1 if info else 0
    best: dict[str, Any] = info["best"] if info else {}
    if info:
        log(f"[{spec.name}] resumed after epoch {start} (best {spec.select} {best.get(spec.select, float('nan')):.3f})")
    net: nn.Module = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    amp = device.type == "cuda"
    metrics_path = out / "metrics.jsonl"
    for epoch in range(start, spec.epochs):
        rng = np.random.default_rng([spec.seed, epoch])
        torch.manual_seed(spec.seed * 1000 + epoch)
        size = spec.epoch_size or spec.n_train
        if spec.sample_weights is not None:
            p = spec.sample_weights / spec.sample_weights.sum()
            order = rng.choice(spec.n_train, size=size, replace=True, p=p)
        elif size <= spec.n_train:
            order = rng.permutation(spec.n_train)[:size]
        else:
            order = rng.choice(spec.n_train, size=size, replace=True)
        order = order[rank::world]
        n_batches = max(1, math.ceil(len(order) / spec.batch_size))
        model.train()
        t0, seen, loss_sum, correct, count = time.time(), 0, 0.0, 0, 0
        bar = tqdm(range(n_batches), desc=f"{spec.name} ep {epoch + 1}/{spec.epochs}", leave=False,
                   disable=rank != 0, mininterval=2.0)
        for b in bar:
            idx = order[b * spec.batch_size:(b + 1) * spec.batch_size]
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
                loss, c, n = step(net, idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            seen += len(idx)
            loss_sum += float(loss.detach()) * len(idx)
            correct, count = correct + c, count + n
            bar.set_postfix(loss=f"{loss_sum / seen:.3f}", acc=f"{correct / max(count, 1):.3f}")
            if on_step is not None:
                on_step(epoch, b)
        train_s = time.time() - t0
        sched.step()
        if rank != 0:
            continue
        model.eval()
        with torch.no_grad():
            val = validate(model)
        row = {"model": spec.name, "epoch": epoch + 1, "train_loss": loss_sum / max(seen, 1),
               "train_acc": correct / max(count, 1), "lr": opt.param_groups[0]["lr"],
               "train_s": round(train_s, 2), "samples_per_s": round(seen * world / max(train_s, 1e-9), 1),
               "peak_rss_mb": round(peak_rss_mb(), 1), **{f"val_{k}": v for k, v in val.items()}}
        with open(metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        improved = not best or val[spec.select] > best[spec.select]
        if improved:
            best = {**val, "epoch": epoch + 1}
            save_pretrained(model, out / "pretrained_model",
                            {**spec.train_config, "epoch": epoch + 1, "selected_by": f"val {spec.select}"})
        save_state(out / "training_state", model, opt, sched, {"epoch": epoch, "best": best})
        log(f"[{spec.name}] epoch {epoch + 1}/{spec.epochs} loss {row['train_loss']:.4f} acc {row['train_acc']:.3f} "
            f"val {spec.select} {val[spec.select]:.3f}{' *' if improved else ''} "
            f"| {row['samples_per_s']:.0f} samples/s | peak RSS {row['peak_rss_mb']:.0f} MiB")
    return {"best": best, "epochs": spec.epochs}
