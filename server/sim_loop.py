"""The simulation thread: the only code that touches the robot (and so MuJoCo's data).

It runs the 1 kHz impedance control paced to the wall clock: tick ``k`` runs once the wall
clock has passed ``t0 + k * dt``, in batches of ``tick_batch`` ticks per wake-up. It renders
display frames at ``display_fps``, publishes a state snapshot at ``snapshot_hz`` and executes
decisions (teleop buttons, a policy's answers) as they come. Everything else talks to it
through :meth:`SimulationLoop.call` (one command queue) and reads :attr:`snapshot`.

The emergency stop has its own path: :meth:`emergency_stop` sets a flag and wakes the thread,
which checks the flag before *every* control tick. The hold is therefore applied before any
tick that falls due after the request: motion stops within one control period.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from typing import Any, Callable

import numpy as np

from ultrahit.core.actions import STOP
from ultrahit.env.backend import DecisionResult, SimBackend
from ultrahit.policies import Decision

from .config import ConsoleConfig
from .control import ControlLeases
from .errors import Conflict, ConsoleError, InvalidRequest, Unavailable
from .recorder import RecorderService
from .scan_run import PolicyWorker, ScanRun, build_result

# MODES is re-exported: the console and the API import it from here.
from .sim_commands import MODES, SimulationCommands  # noqa: F401
from .telemetry import RateMeter, RealTimeFactor, SignalHistory, build_snapshot, total_force

log = logging.getLogger(__name__)


class _Command:
    __slots__ = ("kind", "args", "done", "result", "error")

    def __init__(self, kind: str, args: dict[str, Any], wait: bool):
        self.kind, self.args = kind, args
        self.done = threading.Event() if wait else None
        self.result: Any = None
        self.error: BaseException | None = None


class SimulationLoop(SimulationCommands):
    """Owns the backend on one thread; see the module docstring. The command handlers
    (``_cmd_*``) are in :class:`server.sim_commands.SimulationCommands`."""

    def __init__(self, backend: SimBackend, config: ConsoleConfig, recorder: RecorderService,
                 leases: ControlLeases):
        self.backend, self.config, self.recorder, self.leases = backend, config, recorder, leases
        self.dt = backend.control_period_s
        self._queue: queue.Queue[_Command] = queue.Queue()
        self._wake = threading.Event()
        self._estop_flag = threading.Event()
        self._estop_requests: deque = deque()
        self._quit = False
        self._thread = threading.Thread(target=self._run, name="simulation", daemon=True)
        self.history = SignalHistory(int(config.plot_window_s * config.snapshot_hz) + 1)
        self.display_rate = RateMeter(2.0)
        self._rtf = RealTimeFactor(2.0)
        self.ticks = 0  # control ticks run since start (read by other threads: an int)
        self._t0 = 0.0
        self._alive_at = 0.0
        # --- state owned by the simulation thread ---------------------------------------
        self.mode = "teleop"
        self.estop: dict[str, Any] = {"latched": False}
        self.queued: str | None = None
        self.scan: ScanRun | None = None
        self.worker: PolicyWorker | None = None
        self.scans: dict[str, dict[str, Any]] = {}  # scan id -> public state (finished ones kept)
        #: The default autonomous policy and why (:class:`server.policies.AutonomyChoice`).
        self.autonomy: dict[str, Any] | None = None
        #: Called on this thread when a scan ends (the console's end-of-scan report,
        #: :meth:`server.scan_report.ScanReports.submit`): it must only hand the work on.
        self.scan_ended: Callable[[ScanRun, SimBackend], None] | None = None
        self.watchdog_hold: str | None = None
        self.last_action: str | None = None
        self.last_result: dict[str, Any] | None = None  # teleop episode summary when it ends
        self.message = "starting"
        self.dropped_ticks = 0
        #: Ticks that ran more than ``config.late_tick_s`` after they fell due, since start,
        #: and the largest lag of a tick (seconds) since the current scan started.
        self.late_ticks = 0
        self.max_tick_lag_s = 0.0
        #: The counters when the console became ready (subject loaded, 3-D scene built, API up):
        #: the snapshot reports lateness from then on, and these start-up figures beside it.
        self.startup: dict[str, Any] | None = None
        self._frame: tuple[int, np.ndarray | None] = (0, None)
        self._frame_labels: np.ndarray | None = None
        self.snapshot: dict[str, Any] = {"seq": 0, "message": "starting"}
        self._handlers: dict[str, Callable[..., Any]] = {
            "adopt": self._cmd_adopt, "set_mode": self._cmd_set_mode, "teleop": self._cmd_teleop,
            "start_scan": self._cmd_start_scan, "abort_scan": self._cmd_abort_scan,
            "policy_decision": self._cmd_policy_decision, "policy_error": self._cmd_policy_error,
            "reset_estop": self._cmd_reset_estop, "probe_pose": self._cmd_probe_pose,
            "check_motion": self._cmd_check_motion, "episode_result": self._cmd_episode_result,
            "mark_ready": self._cmd_mark_ready,
        }

    # --- other threads ---------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._quit = True
        self._wake.set()
        self._thread.join(timeout=5)
        if self.worker is not None:
            self.worker.stop()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive() and time.perf_counter() - self._alive_at < 2.0

    def call(self, kind: str, timeout: float = 5.0, **args: Any) -> Any:
        """Run a command on the simulation thread and return its result (or raise its error)."""
        if not self._thread.is_alive():
            raise Unavailable("the simulation thread is not running")
        cmd = _Command(kind, args, wait=True)
        self._queue.put(cmd)
        self._wake.set()
        assert cmd.done is not None
        if not cmd.done.wait(timeout):
            raise Unavailable(f"the simulation thread did not answer '{kind}' within {timeout:.0f} s")
        if cmd.error is not None:
            raise cmd.error
        return cmd.result

    def post(self, kind: str, args: dict[str, Any]) -> None:
        """Queue a command without waiting (policy worker)."""
        self._queue.put(_Command(kind, args, wait=False))
        self._wake.set()

    def request_estop(self, source: Any) -> dict[str, Any]:
        """Latch the emergency stop without waiting: returns the request, whose ``done`` event
        is set (and ``ack`` filled in) once the hold is applied. Never blocks, never refuses:
        any ``source`` is turned into a short string (the asyncio API waits on it without
        taking a worker thread)."""
        try:
            src = source if isinstance(source, str) else ("api" if source is None else repr(source))
        except Exception:  # a repr that fails must not stop the stop
            src = "api"
        req = {"source": src[:80] or "api", "t": time.perf_counter(), "tick": self.ticks,
               "done": threading.Event()}
        req["due"] = self._due(req["t"])
        self._estop_requests.append(req)
        self._estop_flag.set()
        self._wake.set()
        return req

    def emergency_stop(self, source: Any, timeout: float = 1.0) -> dict[str, Any]:
        """Latch the emergency stop; returns once the hold is applied (with its latency)."""
        req = self.request_estop(source)
        if not req["done"].wait(timeout):
            raise Unavailable("the emergency stop was not acknowledged within 1 s: switch the robot off")
        return req["ack"]

    def display_frame(self) -> tuple[int, np.ndarray | None]:
        return self._frame

    def display_labels(self) -> np.ndarray | None:
        """Tissue labels of the latest display frame (simulation only; may be one frame off)."""
        return self._frame_labels

    def _due(self, t: float) -> int:
        return int((t - self._t0) / self.dt) if self._t0 else 0

    # --- the thread ------------------------------------------------------------------------
    def _run(self) -> None:
        cfg, dt = self.config, self.dt
        batch = cfg.tick_batch
        render_dt, snap_dt = 1.0 / cfg.display_fps, 1.0 / cfg.snapshot_hz
        self.backend.connect()
        self._t0 = time.perf_counter()
        done = 0  # ticks since t0
        next_render = next_snap = self._t0
        self.message = "ready"
        while not self._quit:
            self._drain()
            if self._estop_flag.is_set():
                self._apply_estop()
            now = time.perf_counter()
            self._alive_at = now
            due = int((now - self._t0) / dt) - done
            if due > 0:  # how late the oldest tick due now runs (a tick may wait one batch by design)
                lag = now - (self._t0 + (done + 1) * dt)
                if lag > self.max_tick_lag_s:
                    self.max_tick_lag_s = lag
                if lag > cfg.late_tick_s:
                    self.late_ticks += min(due, int((now - cfg.late_tick_s - self._t0) / dt) - done)
            if due * dt > cfg.max_lag_s:  # overloaded: drop the debt rather than fast-forward
                skip = due - batch
                self.dropped_ticks += skip
                done += skip
                due = batch
            ready = self.backend.ready
            for _ in range(max(0, due)):
                if self._estop_flag.is_set():
                    self._apply_estop()
                res = self.backend.update(1) if ready else None
                done += 1
                self.ticks += 1
                if res is not None:
                    self._on_result(res)
            now = time.perf_counter()
            self._rtf.sample(now, (done - self.dropped_ticks) * dt)
            if ready and now >= next_render:
                self._render()
                next_render = max(next_render + render_dt, now + 0.5 * render_dt)
            if now >= next_snap:
                self._publish(done)
                next_snap = max(next_snap + snap_dt, now)
            self._watchdog()
            wait = self._t0 + (done + batch) * dt - time.perf_counter()
            if wait > 0 and self._queue.empty() and not self._estop_flag.is_set():
                self._wake.wait(wait)
            self._wake.clear()
        self.backend.disconnect()

    def _drain(self) -> None:
        while True:
            try:
                cmd = self._queue.get_nowait()
            except queue.Empty:
                return
            try:
                cmd.result = self._handlers[cmd.kind](**cmd.args)
            except ConsoleError as e:
                cmd.error = e
            except (ValueError, TypeError) as e:
                cmd.error = InvalidRequest(str(e))
            except RuntimeError as e:
                cmd.error = Conflict(str(e))
            except Exception as e:  # never let a command kill the control loop
                log.exception("command %s failed", cmd.kind)
                cmd.error = ConsoleError(f"{cmd.kind} failed: {e}")
            if cmd.done is not None:
                cmd.done.set()
            elif cmd.error is not None:
                self.message = f"{cmd.kind}: {cmd.error}"

    def _render(self) -> None:
        try:
            env = self.backend.env
            # The frame's per-pixel tissue labels place the optional vessel labels of the
            # display (simulation only); a backend without them renders the image alone.
            frame = env.render_live() if env is not None and hasattr(env, "render_live") else None
            img = frame.image if frame is not None else self.backend.render_display()
            self._frame_labels = getattr(frame, "labels", None)
        except Exception as e:  # a renderer problem must not stop the control loop
            log.exception("display render failed")
            self.message = f"display render failed: {e}"
            return
        self._frame = (self._frame[0] + 1, img)
        self.display_rate.tick()

    def _publish(self, done: int) -> None:
        b = self.backend
        if b.ready:
            obs = b.get_observation()
            # The plots run on simulation time (the scan clock stands still between decisions).
            self.history.append(done * self.dt, obs["contact_force_n"], obs["force_torque"], total_force(obs))
        else:
            obs = None
        self.snapshot = build_snapshot(self, obs, sim_time=done * self.dt, rtf=self._rtf.value())

    # --- safety -----------------------------------------------------------------------------
    def _apply_estop(self) -> None:
        self._estop_flag.clear()
        reqs = []
        while self._estop_requests:
            reqs.append(self._estop_requests.popleft())
        was_latched = self.estop["latched"]
        b = self.backend
        if not was_latched and b.ready:
            b.hold(stiffness_scale=self.config.estop_stiffness_scale)  # first: this stops motion
        t_hold, tick_hold = time.perf_counter(), self.ticks
        if not was_latched:
            scan_t = b.scan_clock_s() if b.ready else 0.0
            self.queued = None
            if self.scan is not None and self.scan.state == "running":
                self._end_scan("emergency stop")
            if b.ready:
                b.abort("emergency stop")
            if self.recorder.active:
                self.recorder.interrupt(f"emergency stop at scan time {scan_t:.1f} s")
            src = reqs[0]["source"] if reqs else "unknown"
            self.estop = {"latched": True, "source": src, "at": time.time(), "scan_time_s": round(scan_t, 3)}
            self.message = f"EMERGENCY STOP ({src}): robot holding with reduced stiffness; reset to move again"
        for i, r in enumerate(reqs):
            r["ack"] = {"latched": True, "already_latched": was_latched or i > 0,
                        "latency_ms": round((t_hold - r["t"]) * 1e3, 3),
                        "ticks_after_request": tick_hold - r["tick"],
                        "late_ticks": max(0, tick_hold - r["due"])}
            if i == 0 and not was_latched:
                self.estop.update(latency_ms=r["ack"]["latency_ms"], late_ticks=r["ack"]["late_ticks"])
        for r in reqs:  # the latched state itself, as of this ack (never a stale snapshot)
            r["ack"]["estop"] = dict(self.estop)
            r["done"].set()

    def _refuse_if_estopped(self) -> None:
        if self.estop["latched"]:
            raise Conflict("emergency stop is latched: motion commands are refused until it is reset "
                           "(POST /api/estop/reset)")

    def _watchdog(self) -> None:
        """Teleop dead-man: hold when the controlling client goes silent during a motion."""
        if self.mode != "teleop" or self.watchdog_hold or self.estop["latched"]:
            return
        if not (self.backend.executing or self.queued):
            return
        silent = self.leases.silent_for()
        if silent is None or silent > self.config.teleop_watchdog_s:
            self.backend.hold()
            self.queued = None
            who = "no client holds control" if silent is None else f"controlling client silent for {silent:.2f} s"
            self.watchdog_hold = f"watchdog hold: {who}"
            self.message = self.watchdog_hold

    # --- decisions --------------------------------------------------------------------------
    def _begin(self, action: str, decision: Decision | None = None) -> DecisionResult | None:
        """Start a decision, recording the observation it is taken on first."""
        b = self.backend
        obs, info = b.last_obs, b.last_info
        res = b.send_action(action)  # raises before anything moves for a bad action / state
        self.last_action = STOP if res is not None else b.pending_action
        if self.recorder.active and obs is not None:
            self.recorder.record(obs, info, decision or Decision(self.last_action))
        return res

    def _on_result(self, res: DecisionResult) -> None:
        run = self.scan
        if run is not None and run.state == "running":
            lost = run.note_outcome(res.info)
            if lost or res.info.get("done"):
                self._end_scan(None)
            else:
                self._ask_policy()
            return
        if self.backend.episode_done:
            self.last_result = self.backend.episode_summary()
            self.message = f"episode over: {self.last_result.get('reason') if self.last_result else ''}"
            self.queued = None
        elif self.queued and self.mode == "teleop" and not self.estop["latched"]:
            nxt, self.queued = self.queued, None
            r = self._begin(nxt)
            if r is not None:
                self._on_result(r)

    def _ask_policy(self) -> None:
        run, b = self.scan, self.backend
        if run is None or self.worker is None:
            return
        run.waiting_for_policy = True
        self.worker.request(b.last_obs, b.last_info if run.privileged else None)

    def _end_scan(self, interrupted: str | None) -> None:
        run, b = self.scan, self.backend
        if run is None or run.state != "running":
            return
        if interrupted and b.ready and not b.episode_done:
            if interrupted != "emergency stop":  # the e-stop has already held, softly
                b.hold()
            b.abort(interrupted)
        summary = b.episode_summary()
        if summary is not None and b.last_info is not None:
            run.result = build_result(run, summary, b.last_info, interrupted)
        run.state = "done" if interrupted is None else ("failed" if interrupted.startswith("policy") else "aborted")
        run.ended_wall = time.time()
        run.waiting_for_policy = False
        if self.worker is not None:
            self.worker.stop()
            self.worker = None
        if self.scan_ended is not None:
            try:
                self.scan_ended(run, b)
            except Exception:  # a report that cannot be queued must not stop the control loop
                log.exception("queueing the report of scan %s failed", run.scan_id)
        if run.record and self.recorder.active and interrupted is None and run.result is not None:
            # A scan that ran to its end is saved as it went; an interrupted one stays open for
            # the operator to save (as a failure) or discard.
            self.recorder.request_save(bool(run.result["final_ica"]), None)
        self.scans[run.scan_id] = run.public()
        self.message = (f"scan {run.scan_id} {run.state}: " +
                        ("SUCCESS" if run.result and run.result["final_ica"] else
                         f"failed ({run.result['failure'] if run.result else interrupted})"))
