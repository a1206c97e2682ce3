"""``ScanEnv``: one simulated carotid scan — subject, Panda + probe, B-mode images, stages.

``reset(subject, start=..., motion=..., seed=...)`` and ``step(action)`` (a motion action name
or index, or ``"stop"`` to end the current stage, the paper's Stop Model signal). Observations
hold only what the real robot has; ``info`` holds the privileged ground truth. Headless and
deterministic for a seed.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..anatomy import Anatomy, Subject, standard_views
from ..core.actions import STOP, ActionConfig, get_action
from ..robot.sim import SimConfig, SimRobot
from ..ultrasound import ProbeSpec, UltrasoundRenderer
from .conditions import START_KINDS, MotionSchedule, start_pose
from .scoring import ViewScoring, ica_target_view, score_view

MM = 1e-3


@dataclass(frozen=True)
class EnvConfig:
    """Scan settings; the defaults are the paper's (``EnvConfig.paper()``)."""

    decision_period_s: float = 0.667  # ~1.5 Hz decisions (paper)
    translation_step_mm: float = 1.0
    rotation_step_deg: float = 2.0
    press_force_n: float = 4.0  # contact force the probe is pressed to at the start
    max_scan_time_s: float = 180.0  # the paper's timeout
    render: bool = True  # render a B-mode frame at each decision
    probe: ProbeSpec = field(default_factory=ProbeSpec)
    scoring: ViewScoring = field(default_factory=ViewScoring)
    sim: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self) -> None:
        for name in ("decision_period_s", "translation_step_mm", "rotation_step_deg", "max_scan_time_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"EnvConfig.{name} must be a positive number, got {v!r}")
        if not 0.5 <= self.press_force_n <= 10.0:
            raise ValueError(f"EnvConfig.press_force_n must be in [0.5, 10] N, got {self.press_force_n}")

    @classmethod
    def paper(cls) -> "EnvConfig":
        """The paper's scan settings (the defaults)."""
        return cls()

    def sim_config(self) -> SimConfig:
        acts = ActionConfig(translation_step_m=self.translation_step_mm * MM,
                            rotation_step_deg=self.rotation_step_deg)
        return replace(self.sim, actions=acts)


def pose_to_vec(T: np.ndarray) -> np.ndarray:
    """4x4 pose -> (7,) position (m) + quaternion (w, x, y, z)."""
    R = T[:3, :3]
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    if w > 1e-6:
        q = np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(max(0.0, 1.0 + R[i, i] - R[j, j] - R[k, k])) * 2.0
        q = np.zeros(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i], q[1 + j], q[1 + k] = s / 4.0, (R[j, i] + R[i, j]) / s, (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return np.concatenate([T[:3, 3], q if q[0] >= 0 else -q])


def pose_error(T_current: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """UltraBot's six distances d1..d6: target relative to the current probe frame
    (dx, dy, dz in mm; roll, pitch, yaw in degrees, as a rotation vector)."""
    D = np.linalg.inv(T_current) @ T_target
    R = D[:3, :3]
    ang = math.acos(float(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    if ang < 1e-9:
        rv = np.zeros(3)
    else:
        rv = ang / (2 * math.sin(ang)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return np.concatenate([D[:3, 3] / MM, np.degrees(rv)])


class ScanEnv:
    """A closed-loop scan environment; one robot + renderer per subject (rebuilt on change)."""

    def __init__(self, config: EnvConfig | None = None):
        self.config = config or EnvConfig()
        self._subject: Subject | None = None
        self.robot: SimRobot | None = None
        self.renderer: UltrasoundRenderer | None = None
        self.anatomy: Anatomy | None = None
        self.timing = {"physics_control_s": 0.0, "render_s": 0.0, "scoring_s": 0.0}
        self._done = True
        self._pending_ticks = 0

    # --- episode -------------------------------------------------------------------------
    def reset(self, subject: Subject, start: str | np.ndarray = "good",
              motion: str | MotionSchedule | None = None, seed: int = 0,
              render_seed: int | None = None) -> tuple[dict, dict]:
        """Place the probe for a start condition and press it to ``press_force_n``.

        ``start``: 'good', 'poor' or a 4x4 ``T_patient_probe``; ``motion``: None/'still',
        'moderate' or a ``MotionSchedule``. ``render_seed``: the renderer's seed (scatterer
        texture and noise). None keeps the current renderer (a new subject's is seeded with
        ``seed``); another value than the current one's rebuilds it (~0.4 s). A process that
        reuses one environment across jobs passes it, so that an episode's images depend on
        its job alone and not on which jobs the process ran before.
        """
        if not isinstance(subject, Subject):
            raise ValueError(f"subject must be an ultrahit.anatomy.Subject, got {type(subject).__name__}")
        rng = np.random.default_rng(seed)
        if self._subject is None or subject.fingerprint() != self._subject.fingerprint():
            # The old world goes before the new one is built: beside it, the peak would hold two
            # (~110 MB more: an anatomy, its renderer and physics). Until the build succeeds the
            # environment has no subject.
            self._subject, self.anatomy, self.robot, self.renderer = None, None, None, None
            self.anatomy = subject.anatomy()
            self.robot = SimRobot(self.anatomy.skin_capsules(), config=self.config.sim_config())
            self.renderer = UltrasoundRenderer(self.anatomy, self.config.probe,
                                               seed=seed if render_seed is None else render_seed)
            self._T_wp0 = self.robot.T_world_patient.copy()
            self._targets = {1: standard_views(self.anatomy)["bifurcation_transverse"],
                             2: ica_target_view(self.anatomy, self.config.scoring)}
        elif render_seed is not None and render_seed != self.renderer.seed:
            self._subject, self.renderer = None, None  # (likewise: one renderer's buffers at a time)
            self.renderer = UltrasoundRenderer(self.anatomy, self.config.probe, seed=render_seed)
        self._subject = subject
        # A kept renderer restarts its noise cycle, so an episode's images are a function of
        # (subject, renderer seed, start, motion, seed) alone: a worker process that reuses its
        # environment gives the same scan whatever it ran before (Table I, generation, DAgger).
        self.renderer.restart()
        if isinstance(start, str):
            T_pp = start_pose(self.anatomy, start, rng)
            self.start_kind = start
        else:
            T_pp = np.asarray(start, dtype=float)
            if T_pp.shape != (4, 4) or not np.all(np.isfinite(T_pp)):
                raise ValueError(f"start must be one of {list(START_KINDS)} or a finite 4x4 T_patient_probe")
            self.start_kind = "pose"
        if motion is None or motion == "still":
            self.motion = MotionSchedule.still()
        elif motion == "moderate":
            self.motion = MotionSchedule.moderate(rng)
        elif isinstance(motion, MotionSchedule):
            self.motion = motion
        else:
            raise ValueError(f"motion must be None, 'still', 'moderate' or a MotionSchedule, got {motion!r}")
        robot = self.robot
        robot.set_patient_pose(self._T_wp0)
        self._T_wp = self._T_wp0.copy()
        # Equilibrium pressed into the skin far enough for the requested force at the
        # impedance's translational stiffness (the skin's own compliance adds a few mm).
        k = self.config.sim.impedance.translational_stiffness
        press = self.config.press_force_n / k + 0.002
        T_eq = T_pp.copy()
        T_eq[:3, 3] += T_pp[:3, 2] * press
        robot.reset(self._T_wp0 @ T_eq)
        self.start_pose_patient = T_pp
        self.t = 0.0
        self.stage = 1
        self.steps = 0
        self.stage_steps = 0
        self.stage_start = {1: 0}
        self.passed_ica = False
        self.last_action: str | None = None
        self._motion_state: list[list[Any]] = []  # [event, fraction applied, start time]
        self._fired: set[int] = set()
        self.trace: list[dict[str, Any]] = []
        self._done = False
        self._pending_ticks = 0
        self._pending_action = None
        self.abort_reason: str | None = None
        return self._observe(force_trace=None)

    @property
    def done(self) -> bool:
        return self._done

    def step(self, action: str | int) -> tuple[dict, dict]:
        """Execute one decision: a motion action for one decision period, or 'stop'."""
        stopped = self.begin_step(action)
        if stopped is not None:
            return stopped
        self.advance(self._pending_ticks)
        return self.finish_step()

    # The three calls below let a real-time driver (the console's simulation thread) pace one
    # decision over wall-clock time: begin_step, advance in small chunks, finish_step.
    def begin_step(self, action: str | int) -> tuple[dict, dict] | None:
        """Start a decision. 'stop' completes at once and returns ``(obs, info)``; a motion
        action shifts the impedance equilibrium and returns None (then ``advance``)."""
        if self._done:
            raise RuntimeError("episode is over; call reset() first")
        if self._pending_ticks:
            raise RuntimeError("a decision is still executing; advance() and finish_step() it first")
        if isinstance(action, str) and action.strip().lower() in (STOP, "x"):
            return self._stop()
        act = get_action(action)  # ValueError lists the valid actions
        self._update_motion()
        self._pending_action = act
        self._pending_report = self.robot.begin_action(act)
        self._pending_ticks = max(1, int(round(self.config.decision_period_s / self.robot.dt)))
        self._period_t = 0.0
        self._force_log: list[float] = []
        return None

    @property
    def executing(self) -> bool:
        """True while a decision's period has ticks left to run."""
        return self._pending_ticks > 0

    def advance(self, n_ticks: int) -> int:
        """Run up to ``n_ticks`` control ticks (1 kHz) of the decision in progress; returns
        the ticks still left."""
        chunk = 10
        n = min(int(n_ticks), self._pending_ticks)
        t0 = _time.perf_counter()
        while n > 0:
            c = min(chunk, n)
            self._motion_chunk(self._period_t)
            self.robot.step(c)
            self._period_t += c * self.robot.dt
            self._pending_ticks -= c
            n -= c
            self._force_log.append(self.robot.contact_force())
        self.timing["physics_control_s"] += _time.perf_counter() - t0
        return self._pending_ticks

    def hold(self, n_ticks: int) -> None:
        """Run ``n_ticks`` control ticks between decisions, the probe held at its equilibrium.

        What the real robot does while an operator or a slow policy decides: physics and the
        1 kHz controller keep running, the scan clock (decisions x period) does not. Also
        allowed after the episode ended. RuntimeError while a decision is executing.
        """
        if self._pending_ticks:
            raise RuntimeError("a decision is executing; advance() it instead of holding")
        t0 = _time.perf_counter()
        self.robot.step(int(n_ticks))
        self.timing["physics_control_s"] += _time.perf_counter() - t0

    def finish_step(self) -> tuple[dict, dict]:
        """Complete the decision whose period has run: observation, scores, bookkeeping."""
        if self._pending_ticks:
            raise RuntimeError(f"decision still executing ({self._pending_ticks} ticks left)")
        if self._pending_action is None:
            raise RuntimeError("no decision in progress; call begin_step() first")
        act, rep = self._pending_action, self._pending_report
        self._pending_action = None
        self.t += self.config.decision_period_s
        self.steps += 1
        self.stage_steps += 1
        self.last_action = act.name
        obs, info = self._observe(force_trace=np.array(self._force_log), clipped=rep.clipped)
        if self.t >= self.config.max_scan_time_s and not self._done:
            self._done = True
            info.update(done=True, truncated=True, reason="timeout")
        return obs, info

    def abort(self, reason: str = "aborted") -> None:
        """End the episode now (emergency stop, operator abort); the robot is not moved."""
        self._pending_ticks = 0
        self._pending_action = None
        self._done = True
        self.abort_reason = reason

    def render_live(self):
        """A B-mode frame of the current probe pose and force (display between decisions)."""
        T_pp = self.probe_pose_patient()
        return self.renderer.render(T_pp, force_n=max(float(self.robot.contact_force()), 0.0))

    def _stop(self) -> tuple[dict, dict]:
        self.last_action = STOP
        if self.stage == 1:
            self.stage, self.stage_steps = 2, 0
            self.stage_start[2] = self.steps
            return self._observe(force_trace=None)
        self._done = True
        obs, info = self._observe(force_trace=None)
        info.update(done=True, truncated=False, reason="stopped")
        return obs, info

    # --- patient motion ------------------------------------------------------------------
    def _update_motion(self) -> None:
        for i, ev in enumerate(self.motion.events):
            if i not in self._fired and ev.stage == self.stage and self.stage_steps >= ev.after_steps:
                self._fired.add(i)
                self._motion_state.append([ev, 0.0, self.t])

    def _motion_chunk(self, t_in_period: float) -> None:
        """Called by the robot between control chunks: move the neck along active motions."""
        if not self._motion_state:
            return
        D = np.eye(4)
        now = self.t + t_in_period
        for st in self._motion_state:
            ev, _, t_start = st
            st[1] = min(1.0, (now - t_start) / ev.duration_s)
            D = D @ ev.transform(st[1])
        self._T_wp = self._T_wp0 @ D
        self.robot.set_patient_pose(self._T_wp)

    # --- observation ---------------------------------------------------------------------
    def probe_pose_patient(self) -> np.ndarray:
        return np.linalg.inv(self._T_wp) @ self.robot.probe_pose()

    def _observe(self, force_trace: np.ndarray | None, clipped: bool = False) -> tuple[dict, dict]:
        robot = self.robot
        T_pp = self.probe_pose_patient()
        ft = robot.ft_reading()
        force = float(robot.contact_force())
        total = robot.total_force()
        frame = None
        t0 = _time.perf_counter()
        if self.config.render:
            frame = self.renderer.render(T_pp, force_n=max(force, 0.0))
        t1 = _time.perf_counter()
        in_contact = frame.contact_fraction > 0.25 if frame is not None else force > 0.3
        scores = score_view(self.anatomy, T_pp, self.config.scoring, in_contact=in_contact)
        self.timing["render_s"] += t1 - t0
        self.timing["scoring_s"] += _time.perf_counter() - t1
        if self.stage == 2 and scores.ica_longitudinal:
            self.passed_ica = True
        obs = {
            "image": frame.image if frame is not None else None,
            "force_torque": ft.astype(np.float32),
            "pose": pose_to_vec(robot.probe_pose()).astype(np.float32),
            "time": float(self.t),
            "stage": int(self.stage),
            # What the F/T sensor reads of the patient: face + housing, normal + friction (N).
            "total_force_n": total,
        }
        info = {
            "stage": int(self.stage),
            "step": int(self.steps),
            "scores": {"stage1": scores.stage1, "stage2": scores.stage2},
            "view": scores,
            "vessels_in_view": scores.vessels_in_view,
            "lost": scores.lost,
            "mistargeted": scores.mistargeted,
            "passed_ica": self.passed_ica,
            "pose_error": {s: pose_error(T_pp, T) for s, T in self._targets.items()},
            "T_patient_probe": T_pp,
            "T_world_patient": self._T_wp.copy(),
            "contact_force_n": force,
            "total_force_n": total,
            "contact_fraction": frame.contact_fraction if frame is not None else float(in_contact),
            "labels": frame.labels if frame is not None else None,
            "force_trace": force_trace,
            "workspace_clipped": bool(clipped),
            "done": self._done,
            "truncated": False,
            "reason": None,
        }
        self.trace.append({"t": self.t, "stage": self.stage, "action": self.last_action,
                           "T_patient_probe": T_pp, "force_n": force, "total_force_n": total, "stage1": scores.stage1,
                           "stage2": scores.stage2, "force_trace": force_trace})
        return obs, info

    def episode_summary(self, final_info: dict) -> dict[str, Any]:
        """Paper metrics of the scan that just ended (Final-ICA, Pass-ICA, time, steps)."""
        v = final_info["view"]
        return {
            "final_ica": bool(final_info["stage"] == 2 and v.ica_longitudinal
                              and final_info.get("reason") == "stopped"),
            "pass_ica": bool(self.passed_ica),
            "scan_time_s": float(self.t),
            "steps": int(self.steps),
            "stage2_start_step": self.stage_start.get(2),
            "reason": final_info.get("reason"),
            "mistargeted": v.mistargeted,
        }
