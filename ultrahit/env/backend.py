"""The robot backend interface the console drives, and its simulated implementation.

:class:`RobotBackend` follows LeRobot's ``Robot`` (``connect`` / ``get_observation`` /
``send_action`` / ``disconnect``) plus ``hold``, the one safety primitive every backend must
have. The console's simulation thread is the only caller: it calls :meth:`~RobotBackend.update`
once per control period, so a simulated backend advances its physics there and a hardware
backend (a Panda behind libfranka, whose 1 kHz loop runs on the control box) only polls.

:class:`SimBackend` wraps :class:`~ultrahit.env.ScanEnv`. Heavy preparation of a new episode
(a new subject's scene, renderer and settling) happens in :meth:`SimBackend.prepare`, which
touches no live state and may run on any thread; :meth:`SimBackend.adopt` then swaps the
prepared episode in on the owner thread in microseconds, so the real-time loop never stalls.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..anatomy import Anatomy, Subject
from ..core.actions import get_action
from ..core.decisions import STOP
from .scan_env import EnvConfig, ScanEnv, pose_to_vec

#: Stiffness scale an emergency stop holds with (1.0 = configured gains). Low enough that a
#: person can push the probe away, high enough that the arm does not sag onto the patient.
ESTOP_STIFFNESS_SCALE = 0.3


@dataclass(frozen=True)
class EpisodeSpec:
    """Where a scan starts: subject, start condition ('good', 'poor' or a 4x4
    ``T_patient_probe``), patient motion (None/'still' or 'moderate') and seed."""

    subject: Subject
    start: Any = "good"
    motion: str | None = None
    seed: int = 0

    @property
    def start_label(self) -> str:
        return self.start if isinstance(self.start, str) else "pose"


@dataclass
class DecisionResult:
    """A finished decision: the observation and privileged info after it."""

    action: str
    obs: dict[str, Any]
    info: dict[str, Any]


@runtime_checkable
class RobotBackend(Protocol):
    """What the console needs from a robot. All methods are called from one thread."""

    name: str
    control_period_s: float  #: seconds per :meth:`update`

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    @property
    def is_connected(self) -> bool: ...

    def get_observation(self) -> dict[str, Any]:
        """What a real robot has now: ``pose`` (7: m + wxyz quaternion, world), ``force_torque``
        (6, probe frame), ``contact_force_n`` (the face's normal force), ``total_force_n`` (all the
        probe and its housing press on the patient, N), ``q`` (7 joint angles), ``time`` (s),
        ``stage``."""
        ...

    def send_action(self, action: str | int) -> DecisionResult | None:
        """Start one discrete probe action for one decision period (non-blocking; the motion
        runs in later :meth:`update` calls). ``"stop"`` ends the current stage at once and
        returns its result. ValueError for an unknown action, RuntimeError when busy/over."""
        ...

    def hold(self, stiffness_scale: float | None = None) -> None:
        """Stop commanding motion now and keep the probe where it is. With a
        ``stiffness_scale`` (emergency stop) the pressing offset is released as well and the
        impedance is softened to that scale at once."""
        ...

    def update(self) -> DecisionResult | None:
        """Advance one control period (simulation) or poll (hardware); returns the result of a
        decision that completed during it."""
        ...


class SimBackend:
    """Simulated Panda + probe + patient: a :class:`ScanEnv` behind :class:`RobotBackend`."""

    name = "sim"

    def __init__(self, env_config: EnvConfig | None = None, estop_stiffness_scale: float = ESTOP_STIFFNESS_SCALE):
        if not 0.0 <= estop_stiffness_scale <= 1.0:
            raise ValueError(f"estop_stiffness_scale must be in [0, 1], got {estop_stiffness_scale!r}")
        self.env_config = env_config or EnvConfig()
        self.estop_stiffness_scale = float(estop_stiffness_scale)
        self.env: ScanEnv | None = None
        self.spec: EpisodeSpec | None = None
        self._connected = False
        self._obs: dict[str, Any] | None = None  # after the last decision (or reset)
        self._info: dict[str, Any] | None = None
        self._period_ticks = 0  # ticks run in the decision in progress
        self._pending: str | None = None

    # --- lifecycle -------------------------------------------------------------------------
    @property
    def control_period_s(self) -> float:
        return float(self.env_config.sim.scene.timestep_s)

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def ready(self) -> bool:
        """An episode is loaded (the robot exists)."""
        return self.env is not None

    @property
    def anatomy(self) -> Anatomy | None:
        return self.env.anatomy if self.env is not None else None

    def prepare(self, spec: EpisodeSpec) -> tuple[ScanEnv, dict, dict]:
        """Build and reset a fresh environment for ``spec`` without touching the live one (any
        thread). ValueError for a bad start condition or motion."""
        env = ScanEnv(self.env_config)
        obs, info = env.reset(spec.subject, start=spec.start, motion=spec.motion, seed=int(spec.seed))
        return env, obs, info

    def adopt(self, spec: EpisodeSpec, prepared: tuple[ScanEnv, dict, dict]) -> None:
        """Make a prepared environment the live robot (owner thread)."""
        env, obs, info = prepared
        self.env, self.spec = env, spec
        self._obs, self._info = obs, info
        self._period_ticks, self._pending = 0, None

    # --- state -----------------------------------------------------------------------------
    def _require(self) -> ScanEnv:
        if self.env is None:
            raise RuntimeError("no episode is loaded: reset the episode (choose a subject) first")
        return self.env

    @property
    def executing(self) -> bool:
        return self.env is not None and self.env.executing

    @property
    def episode_done(self) -> bool:
        return self.env is None or self.env.done

    @property
    def pending_action(self) -> str | None:
        return self._pending if self.executing else None

    @property
    def last_obs(self) -> dict[str, Any] | None:
        """Observation the next decision is taken on (after the last decision or reset)."""
        return self._obs

    @property
    def last_info(self) -> dict[str, Any] | None:
        """Privileged ground truth matching :attr:`last_obs` (simulation only)."""
        return self._info

    def scan_clock_s(self) -> float:
        """Scan time: decisions completed times the period, plus the running decision's part."""
        if self.env is None:
            return 0.0
        return float(self.env.t + self._period_ticks * self.control_period_s)

    def _decision_ticks(self) -> int:
        # As ScanEnv.begin_step computes it.
        return max(1, int(round(self.env_config.decision_period_s / self.control_period_s)))

    def decision_progress(self) -> float:
        """Fraction of the running decision's period done (0 when idle)."""
        if not self.executing:
            return 0.0
        return min(1.0, self._period_ticks / self._decision_ticks())

    def get_observation(self) -> dict[str, Any]:
        env = self._require()
        robot = env.robot
        return {
            "pose": pose_to_vec(robot.probe_pose()),
            "force_torque": robot.ft_reading(),
            "contact_force_n": float(robot.contact_force()),
            "total_force_n": robot.total_force(),
            "q": robot.q,
            "time": self.scan_clock_s(),
            "stage": int(env.stage),
        }

    def world_poses(self) -> dict[str, np.ndarray]:
        """Probe tip, commanded equilibrium and patient poses (4x4, world) for display."""
        env = self._require()
        r = env.robot
        return {"probe": r.probe_pose(), "equilibrium": r.equilibrium(), "target": r.target(),
                "patient": r.T_world_patient}

    def stiffness_scale(self) -> float:
        return float(self._require().robot.controller.stiffness_scale) if self.env else 1.0

    # --- commands --------------------------------------------------------------------------
    def send_action(self, action: str | int) -> DecisionResult | None:
        env = self._require()
        if env.done:
            raise RuntimeError("the scan is over: reset the episode before moving again")
        if env.executing:
            raise RuntimeError(f"a decision ({self._pending}) is still executing")
        if isinstance(action, str) and action.strip().lower() in (STOP, "x"):
            obs, info = env.begin_step(STOP)  # completes at once
            self._obs, self._info = obs, info
            return DecisionResult(STOP, obs, info)
        name = get_action(action).name  # ValueError lists the valid actions
        env.begin_step(name)
        self._pending, self._period_ticks = name, 0
        return None

    def hold(self, stiffness_scale: float | None = None) -> None:
        env = self._require()
        robot = env.robot
        if stiffness_scale is None:
            robot.freeze_equilibrium()
        else:
            if not (isinstance(stiffness_scale, (int, float)) and math.isfinite(stiffness_scale)):
                raise ValueError(f"stiffness_scale must be a number in [0, 1], got {stiffness_scale!r}")
            robot.hold()
            robot.set_stiffness_scale(float(stiffness_scale), immediate=True)

    def restore_stiffness(self) -> None:
        """Ramp the impedance back to the configured gains (after an emergency-stop reset)."""
        if self.env is not None:
            self.env.robot.set_stiffness_scale(1.0)

    def abort(self, reason: str) -> None:
        """End the running episode without moving the robot (ScanEnv.abort)."""
        if self.env is not None and not self.env.done:
            self.env.abort(reason)
        self._pending, self._period_ticks = None, 0

    def update(self, n_ticks: int = 1) -> DecisionResult | None:
        """Run ``n_ticks`` control periods; a decision that completes is finished at once
        (observation, render, scoring) and returned. Ticks past its end are not run."""
        env = self._require()
        if env.executing:
            left = env.advance(n_ticks)
            self._period_ticks = self._decision_ticks() - left
            if left == 0:
                obs, info = env.finish_step()
                self._obs, self._info = obs, info
                name, self._pending, self._period_ticks = self._pending or "", None, 0
                return DecisionResult(name, obs, info)
            return None
        env.hold(int(n_ticks))
        return None

    def render_display(self) -> np.ndarray:
        """A B-mode frame at the current pose and force, for display (uint8 H x W)."""
        return self._require().render_live().image

    def episode_summary(self) -> dict[str, Any] | None:
        """Paper metrics of the episode once it is over (ScanEnv.episode_summary)."""
        if self.env is None or self._info is None:
            return None
        return self.env.episode_summary(self._info)

