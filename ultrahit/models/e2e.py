"""The E2E single-frame baseline (UltraBot, Jiang et al. 2025; the paper's third row).

A ResNet on one frame predicts 13 classes (the 12 motions + stop) with cross-entropy, plus
UltraBot's d1..d6 distances to the target pose as an auxiliary regression (MSE weighted by
``distance_weight`` = 0.1 and masked by ``supervise_distance``: here, frames whose stored
distances are finite). Unlike UltraBot's single-stage task, this scan has two stages with
different routines, so the 13-way classifier is per stage (one linear layer, the stage picks
its 13 logits), the same conditioning the Stop Model uses.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .encoders import EncoderConfig, ImageEncoder
from .stop import select_stage

E2E_STOP_CLASS = 12  #: class index of "stop" (after the 12 motions)


@dataclass(frozen=True)
class E2EConfig:
    """E2E single-frame baseline.

    Attributes:
        encoder: the image encoder (UltraBot: ResNet-50; here a ResNet kind).
        num_stages: stages served (2).
        num_classes: 12 motions + stop.
        num_distances: d1..d6.
        distance_weight: weight of the masked distance MSE (UltraBot 0.1).
        dropout: dropout on the pooled feature.
        encoder_ref: ``None`` when the encoder's weights are part of this model; otherwise the
            path, relative to this model's folder, of the model whose encoder it uses frozen
            (the run's shared Stop Model encoder), whose weights are then not duplicated.
    """

    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig("resnet18", 224))
    num_stages: int = 2
    num_classes: int = 13
    num_distances: int = 6
    distance_weight: float = 0.1
    dropout: float = 0.1
    encoder_ref: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.encoder, dict):
            object.__setattr__(self, "encoder", EncoderConfig(**self.encoder))
        if self.encoder.kind == "deit_tiny":
            raise ValueError("the E2E baseline is a ResNet; choose a resnet encoder kind")


class E2EModel(nn.Module):
    """Frame ``[B, 1, S, S]`` + stage ``[B]`` -> (logits ``[B, 13]``, distances ``[B, 6]``)."""

    model_type = "e2e_single_frame"

    def __init__(self, config: E2EConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ImageEncoder(config.encoder)
        self.drop = nn.Dropout(config.dropout)
        self.head = nn.Linear(config.encoder.out_dim, config.num_classes * config.num_stages)
        self.dist_head = nn.Linear(config.encoder.out_dim, config.num_distances)

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Pooled features ``[B, F]``."""
        return self.encoder(frames)

    def forward_features(self, features: torch.Tensor, stage: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.drop(features)
        return select_stage(self.head(f), stage, self.config.num_classes), self.dist_head(f)

    def forward(self, frames: torch.Tensor, stage: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """From frames ``[B, 1, S, S]`` or, when 2-D, cached features ``[B, F]``."""
        return self.forward_features(frames if frames.dim() == 2 else self.encode(frames), stage)

    def loss(self, logits: torch.Tensor, pred_distances: torch.Tensor, target: torch.Tensor,
             distances: torch.Tensor, stop_weight: float = 1.0) -> torch.Tensor:
        """UltraBot's loss on this model's outputs: CE + ``distance_weight`` x MSE over the
        finite (supervised) distances. ``stop_weight`` re-weights the stop class in the CE
        (UltraBot's optional class re-weighting; 1: plain CE)."""
        weight = None
        if stop_weight != 1.0:
            weight = torch.ones(logits.shape[-1], device=logits.device, dtype=logits.dtype)
            weight[E2E_STOP_CLASS] = stop_weight
        loss = nn.functional.cross_entropy(logits, target, weight=weight)
        mask = torch.isfinite(distances)
        if mask.any():
            loss = loss + self.config.distance_weight * nn.functional.mse_loss(pred_distances[mask], distances[mask])
        return loss
