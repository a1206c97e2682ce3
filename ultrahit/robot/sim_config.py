"""The data :class:`~ultrahit.robot.sim.SimRobot` is configured with and reports, and the
rotation geometry its command limits use.

Pure values, no MuJoCo state: :class:`WorkspaceBox` (where a commanded probe tip may go),
:class:`SimConfig`, :class:`CommandReport` (what a pose command became), :class:`ActionLog`
(one decision period) and :func:`rotation_vector` / :func:`bound_rotation` (the orientation
bound of the anti-windup). Kept apart from the simulator so that configuring or checking a
command does not mean reading the physics loop; :mod:`ultrahit.robot.sim` re-exports them all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ultrahit.core.actions import Action, ActionConfig
from ultrahit.robot.controller import ImpedanceConfig, quat_from_matrix
from ultrahit.robot.kinematics import IKConfig
from ultrahit.robot.scene import SceneConfig


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned bounds (m) for the commanded probe-tip position.

    ``frame="patient"`` (default) attaches the box to the patient frame, so it follows patient
    motion; ``frame="world"`` fixes it to the robot base, as a real robot's box would be. The
    default patient box spans the right half of the neck: cranio-caudally x -0.04..0.20,
    laterally y -0.04..0.16, anteriorly z -0.02..0.16 (skin of a 60 mm neck at y, z ~ 0.04).
    """

    lower: tuple[float, float, float] = (-0.04, -0.04, -0.02)
    upper: tuple[float, float, float] = (0.20, 0.16, 0.16)
    frame: str = "patient"

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lower, dtype=float), np.asarray(self.upper, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("WorkspaceBox.lower/upper must be finite 3-vectors (m)")
        if np.any(lo >= hi):
            raise ValueError(f"WorkspaceBox.lower must be < upper on every axis, got {self.lower} / {self.upper}")
        if self.frame not in ("patient", "world"):
            raise ValueError(f"WorkspaceBox.frame must be 'patient' or 'world', got {self.frame!r}")

    def clip(self, p_world: np.ndarray, T_world_patient: np.ndarray) -> tuple[np.ndarray, bool]:
        """Clip a world position into the box; return ``(clipped_world_position, was_clipped)``."""
        if self.frame == "world":
            p = np.asarray(p_world, dtype=float)
            c = np.clip(p, self.lower, self.upper)
            return c, bool(np.any(c != p))
        R, t = T_world_patient[:3, :3], T_world_patient[:3, 3]
        p = R.T @ (p_world - t)
        c = np.clip(p, self.lower, self.upper)
        if np.all(c == p):
            return np.array(p_world, dtype=float), False
        return R @ c + t, True


@dataclass(frozen=True)
class SimConfig:
    """Configuration of :class:`SimRobot` (SI units)."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    impedance: ImpedanceConfig = field(default_factory=ImpedanceConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    actions: ActionConfig = field(default_factory=ActionConfig)
    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    settle_s: float = 0.5  #: controlled settling after ``reset``
    log_every_ticks: int = 10  #: force-trace decimation in ``execute_action`` (10 -> 100 Hz)
    #: Before an action, pull a wound-up equilibrium back to within f_bar / K of the probe
    #: so that "up" after pressing past the force cap acts at once (see ``execute_action``).
    anti_windup: bool = True
    #: Force reflex: checked every 10 ms, a total force on the patient above
    #: ``safe_force_n + reflex_margin_n`` moves the target back to the last orientation at
    #: which it was within ``safe_force_n`` and retreats it by twice the excess (see
    #: :meth:`SimRobot.step`); ``inf`` disables it.
    reflex_margin_n: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f"SimConfig.settle_s must be >= 0, got {self.settle_s!r}")
        if not self.reflex_margin_n >= 0:
            raise ValueError(f"SimConfig.reflex_margin_n must be >= 0 (inf: off), got {self.reflex_margin_n!r}")
        if self.log_every_ticks < 1:
            raise ValueError(f"SimConfig.log_every_ticks must be >= 1, got {self.log_every_ticks!r}")


@dataclass
class CommandReport:
    """What a pose command became: ``pose`` (commanded, 4x4 world) vs ``requested``."""

    pose: np.ndarray
    requested: np.ndarray
    clipped: bool  #: the position was clipped to the workspace box


@dataclass
class ActionLog:
    """Result of one decision period (``execute_action``)."""

    action: Action
    command: CommandReport
    t: np.ndarray  #: sample times, s (simulation clock)
    force_n: np.ndarray  #: probe-face normal contact force at those times, N
    pose: np.ndarray  #: probe pose at the end of the period (4x4 world)
    windup_removed_m: float  #: how far the anti-windup pulled the equilibrium back first
    windup_removed_deg: float = 0.0  #: how far it turned the target's orientation back first

    @property
    def max_force_n(self) -> float:
        """Peak contact force during the period."""
        return float(self.force_n.max()) if self.force_n.size else 0.0


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Axis times angle (rad, in [0, pi]) of a rotation matrix, accurate near 0 and pi."""
    q = quat_from_matrix(R)  # w >= 0
    v = q[1:]
    s = float(np.linalg.norm(v))
    if s < 1e-15:
        return np.zeros(3)
    return v / s * (2.0 * math.atan2(s, q[0]))


def bound_rotation(R_ref: np.ndarray, R: np.ndarray, max_angle: float) -> tuple[np.ndarray, float]:
    """``R`` turned back toward ``R_ref`` (along the shortest arc) until at most ``max_angle``
    (rad) from it; returns the rotation and the angle removed (0 when already within)."""
    rv = rotation_vector(R_ref.T @ R)  # in R_ref's own axes
    th = float(np.linalg.norm(rv))
    if th <= max_angle:
        return R, 0.0
    a = rv / th
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    D = np.eye(3) + math.sin(max_angle) * K + (1.0 - math.cos(max_angle)) * K @ K
    return R_ref @ D, th - max_angle
