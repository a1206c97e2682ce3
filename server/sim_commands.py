"""The console's commands: the ``_cmd_*`` handlers that :class:`server.sim_loop.SimulationLoop`
runs on the simulation thread, one per command kind of :meth:`SimulationLoop.call`.

:class:`SimulationCommands` is a mixin of ``SimulationLoop`` and holds nothing of its own: the
handlers read and change the loop's state (annotated below) and use its decision, scan and
safety methods (``_begin``, ``_on_result``, ``_ask_policy``, ``_end_scan``,
``_refuse_if_estopped``, ``post``). They are kept apart from the loop so that the 1 kHz thread,
the emergency stop and the watchdog read on their own; they run between ticks (``_drain``),
never during one.
"""
from __future__ import annotations

from typing import Any, Callable

from ultrahit.env.backend import EpisodeSpec, SimBackend
from ultrahit.policies import Decision

from .errors import Conflict, InvalidRequest
from .scan_run import PolicyWorker, ScanRun
from .subjects import public_subject_id
from .telemetry import SignalHistory

MODES = ("teleop", "autonomous")


class SimulationCommands:
    """The ``_cmd_*`` handlers of :class:`server.sim_loop.SimulationLoop` (simulation thread only)."""

    # The loop's state the handlers use (set in SimulationLoop.__init__; annotations only).
    backend: SimBackend
    history: SignalHistory
    mode: str
    estop: dict[str, Any]
    queued: str | None
    scan: ScanRun | None
    worker: PolicyWorker | None
    scans: dict[str, dict[str, Any]]
    watchdog_hold: str | None
    last_action: str | None
    last_result: dict[str, Any] | None
    message: str
    max_tick_lag_s: float
    ticks: int
    late_ticks: int
    dropped_ticks: int
    startup: dict[str, Any] | None

    def _cmd_check_motion(self, purpose: str = "motion") -> dict[str, Any]:
        """Fail fast, before an expensive preparation, when motion would be refused."""
        self._refuse_if_estopped()
        if self.scan is not None and self.scan.state == "running":
            raise Conflict(f"an autonomous scan ({self.scan.scan_id}) is running: abort it first")
        return {"mode": self.mode}

    def _cmd_adopt(self, spec: EpisodeSpec, prepared: Any) -> dict[str, Any]:
        self._cmd_check_motion()
        self.backend.adopt(spec, prepared)
        self.queued, self.watchdog_hold, self.last_result, self.last_action = None, None, None, None
        self.history.clear()
        sid = public_subject_id(spec.subject.subject_id)
        self.message = f"episode ready: {sid}, {spec.start_label} start"
        return {"subject_id": sid, "start": spec.start_label}

    def _cmd_set_mode(self, mode: str) -> dict[str, Any]:
        if mode not in MODES:
            raise InvalidRequest(f"unknown mode {mode!r}; choose one of {list(MODES)}")
        if mode == self.mode:
            return {"mode": mode}
        if self.estop["latched"]:
            raise Conflict("emergency stop is latched: the mode cannot change until it is reset "
                           "(POST /api/estop/reset)")
        if self.scan is not None and self.scan.state == "running":
            raise Conflict("an autonomous scan is running: abort it before changing mode")
        if self.backend.executing:
            self.backend.hold()
        self.mode, self.queued = mode, None
        self.message = f"mode: {mode}"
        return {"mode": mode}

    def _cmd_teleop(self, action: str) -> dict[str, Any]:
        self._refuse_if_estopped()
        if self.mode != "teleop":
            raise Conflict(f"the console is in {self.mode} mode: switch to teleop to move the probe by hand")
        b = self.backend
        if not b.ready or b.episode_done:
            raise Conflict("no scan in progress: start a new episode (reset or start recording) first")
        self.watchdog_hold = None
        if b.executing:
            if self.queued is not None:
                raise Conflict(f"busy: {b.pending_action} is executing and {self.queued} is queued")
            self.queued = action
            return {"status": "queued", "action": action}
        res = self._begin(action)
        if res is not None:
            self._on_result(res)
        return {"status": "done" if res is not None else "started", "action": self.last_action,
                "stage": int(b.env.stage) if b.env else None, "episode_done": b.episode_done}

    def _cmd_start_scan(self, run: ScanRun, spec: EpisodeSpec, prepared: Any, policy: Any,
                        context_extra: dict[str, Any],
                        on_exit: Callable[[Any], None] | None = None) -> dict[str, Any]:
        self._cmd_check_motion()
        if self.mode != "autonomous":
            raise Conflict("switch the console to autonomous mode to start a scan")
        self.backend.adopt(spec, prepared)
        self.queued, self.watchdog_hold, self.last_result = None, None, None
        self.history.clear()
        ctx = {"anatomy": self.backend.anatomy, "seed": int(spec.seed), "subject_id": spec.subject.subject_id,
               "start": spec.start_label, **context_extra}
        self.scan = run
        self.max_tick_lag_s = 0.0
        self.worker = PolicyWorker(policy, ctx, run.scan_id, self.post, on_exit)
        self.scans[run.scan_id] = run.public()
        self._ask_policy()
        self.message = f"scan {run.scan_id} running: {run.policy_name} on {public_subject_id(spec.subject.subject_id)}"
        return run.public()

    def _cmd_abort_scan(self) -> dict[str, Any]:
        run = self.scan
        if run is None or run.state != "running":
            raise Conflict("no autonomous scan is running")
        self._end_scan("operator abort")
        return run.public()

    def _cmd_policy_decision(self, scan_id: str, decision: Decision, wait_ms: float | None = None) -> None:
        run = self.scan
        if run is None or run.scan_id != scan_id or run.state != "running" or self.estop["latched"]:
            return  # a late answer for a scan that has ended
        run.waiting_for_policy = False
        b = self.backend
        try:
            stage = int(b.last_obs["stage"])
            run.note_decision(decision, stage, wait_ms, b.last_obs, b.last_info)
            res = self._begin(decision.action, decision)
        except (ValueError, RuntimeError) as e:
            self._end_scan(f"policy error: {e}")
            return
        if res is not None:
            self._on_result(res)

    def _cmd_policy_error(self, scan_id: str, error: str) -> None:
        if self.scan is not None and self.scan.scan_id == scan_id and self.scan.state == "running":
            self.scan.error = error
            self._end_scan(f"policy error: {error}")

    def _cmd_reset_estop(self) -> dict[str, Any]:
        if not self.estop["latched"]:
            raise Conflict("the emergency stop is not latched")
        if self.backend.ready:
            self.backend.hold()
            self.backend.restore_stiffness()
        self.estop = {"latched": False, "last": self.estop}
        self.message = "emergency stop reset: start a new episode (or continue from here) to move again"
        return {"latched": False}

    def _cmd_probe_pose(self) -> dict[str, Any]:
        b = self.backend
        if not b.ready or b.spec is None:
            raise Conflict("no episode is loaded")
        return {"T_patient_probe": b.env.probe_pose_patient(), "subject": b.spec.subject}

    def _cmd_episode_result(self) -> dict[str, Any]:
        b = self.backend
        if not b.ready or b.env is None:
            return {"done": False, "reason": None, "result": None}
        reason = b.env.abort_reason or (b.last_info or {}).get("reason")
        return {"done": b.episode_done, "reason": reason, "result": self.last_result}

    def _cmd_mark_ready(self) -> dict[str, Any]:
        """The console is ready: keep the start-up lateness (loading the subject, building the
        3-D scene, compiling kernels, before the REST API is up) apart from operation's."""
        self.startup = {"late_ticks": self.late_ticks, "dropped_ticks": self.dropped_ticks, "ticks": self.ticks}
        self.max_tick_lag_s = 0.0
        return dict(self.startup)
