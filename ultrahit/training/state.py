"""Training state for ``--resume``: weights, optimizer, scheduler and epoch, written atomically.

Layout (per model): ``training_state/epoch-NNNN/{model.safetensors, optimizer_state.safetensors,
training_step.json}`` and ``training_state/latest.json`` naming the newest complete one.
``latest.json`` is replaced atomically only after the epoch folder is complete, so a process
killed at any instant leaves the previous state readable; older epoch folders are then removed.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from safetensors.torch import save as save_bytes

from ..core.atomic import atomic_write_bytes, atomic_write_json


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, v in list(tensors.items()) + list(meta["scalars"].items()):
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    return {"state": state, "param_groups": meta["param_groups"]}


def save_state(folder: Path, model: torch.nn.Module, opt: torch.optim.Optimizer,
               sched: torch.optim.lr_scheduler.LRScheduler, info: dict[str, Any]) -> Path:
    """Save the state after a finished epoch (``info['epoch']``) and point ``latest.json`` at it."""
    folder = Path(folder)
    ep = folder / f"epoch-{int(info['epoch']):04d}"
    ep.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write_bytes(ep / "model.safetensors", save_bytes(state))
    tensors, meta = _flatten_optimizer(opt)
    atomic_write_bytes(ep / "optimizer_state.safetensors", save_bytes(tensors) if tensors else save_bytes({}))
    atomic_write_json(ep / "training_step.json", {**info, "optimizer": meta, "scheduler": sched.state_dict()})
    atomic_write_json(folder / "latest.json", {"epoch_dir": ep.name})
    for old in folder.glob("epoch-*"):
        if old != ep and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
    return ep


def load_state(folder: Path, model: torch.nn.Module, opt: torch.optim.Optimizer,
               sched: torch.optim.lr_scheduler.LRScheduler) -> dict[str, Any] | None:
    """Restore the newest saved state into the objects; returns its info, or None if none saved."""
    latest = Path(folder) / "latest.json"
    if not latest.is_file():
        return None
    ep = Path(folder) / json.loads(latest.read_text())["epoch_dir"]
    info = json.loads((ep / "training_step.json").read_text())
    model.load_state_dict(load_file(str(ep / "model.safetensors")))
    opt.load_state_dict(_unflatten_optimizer(load_file(str(ep / "optimizer_state.safetensors")), info.pop("optimizer")))
    sched.load_state_dict(info.pop("scheduler"))
    return info
