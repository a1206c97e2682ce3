"""The paper's 12 discrete probe-frame actions, their names, indices and UltraBot keys.

Every action moves the probe by one step in its own frame (ARCHITECTURE.md: ``x`` elevation,
cranial in the transverse view; ``y`` array; ``z`` beam into the tissue), about/through the
centre of the transducer face. Indices are stable (datasets store them) and come in opposite
pairs: ``index ^ 1`` is the opposite action.

Keys follow UltraBot's keyboard (Jiang et al., Nature Communications 2025): u up, i forward,
o down, j left, k back, l right, 9 yaw clockwise (+yaw), 7 yaw anticlockwise, 8/5 pitch, 6/4
roll. UltraBot's "x" (stop) is not a motion and is not one of the 12. Which of 8/5 and 6/4 is
the positive rotation is not documented there; here 8 and 6 are ``pitch+`` and ``roll+``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ActionConfig:
    """Step sizes of one action (defaults: 1.0 mm translation, 2.0 deg rotation)."""

    translation_step_m: float = 0.001
    rotation_step_deg: float = 2.0

    def __post_init__(self) -> None:
        for name in ("translation_step_m", "rotation_step_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ActionConfig.{name} must be a positive finite number, got {v!r}")


@dataclass(frozen=True)
class Action:
    """One discrete probe motion: translate along or rotate about probe axis ``axis``."""

    index: int  #: stable id 0..11
    name: str  #: e.g. "forward", "yaw+"
    key: str  #: UltraBot keyboard key
    kind: str  #: "translate" or "rotate"
    axis: int  #: 0 = x (elevation), 1 = y (array), 2 = z (beam)
    sign: int  #: +1 or -1

    @property
    def opposite(self) -> "Action":
        """The action that undoes this one."""
        return ACTIONS[self.index ^ 1]

    def delta(self, config: ActionConfig | None = None) -> np.ndarray:
        """4x4 motion in the probe frame (apply as ``T_world_probe @ delta``)."""
        cfg = config or ActionConfig()
        T = np.eye(4)
        if self.kind == "translate":
            T[self.axis, 3] = self.sign * cfg.translation_step_m
        else:
            a = self.sign * math.radians(cfg.rotation_step_deg)
            c, s = math.cos(a), math.sin(a)
            i, j = [(1, 2), (2, 0), (0, 1)][self.axis]  # rotation plane of axis x, y, z
            T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
        return T


ACTIONS: tuple[Action, ...] = (
    Action(0, "forward", "i", "translate", 0, +1),
    Action(1, "back", "k", "translate", 0, -1),
    Action(2, "right", "l", "translate", 1, +1),
    Action(3, "left", "j", "translate", 1, -1),
    Action(4, "down", "o", "translate", 2, +1),
    Action(5, "up", "u", "translate", 2, -1),
    Action(6, "roll+", "6", "rotate", 0, +1),
    Action(7, "roll-", "4", "rotate", 0, -1),
    Action(8, "pitch+", "8", "rotate", 1, +1),
    Action(9, "pitch-", "5", "rotate", 1, -1),
    Action(10, "yaw+", "9", "rotate", 2, +1),
    Action(11, "yaw-", "7", "rotate", 2, -1),
)
NUM_ACTIONS = len(ACTIONS)
#: Each motion's name -> the name of the motion that undoes it (``Action.opposite`` by name).
OPPOSITE: dict[str, str] = {a.name: a.opposite.name for a in ACTIONS}
_BY_NAME = {a.name: a for a in ACTIONS}
_BY_KEY = {a.key: a for a in ACTIONS}

# The rest of the decision vocabulary (policies return these, the environment, backends and
# datasets act on them). Kept here, with the actions, so that nothing below the policies has
# to import a policy module to know them.
#: The decision that ends the current stage (the paper's Stop Model signal; UltraBot key "x").
STOP = "stop"
#: The routine action of each stage (Forward in stage 1, +Yaw in stage 2); every other motion
#: is corrective (``label.gate`` = 1).
ROUTINE: dict[int, str] = {1: "forward", 2: "yaw+"}


def _valid() -> str:
    return ", ".join(f"{a.index}={a.name}({a.key!r})" for a in ACTIONS)


def get_action(ident: "Action | str | int") -> Action:
    """Look an action up by :class:`Action`, index (0..11), name ("yaw+") or key ("9").

    A string is tried as a name first (case-insensitive), then as a key. Unknown identifiers
    raise ValueError listing the valid ones.
    """
    if isinstance(ident, Action):
        if ACTIONS[ident.index] != ident:
            raise ValueError(f"{ident!r} is not one of the 12 actions: {_valid()}")
        return ident
    if isinstance(ident, (int, np.integer)) and not isinstance(ident, bool):
        if 0 <= int(ident) < NUM_ACTIONS:
            return ACTIONS[int(ident)]
        raise ValueError(f"action index {ident!r} out of range; valid: {_valid()}")
    if isinstance(ident, str):
        a = _BY_NAME.get(ident.strip().lower()) or _BY_KEY.get(ident.strip().lower())
        if a is not None:
            return a
        raise ValueError(f"unknown action {ident!r}; valid (index=name(key)): {_valid()}")
    raise ValueError(f"action must be an Action, an index, a name or a key, got {type(ident).__name__}; "
                     f"valid: {_valid()}")


def action_by_key(key: str) -> Action:
    """Look an action up by its UltraBot key only (e.g. "i" -> forward)."""
    a = _BY_KEY.get(key) if isinstance(key, str) else None
    if a is None:
        keys = ", ".join(f"{a.key!r}={a.name}" for a in ACTIONS)
        raise ValueError(f"unknown action key {key!r}; valid keys: {keys}")
    return a


def apply_action(T_world_probe: np.ndarray, action: "Action | str | int",
                 config: ActionConfig | None = None) -> np.ndarray:
    """Pose after one ``action`` step taken in the probe's own frame: ``T @ delta``.

    ``T_world_probe`` is a 4x4 pose (any parent frame); a non-finite or malformed pose raises
    ValueError.
    """
    T = np.asarray(T_world_probe, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"pose must be a finite 4x4 transform, got shape {T.shape}")
    return T @ get_action(action).delta(config)
