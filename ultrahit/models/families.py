"""The model families, in one table: what ``ultrahit train --model`` offers, the folders each
family writes into a run folder, the function that trains it, and the runtime kind that loads it;
and the learned runtime policies built on each kind.

Everything that lists families reads this table: the ``--model`` choices and their help, the
run's ``model_dirs``, ``train_run``'s order of work and its model card, and ``load_run``'s kinds.
A new family is one :class:`ModelFamily` entry (:func:`register_family`) plus its own modules.

The table imports no torch and nothing above this layer: a family's train function lives in
the training layer, so it is named by a dotted path (``"ultrahit.training.families:train_stop"``)
that :meth:`ModelFamily.train_function` imports when the family is trained; the policies are
named the same way.
"""
from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

STAGES = (1, 2)
ALL = "all"  # the ``--model`` choice that trains every family, in table order


def resolve(path: str) -> Any:
    """The object a ``"package.module:name"`` path names, imported now."""
    module, sep, name = path.partition(":")
    if not sep or not module or not name:
        raise ValueError(f"{path!r} is not a 'package.module:name' path")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class ModelFamily:
    """One family of models a run trains.

    Attributes:
        name: the ``ultrahit train --model`` choice.
        description: one line for the CLI help and the model card.
        folders: the family's model folders in a run folder; ``{stage}`` and ``{T}`` expand over
            the stages and the preset's window lengths (``gate_s{stage}_T{T}``).
        model_type: the checkpoint type of its ``pretrained_model`` folders.
        train: ``"module:function"`` of its train function, called with the run's context
            (``ultrahit.training.families.RunContext``), which records every folder it trains.
        runtime: the runtime kind whose policies load it (``hierarchy``, ``e2e``), or ``None``
            when no runtime policy does.
    """

    name: str
    description: str
    folders: tuple[str, ...]
    model_type: str
    train: str
    runtime: str | None = None

    def __post_init__(self) -> None:
        if not self.name or self.name == ALL or not self.name.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"a model family's name must be letters, digits, '-' or '_' and not {ALL!r}, "
                             f"got {self.name!r}")
        if not self.folders:
            raise ValueError(f"model family {self.name!r} names no folders")

    def folder_names(self, lengths: Sequence[int]) -> list[str]:
        """Its folders in a run that trains the window lengths ``lengths``."""
        out: list[str] = []
        for t in self.folders:
            if "{T}" in t or "{stage}" in t:
                out += [t.format(stage=s, T=T) for s in STAGES for T in (lengths if "{T}" in t else (0,))]
            else:
                out.append(t)
        return list(dict.fromkeys(out))

    def train_function(self) -> Callable[[Any], None]:
        """The train function (its module imported now)."""
        return resolve(self.train)


@dataclass(frozen=True)
class LearnedPolicySpec:
    """A learned runtime policy: a registry name built on one runtime kind.

    Attributes:
        name: registry name (``make_policy(name, run=DIR)``).
        runtime: the kind of run models it loads (the families with that ``runtime``).
        factory: ``"module:class"`` of the policy.
        description: the registry's one line.
    """

    name: str
    runtime: str
    factory: str
    description: str


_POLICY = "ultrahit.policies.learned.policy"
_TRAIN = "ultrahit.training.families"

_FAMILIES: dict[str, ModelFamily] = {f.name: f for f in (
    ModelFamily("stop", "Stop Model: one ResNet + linear layer for both stages (and the run's shared encoder)",
                ("stop",), "stop_model", f"{_TRAIN}:train_stop", "hierarchy"),
    ModelFamily("gate", "Corrective Gate: routine or corrective, per stage and window length T",
                ("gate_s{stage}_T{T}",), "causal_transformer_policy", f"{_TRAIN}:train_gate", "hierarchy"),
    ModelFamily("corrector", "Adaptive Corrector: the corrective motion, per stage and window length T",
                ("corrector_s{stage}_T{T}",), "causal_transformer_policy", f"{_TRAIN}:train_corrector", "hierarchy"),
    ModelFamily("e2e", "E2E single-frame baseline (UltraBot-style): one frame -> 12 motions + stop",
                ("e2e",), "e2e_single_frame", f"{_TRAIN}:train_e2e", "e2e"),
)}

LEARNED_POLICIES: dict[str, LearnedPolicySpec] = {p.name: p for p in (
    LearnedPolicySpec("ultrahit", "hierarchy", f"{_POLICY}:UltraHiTPolicy",
                      "UltraHiT (learned): Stop Model, Corrective Gate, routine path or Adaptive Corrector; "
                      "T from the run"),
    LearnedPolicySpec("ultrahit-single", "hierarchy", f"{_POLICY}:UltraHiTSinglePolicy",
                      "Hier, single-frame (learned): the UltraHiT hierarchy with T = 1"),
    LearnedPolicySpec("ultrahit-state", "hierarchy", "ultrahit.policies.learned.state:UltraHiTStatePolicy",
                      "UltraHiT on the expert's state (privileged diagnostic): the hierarchy fed the simulator's "
                      "decision variables instead of the image, the learned decision ceiling; needs a run of "
                      "--preset state"),
    LearnedPolicySpec("e2e-single", "e2e", f"{_POLICY}:E2ESinglePolicy",
                      "E2E single-frame (learned, UltraBot-style): one frame -> 12 motions + stop"),
)}


def families() -> dict[str, ModelFamily]:
    """Every registered family by name, in the order ``--model all`` trains them."""
    return dict(_FAMILIES)


def model_choices() -> tuple[str, ...]:
    """The ``ultrahit train --model`` choices: ``all``, then every family."""
    return (ALL, *_FAMILIES)


def get_family(name: str) -> ModelFamily:
    """The family ``name``; an unknown name is a one-line error listing the choices."""
    if name not in _FAMILIES:
        raise ValueError(f"unknown model {name!r}; choose one of {', '.join(model_choices())}")
    return _FAMILIES[name]


def register_family(family: ModelFamily) -> ModelFamily:
    """Add a family to the table (after the built-in ones); a name already taken is refused."""
    if family.name in _FAMILIES:
        raise ValueError(f"model family {family.name!r} is already registered")
    _FAMILIES[family.name] = family
    return family


def unregister_family(name: str) -> None:
    """Remove a family added by :func:`register_family` (the built-in ones stay)."""
    if name in _BUILTIN:
        raise ValueError(f"model family {name!r} is built in and cannot be removed")
    _FAMILIES.pop(name, None)


def family_of_folder(folder: str, lengths: Sequence[int]) -> ModelFamily | None:
    """The family whose folders (at window lengths ``lengths``) include ``folder``."""
    return next((f for f in _FAMILIES.values() if folder in f.folder_names(lengths)), None)


def runtime_kinds() -> tuple[str, ...]:
    """The runtime kinds the families name, in table order."""
    return tuple(dict.fromkeys(f.runtime for f in _FAMILIES.values() if f.runtime))


def runtime_folders(kind: str, seq_len: int) -> dict[str, str]:
    """``{folder: model_type}`` of the models a runtime of ``kind`` loads at window ``seq_len``."""
    if kind not in runtime_kinds():
        raise ValueError(f"kind must be one of {', '.join(map(repr, runtime_kinds()))}, got {kind!r}")
    return {n: f.model_type for f in _FAMILIES.values() if f.runtime == kind for n in f.folder_names((seq_len,))}


_BUILTIN = frozenset(_FAMILIES)
