"""Training presets: ``paper`` (the paper's recipe, GPU), ``cpu`` (this 2-core machine, end to
end with data generation), ``tiny`` (seconds, for tests). Every ``cpu`` deviation from the paper
is listed in :data:`CPU_DEVIATIONS` and copied into the model card.

A preset nests one typed group per concern: the transformer (:class:`Architecture`), the
optimiser (:class:`Optimiser`) and one recipe per model family (:class:`StopRecipe`,
:class:`HeadsRecipe` for the gate and corrector, :class:`E2ERecipe`). The command line changes it
by dotted field (``ultrahit train --set heads.epochs=3``, :func:`ultrahit.core.settings.override`);
a run folder records it in ``run.json`` and :func:`read_preset` reads it back, in this layout or
in the flat one of runs written before it (:data:`FLAT_LAYOUT`).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from ..core.settings import added_later, from_saved, override

STOP_IMBALANCE = ("none", "weights", "sampling", "smoothing", "dense")


def _positive_int(where: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{where} must be a positive integer, got {v!r}")


@dataclass(frozen=True)
class Architecture:
    """The transformer of the gate and corrector, and the dropout of every model.

    Attributes:
        d_image / d_action_embed / d_action / n_layers / n_heads / mlp_ratio: the transformer
            (paper 256 / 128 / 256 / 4 / 8 / 4).
        dropout: of the transformer and of the Stop Model's and E2E baseline's heads (0.1 as the
            paper's released code).
    """

    d_image: int = 256
    d_action_embed: int = 128
    d_action: int = 256
    n_layers: int = 4
    n_heads: int = 8
    mlp_ratio: int = 4
    dropout: float = 0.1


@dataclass(frozen=True)
class Optimiser:
    """Adam with a cosine schedule, shared by every model of a run (paper: batch 256, lr 1e-4,
    weight decay 1e-3).

    Attributes:
        batch_size: samples per step.
        lr: learning rate of the gates and correctors.
        cnn_lr: learning rate of the CNNs (the Stop Model and the E2E baseline).
        weight_decay: Adam's weight decay.
        min_lr: where the cosine schedule ends.
    """

    batch_size: int = 256
    lr: float = 1e-4
    cnn_lr: float = 1e-4
    weight_decay: float = 1e-3
    min_lr: float = 1e-6


@dataclass(frozen=True)
class StopRecipe:
    """The Stop Model (and, with ``aux_weight``, the run's shared encoder).

    Attributes:
        encoder: encoder kind (an ImageNet-style ResNet; ``estimated_state``: a pre-trained
            ``resnet_cifar`` read through its privileged-target head, needs ``init_encoder``).
        epochs: training epochs.
        aux_weight: weight of the privileged-label loss (view scores, d1..d6, stage, gate); 0:
            stop labels only.
        imbalance: how the final layer handles the scarce positives, one of
            :data:`STOP_IMBALANCE`; ``auto`` measures every one on the frozen features and keeps
            the best on val.
        init_encoder: a folder whose encoder the Stop Model starts from (``ultrahit pretrain
            --out``, a run folder for its Stop Model's, or a ``pretrained_model/``); it must be of
            this recipe's kind and the preset's ``img_size``. ``None``: a fresh, seeded encoder.
        freeze_encoder: keep that encoder's weights (batch-norm statistics included) as they
            are; then only the Stop Model's linear layers train.
    """

    encoder: str = "resnet18"
    epochs: int = 10
    aux_weight: float = 0.0
    imbalance: str = "smoothing"
    init_encoder: str | None = added_later(None, before=None)
    freeze_encoder: bool = added_later(False, before=False)

    def __post_init__(self) -> None:
        _positive_int("stop.epochs", self.epochs)
        if self.init_encoder is not None and not str(self.init_encoder).strip():
            raise ValueError("stop.init_encoder is empty: give a model folder from `ultrahit pretrain`, or null")
        if self.encoder == "estimated_state" and self.init_encoder is None:
            raise ValueError("stop.encoder estimated_state reads a pre-trained encoder's privileged-target head: give "
                             "stop.init_encoder (an `ultrahit pretrain` folder of a resnet_cifar at img_size)")
        if self.freeze_encoder and self.init_encoder is None:
            raise ValueError("stop.freeze_encoder needs stop.init_encoder: freezing a fresh encoder would keep its "
                             "random weights")
        if self.imbalance not in STOP_IMBALANCE + ("auto",):
            raise ValueError(f"stop.imbalance must be one of {', '.join(STOP_IMBALANCE + ('auto',))}, "
                             f"got {self.imbalance!r}")


@dataclass(frozen=True)
class HeadsRecipe:
    """The Corrective Gate and the Adaptive Corrector (one per stage and window length).

    Attributes:
        encoder: their encoder kind (paper: ``deit_tiny``), when not shared.
        epochs: training epochs.
        shared_encoder: they use the Stop Model's encoder (pre-trained with the privileged
            auxiliary head), frozen, on features cached once for every frame. False: each trains
            its own encoder end to end (paper), encoding each distinct frame of a batch once.
    """

    encoder: str = "deit_tiny"
    epochs: int = 10
    shared_encoder: bool = False

    def __post_init__(self) -> None:
        _positive_int("heads.epochs", self.epochs)


@dataclass(frozen=True)
class E2ERecipe:
    """The UltraBot-style single-frame baseline.

    Attributes:
        encoder: its encoder kind when not shared (UltraBot: ResNet-50).
        epochs: training epochs.
        stop_weight: cross-entropy weight of its stop class (1: UltraBot's plain CE). Stop is one
            frame per stage per episode, so under plain CE its probability rarely wins the
            argmax in stage 1 and the closed-loop scan drives past the bifurcation.
        shared_encoder: its classifier sits on the run's frozen Stop Model encoder (as the gates
            and correctors do), so the hierarchy and the flat 13-way head are compared on the
            same features; False: its own ResNet from scratch (UltraBot).
    """

    encoder: str = "resnet18"
    epochs: int = 10
    stop_weight: float = added_later(1.0, before=1.0)
    shared_encoder: bool = added_later(False, before=False)

    def __post_init__(self) -> None:
        _positive_int("e2e.epochs", self.epochs)
        if not self.stop_weight > 0:
            raise ValueError(f"e2e.stop_weight must be positive, got {self.stop_weight!r}")


@dataclass(frozen=True)
class TrainPreset:
    """Everything ``ultrahit train`` needs besides the data.

    Attributes:
        name: preset name.
        img_size: model input side (frames are area-resized from the dataset's 256 px).
        seq_len: the sequence models' ``T`` (paper 5), the runtime's default window.
        lengths: every ``T`` trained for the offline ablation (always includes 1 and seq_len).
        architecture / optimiser: :class:`Architecture`, :class:`Optimiser`.
        stop / heads / e2e: the recipe of each model family.
        augment: random shifts and gain on training frames of the CNNs.
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        threads: torch CPU threads. 1 for ``cpu`` / ``tiny``: on a shared, oversubscribed 2-core
            machine, threads spin-wait for each other at every op.
        train_subjects: train on the frames of this many of the dataset's training anatomies
            only (a seeded draw, nested: the anatomies of a smaller number are among those of a
            larger one), the others left out; ``None``: all. The learning curve's knob
            (``scripts/learning_curve.py``); val frames are never touched.
        stage_features: state presets only: each stage's models see the features of their own
            stage's errors, the other stage's set to 0 (:func:`~ultrahit.policies.expert_rule.
            mask_other_stage`), in training and at run time. A perception pre-trained by
            ``ultrahit pretrain`` learns each stage's targets on that stage's frames only, so
            composed with such heads it feeds them nothing it was not trained to estimate.
        seed: seeds every model's initial weights and each epoch's batch order and dropout (0:
            what every run made before the option existed used). A run with another seed is a
            twin of the same recipe on the same data: how far twins' closed-loop figures differ
            is the training run's own share of a figure's spread.
        perceived_by: state presets only: an ``ultrahit pretrain`` model folder (the
            ``pretrained_model`` that ``ultrahit compose --perception`` takes) whose estimates of
            the state features, from each frame's image, the heads train on in place of the
            exact values (the measured ones, force, stage steps and stage, stay the dataset's;
            masked as ``stage_features`` asks). The labels stay the expert's. So the heads learn
            to decide on the estimates they will be fed, errors and all: on a DAgger aggregate,
            at the poses the policy itself reaches. ``None``: the exact state. Compose the run
            with that same perception (``ultrahit compose`` refuses another).
    """

    name: str
    img_size: int = 224
    seq_len: int = 5
    lengths: tuple[int, ...] = (1, 3, 5, 7)
    architecture: Architecture = field(default_factory=Architecture)
    optimiser: Optimiser = field(default_factory=Optimiser)
    stop: StopRecipe = field(default_factory=StopRecipe)
    heads: HeadsRecipe = field(default_factory=HeadsRecipe)
    e2e: E2ERecipe = field(default_factory=E2ERecipe)
    augment: bool = False
    device: str = "auto"
    threads: int = 2
    train_subjects: int | None = added_later(None, before=None)
    stage_features: bool = added_later(False, before=False)
    seed: int = added_later(0, before=0)
    perceived_by: str | None = added_later(None, before=None)

    def __post_init__(self) -> None:
        if self.perceived_by is not None:
            if not isinstance(self.perceived_by, str) or not self.perceived_by.strip():
                raise ValueError(f"perceived_by must be a perception model folder (a path) or None, "
                                 f"got {self.perceived_by!r}")
            if self.inputs != "expert_state":
                raise ValueError("perceived_by feeds heads that read the state features the perception's "
                                 "estimates; it needs a preset whose models read that state (stop.encoder "
                                 f"expert_state, e.g. --preset state), not {self.stop.encoder}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.stage_features and self.inputs != "expert_state":
            raise ValueError("stage_features masks the expert's state features; it needs a preset whose models "
                             "read that state (stop.encoder expert_state, e.g. --preset state), "
                             f"not {self.stop.encoder}")
        n = self.train_subjects
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"train_subjects must be a positive integer (or None: all), got {n!r}")
        bad = [t for t in self.lengths if isinstance(t, bool) or not isinstance(t, int) or t < 1]
        if bad:
            raise ValueError(f"lengths (window lengths T) must be integers of at least 1, got {list(self.lengths)}")
        lengths = tuple(sorted(set(self.lengths) | {1, self.seq_len}))
        object.__setattr__(self, "lengths", lengths)

    @property
    def inputs(self) -> str:
        """What its models see per frame: ``"image"``, or ``"expert_state"`` for the privileged
        decision-ceiling preset (``state``), whose encoder kind is the expert's state."""
        return "expert_state" if self.stop.encoder == "expert_state" else "image"

    def to_dict(self) -> dict[str, Any]:
        """The nested layout ``run.json`` records."""
        return asdict(self)

    def recipe(self) -> dict[str, Any]:
        """``{dotted field: value}`` of what changes what is trained (not where: ``device`` and
        ``threads`` left out), as a resume compares it."""
        return {k: v for k, v in _flatten(asdict(self)).items() if k not in ("device", "threads")}


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}{k}.") if isinstance(v, Mapping) else {prefix + k: v})
    return out


#: Where each field of the flat preset layout (the ``run.json`` of runs written before the
#: preset was nested) lives in :class:`TrainPreset`.
FLAT_LAYOUT: dict[str, str] = {
    "name": "name", "img_size": "img_size", "seq_len": "seq_len", "lengths": "lengths",
    "augment": "augment", "device": "device", "threads": "threads",
    **{k: f"architecture.{k}" for k in ("d_image", "d_action_embed", "d_action", "n_layers", "n_heads",
                                         "mlp_ratio", "dropout")},
    **{k: f"optimiser.{k}" for k in ("batch_size", "lr", "cnn_lr", "weight_decay", "min_lr")},
    "stop_encoder": "stop.encoder", "cnn_epochs": "stop.epochs", "aux_weight": "stop.aux_weight",
    "stop_imbalance": "stop.imbalance",
    "policy_encoder": "heads.encoder", "policy_epochs": "heads.epochs", "frozen_shared_encoder": "heads.shared_encoder",
    "e2e_encoder": "e2e.encoder", "e2e_epochs": "e2e.epochs", "e2e_stop_weight": "e2e.stop_weight",
    "e2e_shared_encoder": "e2e.shared_encoder",
}


def nest_flat(flat: Mapping[str, Any]) -> dict[str, Any]:
    """A preset saved in the flat layout, as the nested dict :func:`read_preset` reads."""
    unknown = sorted(set(flat) - set(FLAT_LAYOUT))
    if unknown:
        raise ValueError(f"saved preset: unknown field(s) {', '.join(unknown)}; the flat layout has "
                         f"{', '.join(FLAT_LAYOUT)}")
    out: dict[str, Any] = {}
    for k, v in flat.items():
        *groups, leaf = FLAT_LAYOUT[k].split(".")
        node = out
        for g in groups:
            node = node.setdefault(g, {})
        node[leaf] = v
    return out


def read_preset(saved: Mapping[str, Any]) -> TrainPreset:
    """The preset a ``run.json`` records, nested or (runs written before) flat; a field the save
    lacks takes the value such runs were trained with."""
    nested = any(isinstance(v, Mapping) for v in saved.values())
    return from_saved(TrainPreset, saved if nested else nest_flat(saved), "saved preset")


PRESETS: dict[str, TrainPreset] = {
    "paper": TrainPreset("paper"),
    "cpu": TrainPreset(
        "cpu", img_size=48, architecture=Architecture(d_image=128, d_action_embed=64, d_action=128),
        optimiser=Optimiser(batch_size=64, lr=3e-4, cnn_lr=1e-3),
        stop=StopRecipe("resnet_small", epochs=8, aux_weight=1.0, imbalance="auto"),
        heads=HeadsRecipe("resnet_small", epochs=15, shared_encoder=True),
        e2e=E2ERecipe("resnet_small", epochs=30, stop_weight=4.0, shared_encoder=True), augment=True, threads=1),
    # The decision ceiling: the cpu preset's heads and recipe, fed the privileged expert's
    # state features (exact, from the simulator) in place of an image encoder's. What it reaches
    # closed loop (``ultrahit-state``) bounds what any image encoder could give these heads.
    "state": TrainPreset(
        "state", img_size=48, lengths=(1, 5), architecture=Architecture(d_image=128, d_action_embed=64, d_action=128),
        optimiser=Optimiser(batch_size=64, lr=3e-4, cnn_lr=1e-3),
        stop=StopRecipe("expert_state", epochs=8, aux_weight=0.0, imbalance="auto"),
        heads=HeadsRecipe("expert_state", epochs=15, shared_encoder=True),
        e2e=E2ERecipe("expert_state", epochs=30, stop_weight=4.0, shared_encoder=True), augment=False, threads=1),
    "tiny": TrainPreset(
        "tiny", img_size=32, lengths=(1, 5),
        architecture=Architecture(d_image=32, d_action_embed=16, d_action=32, n_layers=2, n_heads=4, mlp_ratio=2),
        optimiser=Optimiser(batch_size=32, lr=1e-3, cnn_lr=1e-3),
        stop=StopRecipe("resnet_small", epochs=2, aux_weight=1.0, imbalance="auto"),
        heads=HeadsRecipe("resnet_small", epochs=2, shared_encoder=True),
        e2e=E2ERecipe("resnet_small", epochs=1), augment=True, threads=1),
}

CPU_DEVIATIONS = (
    "images area-resized from 256 to 48 px (paper: 224 px): the shared 2-core machine trains a CNN "
    "at a few dozen frames/s",
    "one shared encoder: the Stop Model's ResNet (a small timm ResNet, one BasicBlock per stage, widths 16-128, "
    "128-d features) pre-trained on the stop label plus privileged auxiliary targets (view scores, d1..d6, stage, "
    "gate); the gate and corrector use it frozen on features cached once per frame (paper: a DeiT-Tiny per policy, "
    "trained end to end) — a from-scratch DeiT-Tiny on this data volume learned nothing in an earlier probe",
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


def get_preset(name: str, overrides: Mapping[str, Any] | None = None) -> TrainPreset:
    """A preset by name, with ``{dotted field: value}`` overrides (``{"heads.epochs": 3}``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return override(PRESETS[name], overrides or {}, flag="preset override", fixed=("name",))
