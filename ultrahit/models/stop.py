"""The Stop Model: an ImageNet-style ResNet and a linear layer on one frame.

One model serves both stages, conditioned on the stage: the linear layer has two logits per
stage and the stage (always known at run time) picks its pair. Why one model and not one per
stage: stop positives are scarce (one frame per stage per episode), and the two stages look
at the same neck, so a shared encoder sees twice the data; only the decision boundary (the
last linear layer) is per stage.

The pooled encoder feature is also the encoder of the paper's feature-cosine-similarity metric
(:meth:`StopModel.encode`), and in the ``cpu`` recipe the run's shared, frozen encoder for the
gate and corrector. ``aux_dims`` adds a training-only linear head for privileged targets
(view scores, distances, stage, gate) used to pre-train the encoder; it is never used at run time.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .encoders import EncoderConfig, ImageEncoder


@dataclass(frozen=True)
class StopConfig:
    """Stop Model.

    Attributes:
        encoder: the image encoder (a ResNet kind).
        num_stages: stages served (2).
        aux_dims: width of the training-only privileged-label head (0: none).
        dropout: dropout on the pooled feature before the linear layers.
    """

    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig("resnet18", 224))
    num_stages: int = 2
    aux_dims: int = 0
    dropout: float = 0.1

    def __post_init__(self) -> None:
        if isinstance(self.encoder, dict):
            object.__setattr__(self, "encoder", EncoderConfig(**self.encoder))
        if self.encoder.kind == "deit_tiny":
            raise ValueError("the Stop Model is a ResNet; choose a resnet encoder kind")
        if self.num_stages < 1 or self.aux_dims < 0:
            raise ValueError("num_stages must be >= 1 and aux_dims >= 0")


def select_stage(logits: torch.Tensor, stage: torch.Tensor, per_stage: int) -> torch.Tensor:
    """Pick each row's ``per_stage`` logits of its stage (1-based) from ``[B, S * per_stage]``."""
    B = logits.shape[0]
    s = (stage.long().reshape(B) - 1).clamp(0, logits.shape[1] // per_stage - 1)
    return logits.reshape(B, -1, per_stage)[torch.arange(B, device=logits.device), s]


class StopModel(nn.Module):
    """Frame ``[B, 1, S, S]`` + stage ``[B]`` -> stop logits ``[B, 2]`` (1 = stage complete)."""

    model_type = "stop_model"

    def __init__(self, config: StopConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ImageEncoder(config.encoder)
        self.drop = nn.Dropout(config.dropout)
        self.head = nn.Linear(config.encoder.out_dim, 2 * config.num_stages)
        self.aux_head = nn.Linear(config.encoder.out_dim, config.aux_dims) if config.aux_dims else None

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Pooled features ``[B, F]`` (also the cosine-similarity metric's embedding)."""
        return self.encoder(frames)

    def forward_features(self, features: torch.Tensor, stage: torch.Tensor) -> torch.Tensor:
        """Stop logits ``[B, 2]`` from cached features."""
        return select_stage(self.head(self.drop(features)), stage, 2)

    def forward(self, frames: torch.Tensor, stage: torch.Tensor,
                with_aux: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Stop logits from frames ``[B, 1, S, S]`` or, when 2-D, cached features ``[B, F]``;
        with ``with_aux`` also the privileged-label predictions (one forward, for DDP)."""
        f = frames if frames.dim() == 2 else self.encode(frames)
        logits = self.forward_features(f, stage)
        return (logits, self.aux(f)) if with_aux else logits

    def aux(self, features: torch.Tensor) -> torch.Tensor:
        """Privileged-label predictions ``[B, aux_dims]`` (training only)."""
        if self.aux_head is None:
            raise ValueError("this Stop Model has no auxiliary head (aux_dims = 0)")
        return self.aux_head(self.drop(features))
