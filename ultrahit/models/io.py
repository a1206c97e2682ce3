"""Checkpoints in the layout LeRobot users know: ``pretrained_model/{config.json,
model.safetensors, train_config.json}``.

``config.json`` holds ``{"type": <model type>, ...config fields}``; the weights are safetensors
(never pickles). A gate or corrector that uses the run's shared encoder frozen stores only its
own weights and names the encoder's model folder in ``encoder_ref``; loading resolves it.
Every write is atomic (temp file + rename), so a kill never leaves an unreadable file.
A shipped copy may store large weight matrices as int8 with one fp32 scale per output row
(``<name>`` + ``<name>.int8_scale``, written by ``scripts/ship_model.py --int8``); loading
dequantizes them, so the model in memory is the same fp32 module either way.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from safetensors.torch import save as save_bytes
from torch import nn

from ..core.atomic import atomic_write_bytes, atomic_write_json
from .e2e import E2EConfig, E2EModel
from .pretrain import MultiTaskConfig, MultiTaskEncoder
from .stop import StopConfig, StopModel
from .transformer import CausalTransformerPolicy, PolicyConfig

MODEL_TYPES: dict[str, tuple[type, type]] = {
    CausalTransformerPolicy.model_type: (PolicyConfig, CausalTransformerPolicy),
    StopModel.model_type: (StopConfig, StopModel),
    E2EModel.model_type: (E2EConfig, E2EModel),
    MultiTaskEncoder.model_type: (MultiTaskConfig, MultiTaskEncoder),
}
CONFIG_NAME, WEIGHTS_NAME, TRAIN_CONFIG_NAME = "config.json", "model.safetensors", "train_config.json"


INT8_SCALE = ".int8_scale"  # key suffix of the per-row scale of an int8-stored weight


def quantize_int8(state: dict[str, torch.Tensor], min_numel: int = 4096) -> dict[str, torch.Tensor]:
    """Symmetric per-output-row int8 of the float matrices with at least ``min_numel`` entries
    (the linear and embedding weights); the rest (biases, norms, small convolutions) stay as they are."""
    out: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        if v.is_floating_point() and v.dim() >= 2 and v.numel() >= min_numel:
            rows = v.float().reshape(v.shape[0], -1)
            scale = (rows.abs().amax(1, keepdim=True) / 127.0).clamp_min(1e-12)
            out[k] = torch.round(rows / scale).clamp(-127, 127).to(torch.int8).reshape(v.shape)
            out[k + INT8_SCALE] = scale.reshape((v.shape[0],) + (1,) * (v.dim() - 1))
        else:
            out[k] = v
    return out


def dequantize(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Undo :func:`quantize_int8` (a state without int8 weights comes back unchanged)."""
    out = {k: v for k, v in state.items() if not k.endswith(INT8_SCALE)}
    for k in out:
        scale = state.get(k + INT8_SCALE)
        if scale is not None:
            out[k] = out[k].float() * scale.float()
    return out


class CheckpointError(ValueError):
    """A checkpoint folder is missing, unreadable, or of another model type or configuration."""


def config_to_dict(model: nn.Module) -> dict[str, Any]:
    """``config.json`` content of a model."""
    return {"type": model.model_type, **dataclasses.asdict(model.config)}


def config_from_dict(d: dict[str, Any]) -> tuple[str, Any]:
    """(model type, config dataclass) from a ``config.json`` dict."""
    d = dict(d)
    kind = d.pop("type", None)
    if kind not in MODEL_TYPES:
        raise CheckpointError(f"unknown model type {kind!r}; known: {', '.join(MODEL_TYPES)}")
    cfg_cls = MODEL_TYPES[kind][0]
    names = {f.name for f in dataclasses.fields(cfg_cls)}
    if set(d) - names:
        raise CheckpointError(f"config of {kind} has unknown fields {sorted(set(d) - names)}")
    return kind, cfg_cls(**d)


def _own_state(model: nn.Module) -> dict[str, torch.Tensor]:
    state = model.state_dict()
    if getattr(model.config, "encoder_ref", None):
        state = {k: v for k, v in state.items() if not k.startswith("encoder.")}
    return {k: v.detach().cpu().contiguous() for k, v in state.items()}


def save_pretrained(model: nn.Module, folder: Path, train_config: dict[str, Any] | None = None) -> Path:
    """Write ``folder/{config.json, model.safetensors, train_config.json}`` atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(folder / WEIGHTS_NAME, save_bytes(_own_state(model)))
    atomic_write_json(folder / TRAIN_CONFIG_NAME, train_config or {})
    atomic_write_json(folder / CONFIG_NAME, config_to_dict(model))  # last: marks the folder complete
    return folder


def read_config(folder: Path) -> tuple[str, Any]:
    """(model type, config) of a ``pretrained_model`` folder, with a clear error if absent."""
    path = Path(folder) / CONFIG_NAME
    if not path.is_file():
        raise CheckpointError(f"{folder} is not a model folder: {CONFIG_NAME} is missing")
    try:
        return config_from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError) as e:
        raise CheckpointError(f"{path} is not a valid model config: {e}") from None


def load_pretrained(folder: Path, expected_type: str | None = None, expected_config: Any = None,
                    map_location: str | torch.device = "cpu") -> nn.Module:
    """The model saved in ``folder`` (eval mode); errors name a type or config mismatch."""
    folder = Path(folder)
    kind, cfg = read_config(folder)
    if expected_type is not None and kind != expected_type:
        raise CheckpointError(f"{folder} holds a {kind}, not a {expected_type}")
    if expected_config is not None and cfg != expected_config:
        diff = [f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(expected_config, f.name)]
        raise CheckpointError(f"{folder} was trained with another configuration (differs in: {', '.join(diff)})")
    model = MODEL_TYPES[kind][1](cfg)
    try:
        state = dequantize(load_file(str(folder / WEIGHTS_NAME), device=str(map_location)))
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"{folder / WEIGHTS_NAME} is missing or unreadable: {e}") from None
    ref = getattr(cfg, "encoder_ref", None)
    if ref:
        enc = load_pretrained((folder / ref).resolve(), map_location=map_location)
        if enc.encoder.config != cfg.encoder:
            raise CheckpointError(f"{folder}: the shared encoder at {ref} has config {enc.encoder.config}, "
                                  f"this model expects {cfg.encoder}")
        state.update({f"encoder.{k}": v for k, v in enc.encoder.state_dict().items()})
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{folder}: weights do not match the config (missing {missing[:3]}, "
                              f"unexpected {unexpected[:3]})")
    return model.eval()


def weights_fingerprint(folder: Path) -> str:
    """Short digest of a model folder's weights: which exact model a run was composed from or
    an ensemble's members are fed by."""
    h = hashlib.sha256()
    with open(Path(folder) / WEIGHTS_NAME, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]
