"""An image encoder with a multi-task head: what ``ultrahit pretrain`` trains on privileged targets.

The head predicts, from one frame, quantities the simulator knows exactly and a real robot never
sees: the privileged expert's state features, the view scores, the success test, the stage
(``ultrahit.training.pretrain`` says which and how they are scaled). Only the encoder matters
afterwards: a Stop Model starts from it (``StopRecipe.init_encoder``), and through the Stop
Model it becomes the run's shared, frozen encoder of the gates and correctors. The head is for
training and for reading how well the features carry each target.

``target_names`` names every output column, so a ``config.json`` says what the head predicts.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .encoders import NON_TRAINABLE_KINDS, EncoderConfig, ImageEncoder


@dataclass(frozen=True)
class MultiTaskConfig:
    """Encoder + multi-task head.

    Attributes:
        encoder: the image encoder.
        target_names: one name per output column (``group:name``, e.g. ``state:s1_lateral``).
        hidden: width of the head's hidden layer; 0: one linear layer, so the encoder's features
            must carry every target linearly, as the Stop Model's linear layer and the
            transformers' input projection read them.
        dropout: on the pooled feature before the head.
    """

    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig("resnet_cifar", 48))
    target_names: tuple[str, ...] = ()
    hidden: int = 0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.encoder, dict):
            object.__setattr__(self, "encoder", EncoderConfig(**self.encoder))
        object.__setattr__(self, "target_names", tuple(self.target_names))
        if self.encoder.kind in NON_TRAINABLE_KINDS:
            raise ValueError(f"encoder pre-training trains a ResNet kind, got {self.encoder.kind!r}")
        if not self.target_names or len(set(self.target_names)) != len(self.target_names):
            raise ValueError("target_names must name every output column once")
        if self.hidden < 0 or not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"hidden must be >= 0 and dropout in [0, 1), got {self.hidden}, {self.dropout}")


class MultiTaskEncoder(nn.Module):
    """Frames ``[B, 1, S, S]`` -> predictions ``[B, len(target_names)]`` (logits for binary targets)."""

    model_type = "encoder_pretrain"

    def __init__(self, config: MultiTaskConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ImageEncoder(config.encoder)
        n, f = len(config.target_names), config.encoder.out_dim
        self.drop = nn.Dropout(config.dropout)
        self.head = (nn.Sequential(nn.Linear(f, config.hidden), nn.ReLU(), nn.Linear(config.hidden, n))
                     if config.hidden else nn.Linear(f, n))

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Pooled features ``[B, F]`` (what a Stop Model initialised from this encoder computes)."""
        return self.encoder(frames)

    def forward_features(self, features: torch.Tensor) -> torch.Tensor:
        """Predictions from features ``[B, F]``."""
        return self.head(self.drop(features))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.forward_features(self.encode(frames))
