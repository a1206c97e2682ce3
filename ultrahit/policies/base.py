"""The policy interface and the registry the console and trial runners look policies up in.

A policy sees what a real robot has (``obs``: image, force/torque, probe pose, time, stage) and,
for privileged policies only (the expert, ground-truth stopping), the simulator's ``info``.
It returns one of the 12 probe motion actions by name or index, or ``"stop"`` to end the
current stage (the paper's Stop Model signal).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, runtime_checkable

STOP = "stop"


@dataclass
class Decision:
    """What a policy decided at one step, with what the console shows about it."""

    action: str  # an action name or "stop"
    gate: int | None = None  # 0 routine / 1 corrective, for gated (hierarchical) policies
    note: str = ""
    extras: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Policy(Protocol):
    """``reset`` once per scan, then ``act`` once per decision step.

    ``context`` at reset: ``subject_id``, ``start``, ``seed``; in simulation also the privileged
    ``anatomy`` and the environment's ``scoring`` (:class:`~ultrahit.env.ViewScoring`).
    """

    name: str
    privileged: bool  # True if it reads the simulator's ground truth (info)

    def reset(self, context: dict[str, Any] | None = None) -> None: ...

    def act(self, obs: dict[str, Any], info: dict[str, Any] | None = None) -> Decision: ...


_REGISTRY: dict[str, tuple[str, Callable[..., Policy]]] = {}


def register_policy(name: str, description: str):
    """Class decorator / factory registration: ``make_policy(name, **kwargs)`` builds it."""
    def deco(factory: Callable[..., Policy]):
        _REGISTRY[name] = (description, factory)
        return factory
    return deco


def available_policies() -> dict[str, str]:
    """Registered policy names and one-line descriptions."""
    _load_builtin()
    return {k: v[0] for k, v in sorted(_REGISTRY.items())}


def make_policy(name: str, **kwargs: Any) -> Policy:
    """Build a registered policy by name; unknown names list the valid ones."""
    _load_builtin()
    if name not in _REGISTRY:
        raise ValueError(f"unknown policy {name!r}; available: {sorted(_REGISTRY)}")
    return _REGISTRY[name][1](**kwargs)


def _load_builtin() -> None:
    # Importing the modules registers their policies; kept lazy so that importing the
    # interface never pulls in heavy dependencies.
    from . import rule_based  # noqa: F401
    try:
        from . import expert  # noqa: F401
    except ImportError:
        pass
