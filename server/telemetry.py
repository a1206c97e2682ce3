"""Telemetry: the console's state snapshot and the time series behind its plots.

:func:`build_snapshot` makes one JSON-ready dict on the simulation thread. REST
``GET /api/state``, the WebSocket stream, the viser console and the operator page all show
this same dict, so they can never disagree. It holds the backend's observation (what a real
robot has) plus the console's bookkeeping; privileged simulator values (view scores) are not
in it. :class:`SignalHistory` keeps the force/torque plots' samples in fixed numpy rings (a
30-minute session allocates nothing per sample); :class:`RateMeter` and
:class:`RealTimeFactor` measure display fps and the real-time factor.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Callable, Protocol

import numpy as np

from ultrahit.core.actions import ROUTINE
from ultrahit.env.scan_env import pose_to_vec

from .subjects import public_subject_id

#: Columns of the force/torque history: contact normal force, then the F/T wrench, then the
#: total contact force (the norm of all contact forces; see :func:`total_force`).
HISTORY_COLUMNS = ("contact_n", "fx", "fy", "fz", "tx", "ty", "tz", "total_n")


def total_force(obs: dict[str, Any]) -> float:
    """Total contact force (N) of an observation: ``obs["total_force_n"]`` where the robot
    reports it, else the norm of the F/T sensor's force ``force_torque[:3]`` (the same
    quantity measured at the wrist), so the real value takes over as soon as it is there."""
    v = obs.get("total_force_n")
    if v is not None:
        return float(v)
    return float(np.linalg.norm(np.asarray(obs["force_torque"], dtype=float)[:3]))


class SnapshotSource(Protocol):
    """What :func:`build_snapshot` reads (the simulation loop). A protocol, so that this
    module does not import :mod:`server.sim_loop`, which imports it."""

    backend: Any
    snapshot: dict[str, Any]
    ticks: int
    dropped_ticks: int
    mode: str
    estop: dict[str, Any]
    message: str
    display_rate: "RateMeter"
    leases: Any
    recorder: Any
    watchdog_hold: str | None
    scan: Any
    last_result: dict[str, Any] | None
    last_action: str | None
    queued: str | None
    display_frame: Callable[[], tuple[int, Any]]


class SignalHistory:
    """The last ``capacity`` samples of time + :data:`HISTORY_COLUMNS`."""

    def __init__(self, capacity: int):
        if capacity < 2:
            raise ValueError(f"history capacity must be >= 2 samples, got {capacity}")
        self.capacity = int(capacity)
        self._t = np.zeros(self.capacity)
        self._v = np.zeros((self.capacity, len(HISTORY_COLUMNS)))
        self._n = 0  # samples ever appended
        self._lock = threading.Lock()

    def append(self, t: float, contact_n: float, wrench: np.ndarray, total_n: float | None = None) -> None:
        """One sample; ``total_n`` defaults to the norm of the wrench's force."""
        with self._lock:
            i = self._n % self.capacity
            self._t[i] = t
            self._v[i, 0] = contact_n
            self._v[i, 1:7] = wrench
            self._v[i, 7] = float(np.linalg.norm(wrench[:3])) if total_n is None else total_n
            self._n += 1

    def clear(self) -> None:
        with self._lock:
            self._n = 0

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        """``(t, values)`` oldest first; copies."""
        with self._lock:
            n = min(self._n, self.capacity)
            if self._n <= self.capacity:
                return self._t[:n].copy(), self._v[:n].copy()
            i = self._n % self.capacity
            return (np.concatenate([self._t[i:], self._t[:i]]),
                    np.concatenate([self._v[i:], self._v[:i]]))


class RateMeter:
    """Events per second over a sliding window (display fps, message rate)."""

    def __init__(self, window_s: float = 2.0):
        self.window_s = window_s
        self._times: deque[float] = deque()
        self._lock = threading.Lock()

    def tick(self, now: float | None = None) -> None:
        now = time.perf_counter() if now is None else now
        with self._lock:
            self._times.append(now)
            while self._times and now - self._times[0] > self.window_s:
                self._times.popleft()

    def rate(self, now: float | None = None) -> float:
        now = time.perf_counter() if now is None else now
        with self._lock:
            while self._times and now - self._times[0] > self.window_s:
                self._times.popleft()
            if len(self._times) < 2:
                return 0.0
            span = max(now - self._times[0], 1e-9)
            return (len(self._times) - 1) / span if span > 0 else 0.0


class RealTimeFactor:
    """Simulated seconds per wall second over a sliding window."""

    def __init__(self, window_s: float = 2.0):
        self.window_s = window_s
        self._samples: deque[tuple[float, float]] = deque()

    def sample(self, wall: float, sim: float) -> None:
        self._samples.append((wall, sim))
        while len(self._samples) > 2 and wall - self._samples[0][0] > self.window_s:
            self._samples.popleft()

    def value(self) -> float:
        if len(self._samples) < 2:
            return 0.0
        (w0, s0), (w1, s1) = self._samples[0], self._samples[-1]
        return (s1 - s0) / (w1 - w0) if w1 > w0 else 0.0


def _r(v: Any, nd: int = 5) -> Any:
    if isinstance(v, np.ndarray):
        return [round(float(x), nd) for x in v.ravel()]
    return round(float(v), nd)


def build_snapshot(loop: SnapshotSource, obs: dict[str, Any] | None, sim_time: float, rtf: float) -> dict[str, Any]:
    """The current state; called on the simulation thread only."""
    b = loop.backend
    prev = loop.snapshot.get("seq", 0)
    snap: dict[str, Any] = {
        "seq": prev + 1,
        "wall_time": time.time(),
        "tick": loop.ticks,
        "sim_time_s": round(sim_time, 3),
        "rtf": round(rtf, 3),
        # Since the console became ready; what start-up cost is in "startup".
        "dropped_ticks": loop.dropped_ticks - (getattr(loop, "startup", None) or {}).get("dropped_ticks", 0),
        "late_ticks": getattr(loop, "late_ticks", 0) - (getattr(loop, "startup", None) or {}).get("late_ticks", 0),
        "startup": getattr(loop, "startup", None),
        "max_tick_lag_ms": round(1e3 * getattr(loop, "max_tick_lag_s", 0.0), 2),
        "mode": loop.mode,
        "estop": dict(loop.estop),
        "message": loop.message,
        "display": {"frame": loop.display_frame()[0], "fps": round(loop.display_rate.rate(), 1)},
        "control": loop.leases.public(),
        "recording": loop.recorder.state(),
        "watchdog": loop.watchdog_hold,
        "autonomy": getattr(loop, "autonomy", None),
    }
    if loop.estop.get("latched") is False and "last" in loop.estop:
        snap["estop"] = {"latched": False, "last": loop.estop["last"]}
    if obs is None or b.spec is None or b.env is None:
        snap["robot"] = None
        snap["episode"] = {"state": "none"}
        snap["action"] = {"current": None, "progress": 0.0, "last": None, "queued": None}
        snap["gate"] = None
        snap["scan"] = None
        snap["decision"] = None
        return snap
    env = b.env
    imp = b.env_config.sim.impedance
    stage = int(obs["stage"])
    run = loop.scan
    running = run is not None and run.state == "running"
    if b.episode_done:
        ep_state = "done"
    elif b.executing or running:
        ep_state = "running"
    else:
        ep_state = "ready"
    info = b.last_info or {}
    poses = b.world_poses()
    snap["robot"] = {
        "pose": _r(obs["pose"]),
        "patient_pose": _r(pose_to_vec(poses["patient"])),
        "commanded": _r(pose_to_vec(poses["target"])),  # the impedance equilibrium target
        "force_torque": _r(obs["force_torque"], 4),
        "contact_force_n": _r(obs["contact_force_n"], 3),
        "total_force_n": _r(total_force(obs), 3),
        "q": _r(obs["q"]),
        "stiffness_scale": _r(b.stiffness_scale(), 3),
        "safe_force_n": float(imp.safe_force_n),
        "workspace_clipped": bool(info.get("workspace_clipped", False)),
    }
    snap["episode"] = {
        "state": ep_state, "subject_id": public_subject_id(b.spec.subject.subject_id), "start": b.spec.start_label,
        "motion": b.spec.motion or "still", "seed": int(b.spec.seed), "stage": stage,
        "steps": int(env.steps), "scan_time_s": round(b.scan_clock_s(), 2),
        "done": bool(b.episode_done), "reason": env.abort_reason or info.get("reason"),
        "result": loop.last_result if not running else None,
    }
    cur = b.pending_action
    snap["action"] = {"current": cur, "progress": round(b.decision_progress(), 3), "last": loop.last_action,
                      "queued": loop.queued, "routine": ROUTINE.get(stage)}
    # The gate is the policy's (a gated/hierarchical policy says so in its decisions).
    gate = run.last_gate if run is not None else None
    snap["gate"] = None if gate is None else ("corrective" if gate else "routine")
    snap["scan"] = run.public() if run is not None else None
    # What the policy's last decision carried (learned: gate / corrector / stop probabilities).
    snap["decision"] = run.last_view if run is not None else None
    return snap
