"""The policy interface: what a policy is and what it returns.

A policy sees what a real robot has (``obs``: image, force/torque, probe pose, time, stage) and,
for privileged policies only (the expert, ground-truth stopping), the simulator's ``info``.
It returns one of the 12 probe motion actions by name or index, or :data:`STOP` (``"stop"``)
to end the current stage (the paper's Stop Model signal).

This module imports no policy: the registry (:mod:`ultrahit.policies.registry`) lists them.
The action vocabulary, ``STOP`` included, lives with the actions
(:mod:`ultrahit.core.actions`); ``STOP`` is re-exported here for policies' convenience.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from .actions import STOP

__all__ = ["STOP", "Decision", "Policy"]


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
