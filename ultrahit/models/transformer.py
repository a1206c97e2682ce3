"""The causal-transformer policy shared by the Corrective Gate and the Adaptive Corrector.

Paper (Method, "Model Architecture"): the last ``T`` frames and the ``T-1`` actions taken after the first
``T-1`` of them. Each frame goes through the image encoder (DeiT-Tiny, 192-d) and a linear map
to ``d_image`` (256); each past action through a learned embedding table (12 actions + the pad
token, ``d_action_embed`` = 128) and an MLP to ``d_action`` (256). Token ``t`` is
``concat(image_t, action_t)`` (512 wide); the last token carries the pad action, because its
action is what the model predicts. Learnable positional embeddings, ``n_layers`` = 4 pre-LN
blocks with 8 heads and MLP ratio 4 under a causal mask, a final LayerNorm, and a linear head
on the last token only: 2 classes for the gate (routine / corrective), 12 for the corrector.
``seq_len = 1`` is the paper's "Hier, single-frame" variant from the same code.

Incremental inference (RT-1 style, for the runtime policy): :meth:`encode` maps frames to
per-frame encoder features once; :meth:`forward_features` runs the small transformer over a
window of cached features and past actions. The cache holds features *before* the projection
and positional embeddings, so a frame's cached feature is valid at any window position.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .encoders import EncoderConfig, ImageEncoder

NUM_ACTIONS = 12
TASK_CLASSES = {"gate": 2, "corrector": NUM_ACTIONS}


@dataclass(frozen=True)
class PolicyConfig:
    """One Corrective Gate or Adaptive Corrector.

    Attributes:
        task: ``"gate"`` (2 classes, corrective = 1) or ``"corrector"`` (the 12 actions).
        stage: the scan stage (1 or 2) this model serves.
        seq_len: window length ``T`` (5 in the paper; 1 = single-frame variant).
        encoder: the image encoder.
        d_image: width of the projected image feature (paper 256).
        d_action_embed: width of the action embedding table (paper 128).
        d_action: width of the action MLP's output (paper 256).
        n_layers / n_heads / mlp_ratio: transformer blocks (paper 4 / 8 / 4).
        dropout: dropout in the blocks (0.1, as the released training code).
        num_actions: motion actions; the pad token is index ``num_actions``.
        encoder_ref: ``None`` when the encoder's weights are part of this model; otherwise
            the path (relative to this model's folder) of the model whose encoder this one
            uses frozen (the run's shared encoder), whose weights are then not duplicated.
    """

    task: str = "gate"
    stage: int = 1
    seq_len: int = 5
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    d_image: int = 256
    d_action_embed: int = 128
    d_action: int = 256
    n_layers: int = 4
    n_heads: int = 8
    mlp_ratio: int = 4
    dropout: float = 0.1
    num_actions: int = NUM_ACTIONS
    encoder_ref: str | None = None

    def __post_init__(self) -> None:
        if self.task not in TASK_CLASSES:
            raise ValueError(f"task must be one of {sorted(TASK_CLASSES)}, got {self.task!r}")
        if self.stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {self.stage!r}")
        if not 1 <= self.seq_len <= 64:
            raise ValueError(f"seq_len must be in [1, 64], got {self.seq_len}")
        if (self.d_image + self.d_action) % self.n_heads:
            raise ValueError(f"token width {self.d_image + self.d_action} is not divisible by n_heads {self.n_heads}")
        if isinstance(self.encoder, dict):
            object.__setattr__(self, "encoder", EncoderConfig(**self.encoder))

    @property
    def num_classes(self) -> int:
        """Output classes of the head."""
        return TASK_CLASSES[self.task]

    @property
    def pad_action(self) -> int:
        """Index of the learned pad token in the action table."""
        return self.num_actions

    @property
    def d_token(self) -> int:
        """Token width ``d_image + d_action`` (paper 512)."""
        return self.d_image + self.d_action


class CausalTransformerPolicy(nn.Module):
    """Gate or corrector: frames ``[B, T, 1, S, S]`` + past actions ``[B, T-1]`` -> logits."""

    model_type = "causal_transformer_policy"

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = c = config
        self.encoder = ImageEncoder(c.encoder)
        self.image_proj = nn.Linear(c.encoder.out_dim, c.d_image)
        self.action_embed = nn.Embedding(c.num_actions + 1, c.d_action_embed)
        self.action_mlp = nn.Sequential(nn.Linear(c.d_action_embed, c.d_action), nn.GELU(),
                                        nn.Linear(c.d_action, c.d_action))
        self.pos_embed = nn.Parameter(torch.zeros(1, c.seq_len, c.d_token))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        layer = nn.TransformerEncoderLayer(c.d_token, c.n_heads, c.d_token * c.mlp_ratio, c.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, c.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(c.d_token)
        self.head = nn.Linear(c.d_token, c.num_classes)
        mask = torch.triu(torch.full((c.seq_len, c.seq_len), float("-inf")), diagonal=1)
        self.register_buffer("causal_mask", mask, persistent=False)

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """``[N, 1, S, S]`` frames in [0, 1] -> ``[N, F]`` per-frame features (cache these)."""
        return self.encoder(frames)

    def tokens(self, features: torch.Tensor, action_history: torch.Tensor) -> torch.Tensor:
        """Window tokens ``[B, T, d_token]`` (positional embeddings added) from cached features."""
        c = self.config
        B, T = features.shape[:2]
        if T != c.seq_len or features.shape[-1] != c.encoder.out_dim:
            raise ValueError(f"features must be [B, {c.seq_len}, {c.encoder.out_dim}], got {list(features.shape)}")
        if action_history.shape != (B, T - 1):
            raise ValueError(f"action_history must be [B, {T - 1}], got {list(action_history.shape)}")
        if action_history.numel() and (action_history.min() < 0 or action_history.max() > c.pad_action):
            raise ValueError(f"action ids must lie in 0..{c.pad_action} ({c.pad_action} = pad)")
        pad = torch.full((B, 1), c.pad_action, dtype=torch.long, device=features.device)
        actions = torch.cat([action_history.long(), pad], dim=1)
        a = self.action_mlp(self.action_embed(actions))
        z = torch.cat([self.image_proj(features), a.to(features.dtype)], dim=-1)
        return z + self.pos_embed

    def hidden_states(self, features: torch.Tensor, action_history: torch.Tensor) -> torch.Tensor:
        """Per-position outputs ``[B, T, d_token]`` after the causal blocks and final norm."""
        z = self.tokens(features, action_history)
        return self.norm(self.blocks(z, mask=self.causal_mask, is_causal=True))

    def forward_features(self, features: torch.Tensor, action_history: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, num_classes]`` from cached features ``[B, T, F]`` (head on the last token)."""
        return self.head(self.hidden_states(features, action_history)[:, -1])

    def forward(self, x: torch.Tensor, action_history: torch.Tensor,
                inverse: torch.Tensor | None = None) -> torch.Tensor:
        """Logits ``[B, num_classes]`` from any of three inputs (one entry point, so DDP sees it):

        * cached features ``[B, T, F]``;
        * frames ``[B, T, 1, S, S]`` (each of the B*T frames encoded);
        * distinct frames ``[U, 1, S, S]`` with ``inverse`` ``[B, T]`` indexing them: each frame
          shared by several windows of a batch is encoded once (the training path).
        """
        if x.dim() == 3:
            return self.forward_features(x, action_history)
        if inverse is not None:
            return self.forward_features(self.encode(x)[inverse], action_history)
        B, T = x.shape[:2]
        feats = self.encode(x.reshape(B * T, *x.shape[2:])).reshape(B, T, -1)
        return self.forward_features(feats, action_history)
