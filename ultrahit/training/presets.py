"""Training presets: ``paper`` (the paper's recipe, GPU), ``cpu`` (this 2-core machine, end to
end with data generation), ``tiny`` (seconds, for tests). Every ``cpu`` deviation from the paper
is listed in :data:`CPU_DEVIATIONS` and copied into the model card.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

STOP_IMBALANCE = ("none", "weights", "sampling", "smoothing", "dense")


def setting_changes(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """``"name (saved X, now Y)"`` for every setting that differs between a saved run and the
    call continuing it (a key missing on one side counts as ``None``), sorted by name."""
    return [f"{k} (saved {saved.get(k)!r}, now {now.get(k)!r})" for k in sorted(set(saved) | set(now))
            if saved.get(k) != now.get(k)]


@dataclass(frozen=True)
class TrainPreset:
    """Everything ``ultrahit train`` needs besides the data.

    Attributes:
        name: preset name.
        img_size: model input side (frames are area-resized from the dataset's 256 px).
        policy_encoder: encoder kind of the gate / corrector (paper: ``deit_tiny``).
        stop_encoder: encoder kind of the Stop Model (an ImageNet-style ResNet).
        e2e_encoder: encoder kind of the E2E baseline (UltraBot: ResNet-50).
        frozen_shared_encoder: gate / corrector use the Stop Model's encoder (pre-trained with
            the privileged auxiliary head), frozen, on features cached once for every frame.
            False: each policy trains its own encoder end to end (paper), encoding each distinct
            frame of a batch once.
        aux_weight: weight of the privileged-label loss while training the Stop Model
            (0: stop labels only).
        d_image / d_action_embed / d_action / n_layers / n_heads / mlp_ratio / dropout: the
            transformer (paper 256 / 128 / 256 / 4 / 8 / 4; dropout 0.1 as the released code).
        seq_len: the sequence model's ``T`` (paper 5).
        lengths: every ``T`` trained for the offline ablation (always includes 1 and seq_len).
        policy_epochs / cnn_epochs / e2e_epochs: epochs of the transformer heads, the Stop Model
            and the E2E baseline.
        batch_size / lr / cnn_lr / weight_decay / min_lr: Adam + cosine (paper: 256, 1e-4, wd 1e-3).
        stop_imbalance: how the Stop Model's final layer handles the scarce positives; ``auto``
            measures every method in :data:`STOP_IMBALANCE` on the frozen features and keeps
            the best on val.
        e2e_stop_weight: cross-entropy weight of the E2E baseline's stop class (1: UltraBot's
            plain CE). Stop is one frame per stage per episode (~2 % of frames), so with plain
            CE its probability never wins the argmax in stage 1 and the closed-loop scan drives
            past the bifurcation; the ``cpu`` preset's value was chosen on val (model card).
        e2e_shared_encoder: the E2E baseline's classifier sits on the run's frozen Stop Model
            encoder (as the gates and correctors do with ``frozen_shared_encoder``), so the
            hierarchy and the flat 13-way head are compared on the same features; False: its
            own ResNet from scratch (UltraBot).
        augment: random shifts and gain on training frames of the CNNs.
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        threads: torch CPU threads. 1 for ``cpu`` / ``tiny``: on the shared, oversubscribed
            2-core machine (load ~18) 300 Adam steps of a small linear layer took 39.4 s with 2
            threads and 1.2 s with 1 (threads spin-wait for each other at every op).
    """

    name: str
    img_size: int = 224
    policy_encoder: str = "deit_tiny"
    stop_encoder: str = "resnet18"
    e2e_encoder: str = "resnet18"
    frozen_shared_encoder: bool = False
    aux_weight: float = 0.0
    d_image: int = 256
    d_action_embed: int = 128
    d_action: int = 256
    n_layers: int = 4
    n_heads: int = 8
    mlp_ratio: int = 4
    dropout: float = 0.1
    seq_len: int = 5
    lengths: tuple[int, ...] = (1, 3, 5, 7)
    policy_epochs: int = 10
    cnn_epochs: int = 10
    e2e_epochs: int = 10
    batch_size: int = 256
    lr: float = 1e-4
    cnn_lr: float = 1e-4
    weight_decay: float = 1e-3
    min_lr: float = 1e-6
    stop_imbalance: str = "smoothing"
    e2e_stop_weight: float = 1.0
    e2e_shared_encoder: bool = False
    augment: bool = False
    device: str = "auto"
    threads: int = 2

    def __post_init__(self) -> None:
        if not self.e2e_stop_weight > 0:
            raise ValueError(f"e2e_stop_weight must be positive, got {self.e2e_stop_weight!r}")
        if self.stop_imbalance not in STOP_IMBALANCE + ("auto",):
            raise ValueError(f"stop_imbalance must be one of {STOP_IMBALANCE + ('auto',)}, got {self.stop_imbalance!r}")
        bad = [t for t in self.lengths if isinstance(t, bool) or not isinstance(t, int) or t < 1]
        if bad:
            raise ValueError(f"lengths (window lengths T) must be integers of at least 1, got {list(self.lengths)}")
        lengths = tuple(sorted(set(self.lengths) | {1, self.seq_len}))
        object.__setattr__(self, "lengths", lengths)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def recipe(self) -> dict[str, Any]:
        """The fields that change what is trained (not where: ``device`` and ``threads`` left out)."""
        return {k: v for k, v in asdict(self).items() if k not in ("device", "threads")}


#: Preset fields added after runs were made, with the value that reproduces those runs: a saved
#: run without the field was trained with it (so resuming it compares like with like).
LEGACY_RECIPE: dict[str, Any] = {"e2e_stop_weight": 1.0, "e2e_shared_encoder": False}


PRESETS: dict[str, TrainPreset] = {
    "paper": TrainPreset("paper"),
    "cpu": TrainPreset(
        "cpu", img_size=48, policy_encoder="resnet_small", stop_encoder="resnet_small", e2e_encoder="resnet_small",
        frozen_shared_encoder=True, aux_weight=1.0, d_image=128, d_action_embed=64, d_action=128,
        policy_epochs=15, cnn_epochs=8, e2e_epochs=30, batch_size=64, lr=3e-4, cnn_lr=1e-3,
        stop_imbalance="auto", e2e_stop_weight=4.0, e2e_shared_encoder=True, augment=True, threads=1),
    "tiny": TrainPreset(
        "tiny", img_size=32, policy_encoder="resnet_small", stop_encoder="resnet_small", e2e_encoder="resnet_small",
        frozen_shared_encoder=True, aux_weight=1.0, d_image=32, d_action_embed=16, d_action=32, n_layers=2,
        n_heads=4, mlp_ratio=2, lengths=(1, 5), policy_epochs=2, cnn_epochs=2, e2e_epochs=1, batch_size=32,
        lr=1e-3, cnn_lr=1e-3, stop_imbalance="auto", augment=True, threads=1),
}

CPU_DEVIATIONS = (
    "images area-resized from 256 to 48 px (paper: 224 px): the shared 2-core machine trains a CNN at a few dozen frames/s",
    "one shared encoder: the Stop Model's ResNet (a small timm ResNet, one BasicBlock per stage, widths 16-128, "
    "128-d features) pre-trained on the stop label plus privileged auxiliary targets (view scores, d1..d6, stage, "
    "gate); the gate and corrector use it frozen on features cached once per frame (paper: a DeiT-Tiny per policy, "
    "trained end to end) — a from-scratch DeiT-Tiny on this data volume learned nothing (brief §8)",
    "transformer width: image 128 + action 128 = 256-wide tokens, action embedding 64 (paper 256 + 256 = 512, "
    "embedding 128); 4 layers, 8 heads, MLP x4, causal, pre-LN as the paper",
    "batch 64 and lr 3e-4 for the heads (15 epochs), 1e-3 for the CNN and the E2E classifier (8 epochs Stop Model, "
    "30 E2E), cosine to 1e-6 "
    "(paper: batch 256, lr 1e-4, 10 epochs): a few thousand frames give too few steps at batch 256",
    "random shift and gain augmentation on CNN training frames (not in the paper)",
    "models selected on val F1 (gate, stop) and macro F1 (corrector) (paper: val accuracy)",
    "E2E baseline: its per-stage 13-way classifier (and the d1..d6 regression, distances scaled by their train std "
    "before the 0.1-weighted MSE) on the run's frozen Stop Model encoder, the features the hierarchy uses (UltraBot: "
    "its own ResNet-50), with the stop class weighted 4 in the cross-entropy (UltraBot's optional class "
    "re-weighting): with plain CE on its own from-scratch ResNet, stop (~2 % of frames) never won the argmax in "
    "stage 1 and 46 of 48 val scans ended in a complete deviation (0 % Final-ICA); shared encoder, weight 4: 17 %",
)


def get_preset(name: str, **overrides: Any) -> TrainPreset:
    """A preset by name, with field overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)
