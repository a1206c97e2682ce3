"""The console's services behind one object, shared by the REST API and the viser console.

Subjects named over the network resolve through :class:`~server.subjects.SubjectCatalog`.

:class:`ConsoleService` checks who is asking (token, control lease), validates values, does
the slow preparation of a new episode on the caller's thread, and hands everything that
touches the robot to the simulation thread as a command. Errors are
:class:`~server.errors.ConsoleError` subclasses carrying their HTTP status.
"""
from __future__ import annotations

import itertools
import json
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any

from ultrahit.anatomy import ANATOMY_CACHE, AnatomyCacheConfig, Population
from ultrahit.core.actions import get_action
from ultrahit.env import EnvConfig
from ultrahit.env.backend import EpisodeSpec, SimBackend

from .config import ConsoleConfig
from .control import ControlLeases, Lease, check_token
from .errors import Conflict, ConsoleError, InvalidRequest, NotFound, Unavailable
from .heap import return_freed_memory
from .policies import AutonomyChoice, PolicyPool, choose_default
from .recorder import RecorderService
from .replay import ReplayLibrary
from .scan_report import ScanReports
from .scan_run import ScanRun
from .sim_loop import MODES, SimulationLoop
from .subjects import SubjectCatalog, public_subject_id
from .timeline import ScanTimeline, gate_threshold, stop_thresholds
from .trial_jobs import TrialManager, TrialSpec

log = logging.getLogger(__name__)

START_CONDITIONS = ("good", "poor", "here")
MOTIONS = ("still", "moderate")


class ConsoleService:
    """Everything ``ultrahit serve`` runs, minus the two web servers."""

    def __init__(self, config: ConsoleConfig | None = None, env_config: EnvConfig | None = None):
        self.config, self.token_generated = (config or ConsoleConfig()).resolved()
        cfg = self.config
        # First, before the simulator is built: a bad --policy / --run fails fast (ValueError).
        self.env_config = env_config or EnvConfig()
        size = self.env_config.probe.image_size
        # evaluate_all: the pages show every head at every decision
        self.policies = PolicyPool(cfg.run, evaluate_all=True, image_size=size, backend=cfg.backend)
        self.autonomy: AutonomyChoice = choose_default(self.policies, cfg.policy, cfg.run)
        log.info("autonomous policy: %s (%s)", self.autonomy.policy, self.autonomy.reason)
        self.catalog = SubjectCatalog(Population(seed=cfg.population_seed, size=cfg.population_size))
        self.backend = SimBackend(self.env_config, cfg.estop_stiffness_scale)
        self.leases = ControlLeases(cfg.lease_timeout_s)
        self.recorder = RecorderService(cfg.dataset_root, fps=1.0 / self.env_config.decision_period_s)
        #: Saved episodes read back for replay (REST and the viser replay tab; never the tick path).
        self.replay = ReplayLibrary(cfg.dataset_root)
        self.loop = SimulationLoop(self.backend, cfg, self.recorder, self.leases)
        self.loop.autonomy = self.autonomy.public()
        #: Each autonomous scan's report, written on its own thread when the scan ends.
        self.reports = ScanReports(cfg.reports_dir)
        self.loop.scan_ended = self.reports.submit
        self.trials = TrialManager(self.catalog, self.env_config, max_scans=cfg.max_trial_scans,
                                   pool=PolicyPool(cfg.run, image_size=size, backend=cfg.backend))
        self._prep_lock = threading.Lock()
        self._scan_ids = itertools.count(1)
        self.started_at = time.time()
        #: The viser console's port once it listens (its pages may open the API's WebSockets).
        self.viser_port: int | None = None
        self._anatomy_cache_before: AnatomyCacheConfig | None = None

    # --- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        # The simulation thread must win the interpreter quickly when it wakes (default 5 ms
        # would let a busy thread delay a control batch by that much).
        sys.setswitchinterval(0.0005)
        # Every subject the console loads (episodes, scans, trial batches) builds its anatomy
        # through the library's one cache; bounding it bounds the console over a day of subjects.
        self._anatomy_cache_before = ANATOMY_CACHE.configure(AnatomyCacheConfig(self.config.subjects_kept))
        self.loop.start()
        try:
            self.reset_episode(self.config.default_subject, "good", "still", 0, _internal=True)
        except ConsoleError as e:
            self.stop()
            raise ValueError(f"cannot load the start subject {self.config.default_subject!r}: {e.message}") from None

    def stop(self) -> None:
        self.leases.revoke()
        self.trials.shutdown()
        self.loop.stop()
        self.reports.close()
        self.recorder.close()
        if self._anatomy_cache_before is not None:
            ANATOMY_CACHE.configure(self._anatomy_cache_before)
            self._anatomy_cache_before = None

    # --- who is asking ---------------------------------------------------------------------
    def check_token(self, token: str | None) -> None:
        check_token(self.config.token or "", token)

    def authorize(self, token: str | None, lease_id: str | None) -> Lease:
        """Token, then the control lease (renewed). Motion and recording commands call this."""
        self.check_token(token)
        return self.leases.check(lease_id)

    def acquire_control(self, token: str | None, client: str, force: bool = False,
                        lease_id: str | None = None) -> dict[str, Any]:
        """Take the control lease; ``lease_id`` (the caller's current lease, if any) renews it."""
        self.check_token(token)
        lease = self.leases.acquire(client, force=force, lease_id=lease_id)
        return {"lease_id": lease.lease_id, "holder": lease.holder, "timeout_s": self.leases.timeout_s,
                "watchdog_s": self.config.teleop_watchdog_s}

    # --- state -----------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return self.loop.snapshot

    def health(self) -> dict[str, Any]:
        snap = self.loop.snapshot
        alive = self.loop.alive
        return {"status": "ok" if alive else "simulation stopped",
                "uptime_s": round(time.time() - self.started_at, 1), "simulation_alive": alive,
                "rtf": snap.get("rtf"), "estop_latched": snap.get("estop", {}).get("latched"),
                "display_fps": snap.get("display", {}).get("fps"), "backend": self.backend.name,
                "viser_port": self.config.viser_port if self.config.viser else None}

    # --- validation helpers --------------------------------------------------------------------
    @staticmethod
    def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
        if value not in choices:
            raise InvalidRequest(f"unknown {name} {value!r}; choose one of {list(choices)}")
        return value

    def _spec(self, subject: str, start: str, motion: str, seed: int) -> EpisodeSpec:
        self._check_choice("start condition", start, START_CONDITIONS)
        self._check_choice("motion", motion, MOTIONS)
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**31:
            raise InvalidRequest(f"seed must be an integer in [0, 2^31), got {seed!r}")
        subj = self.catalog.resolve(subject)
        start_arg: Any = start
        if start == "here":
            cur = self.loop.call("probe_pose")
            if cur["subject"].fingerprint() != subj.fingerprint():
                raise InvalidRequest(f"start 'here' continues the current subject "
                                     f"({public_subject_id(cur['subject'].subject_id)}); "
                                     f"choose 'good' or 'poor' for {public_subject_id(subj.subject_id)}")
            start_arg = cur["T_patient_probe"]
        return EpisodeSpec(subj, start_arg, None if motion == "still" else motion, int(seed))

    def _prepare(self, spec: EpisodeSpec) -> Any:
        """Build the new episode's environment here (not on the simulation thread)."""
        try:
            return self.backend.prepare(spec)
        except ValueError as e:
            raise InvalidRequest(str(e)) from None

    # --- episode / teleop --------------------------------------------------------------------
    def reset_episode(self, subject: str, start: str = "good", motion: str = "still", seed: int = 0,
                      _internal: bool = False) -> dict[str, Any]:
        """Place the probe at a start condition for a subject (a motion: the probe jumps there)."""
        if self.recorder.active and not _internal:
            raise Conflict("a recording is in progress: save or discard it before starting a new episode")
        if not self._prep_lock.acquire(blocking=False):
            raise Conflict("another episode is being prepared; try again in a moment")
        try:
            spec = self._spec(subject, start, motion, seed)
            self.loop.call("check_motion")
            prepared = self._prepare(spec)
            out = self.loop.call("adopt", spec=spec, prepared=prepared)
            return_freed_memory()  # the previous episode's world was freed as this one was adopted
            return out
        finally:
            self._prep_lock.release()

    def set_mode(self, mode: str) -> dict[str, Any]:
        self._check_choice("mode", mode, MODES)
        return self.loop.call("set_mode", mode=mode)

    def teleop(self, action: str) -> dict[str, Any]:
        """One teleop action by name or UltraBot key, or 'stop' / 'x' to end the stage."""
        if not isinstance(action, str):
            raise InvalidRequest("action must be a string: an action name, an UltraBot key or 'stop'")
        a = action.strip().lower()
        if a not in ("stop", "x"):
            a = get_action(a).name  # ValueError (-> 422) lists the valid actions
        else:
            a = "stop"
        return self.loop.call("teleop", action=a)

    def wait_idle(self, timeout: float = 3.0) -> dict[str, Any]:
        """Block until no teleop decision is executing or queued (for ``wait=true`` calls)."""
        t_call = time.time()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            snap = self.loop.snapshot
            act = snap.get("action") or {}
            # Only a snapshot taken after the call can say the robot is idle.
            if snap.get("wall_time", 0) > t_call and not act.get("current") and not act.get("queued"):
                return snap
            time.sleep(0.01)
        return self.loop.snapshot

    # --- recordings ----------------------------------------------------------------------------
    def start_recording(self, subject: str, start: str, motion: str, seed: int, operator: str, notes: str = "",
                        split: str | None = None) -> dict[str, Any]:
        if not operator or not operator.strip():
            raise InvalidRequest("operator must be the name of the person recording")
        if self.recorder.active:
            raise Conflict("an episode is already being recorded: save or discard it first")
        if not self._prep_lock.acquire(blocking=False):
            raise Conflict("another episode is being prepared; try again in a moment")
        try:
            spec = self._spec(subject, start, motion, seed)
            self.loop.call("check_motion")
            split = split or self.catalog.split_of(subject)
            prepared = self._prepare(spec)
            motion_json = json.dumps({"motion": spec.motion or "still", "seed": spec.seed})
            ep = self.recorder.start(spec.subject, spec.start_label, motion_json, operator.strip(), split, notes)
            try:
                self.loop.call("adopt", spec=spec, prepared=prepared)
            except Exception:
                self.recorder.discard()
                raise
            return_freed_memory()
            return {"episode_index": ep, "subject_id": public_subject_id(spec.subject.subject_id),
                    "start": spec.start_label,
                    "split": split, "operator": operator.strip()}
        finally:
            self._prep_lock.release()

    def save_recording(self, notes: str | None = None) -> dict[str, Any]:
        if not self.recorder.active:
            raise Conflict("nothing is being recorded")
        # Success is the simulator's ground truth: the scan ended (stop in stage 2) on a
        # high-quality ICA longitudinal view. Asked of the simulation thread, not a snapshot.
        ep = self.loop.call("episode_result")
        result = ep.get("result") or {}
        success = bool(result.get("final_ica")) and ep.get("reason") == "stopped"
        interrupted = self.recorder.state().get("interrupted")
        index = self.recorder.save(success, notes)
        return {"episode_index": index, "success": success and not interrupted, "interrupted": interrupted}

    def discard_recording(self) -> dict[str, Any]:
        self.recorder.discard()
        return {"discarded": True}

    def recordings(self) -> dict[str, Any]:
        return {"dataset": str(self.config.dataset_root), "current": self.recorder.state(),
                "episodes": self.recorder.list_episodes()}

    # --- autonomous scans ------------------------------------------------------------------------
    def start_scan(self, policy: str | None, subject: str, start: str = "good", motion: str = "still", seed: int = 0,
                   record: bool = False, operator: str | None = None, notes: str = "",
                   run: str | None = None) -> dict[str, Any]:
        """Start an autonomous scan with ``policy`` (``None``: the default autonomous policy)
        and, for a learned policy, the run folder ``run`` (``None``: the console's)."""
        if policy is None:
            policy = self.autonomy.policy
        self.policies.key(policy, run)  # the name and run-folder use, before anything else
        if self.recorder.active:  # a new scan would end the recorded episode under it
            raise Conflict("an episode is being recorded: save or discard it before starting a scan")
        if not self._prep_lock.acquire(blocking=False):
            raise Conflict("another episode is being prepared; try again in a moment")
        try:
            spec = self._spec(subject, start, motion, seed)
            st = self.loop.call("check_motion")
            if st["mode"] != "autonomous":
                raise Conflict("switch the console to autonomous mode to start a scan (PUT /api/mode)")
            pol, key = self.policies.take_requested(policy, run)  # a folder that does not load: 4xx
            handed_over = False
            try:
                prepared = self._prepare(spec)
                scan_id = f"A{next(self._scan_ids):04d}"
                scan = ScanRun(scan_id, policy, spec, bool(record), bool(getattr(pol, "privileged", False)),
                               run_folder=key[1], timeline=ScanTimeline(scan_id, policy, stop_thresholds(pol),
                                                                        gate_threshold(pol)))
                if record:
                    motion_json = json.dumps({"motion": spec.motion or "still", "seed": spec.seed})
                    who = (operator or f"policy:{policy}").strip()
                    self.recorder.start(spec.subject, spec.start_label, motion_json, who,
                                        self.catalog.split_of(subject), notes)
                try:
                    out = self.loop.call("start_scan", run=scan, spec=spec, prepared=prepared, policy=pol,
                                         context_extra={"scoring": self.env_config.scoring},
                                         on_exit=lambda p: self.policies.give_back(key, p))
                    handed_over = True
                    return_freed_memory()
                    return out
                except Unavailable:
                    handed_over = True  # the command may still run and start the policy's thread
                    raise
                except Exception:
                    if record:
                        self.recorder.discard()
                    raise
            finally:
                if not handed_over:
                    self.policies.give_back(key, pol)
        finally:
            self._prep_lock.release()

    def abort_scan(self) -> dict[str, Any]:
        return self.loop.call("abort_scan")

    def _scan_state(self, scan_id: str) -> dict[str, Any]:
        snap = self.loop.snapshot.get("scan")
        if snap and snap.get("scan_id") == scan_id:
            return snap
        found = dict(self.loop.scans).get(scan_id)
        if found is None:
            raise NotFound(f"no scan {scan_id!r}")
        return found

    def scan(self, scan_id: str) -> dict[str, Any]:
        """A scan's state and result, with its report's state and links."""
        return self.reports.annotate(self._scan_state(scan_id))

    def current_scan(self) -> dict[str, Any] | None:
        snap = self.loop.snapshot.get("scan")
        return None if snap is None else self.reports.annotate(snap)

    # --- decision timeline and end-of-scan report (server.timeline, server.scan_report) ------------
    def scan_timeline(self, scan_id: str, since: int = 0) -> dict[str, Any]:
        """The scan's decisions from index ``since`` on: live for the console's current (or
        last) scan, from its saved report for an earlier one."""
        run = self.loop.scan
        if run is not None and run.scan_id == scan_id and run.timeline is not None:
            return run.timeline.public(since)
        self._scan_state(scan_id)  # NotFound for a scan this console never ran
        return self.reports.saved_timeline(scan_id, since)

    def scan_report(self, scan_id: str) -> dict[str, Any]:
        return self.reports.view(self._scan_state(scan_id))

    def report_file(self, scan_id: str, name: str) -> Path:
        """The path of a written report file (``name``: a key of server.scan_report.FILES)."""
        self._scan_state(scan_id)
        return self.reports.path(scan_id, name)

    # --- trials --------------------------------------------------------------------------------
    def submit_trials(self, policy: str, subjects: list[str] | None, split: str | None, count: int | None,
                      starts: list[str], motions: list[str], repeats: int, seed: int,
                      run: str | None = None, cluster: str | None = None) -> dict[str, Any]:
        for s in starts:
            self._check_choice("start condition", s, ("good", "poor"))
        for m in motions:
            self._check_choice("motion", m, MOTIONS)
        if subjects:
            ids = [self.catalog.validate(s) for s in subjects]
        elif split:
            ids = self.catalog.split(split)
            if count is not None:
                ids = ids[:count]
        else:
            raise InvalidRequest("give the subjects: a list of ids, or a split (and optionally a count)")
        if not ids:
            raise InvalidRequest("the batch has no subjects")
        spec = TrialSpec(policy, tuple(ids), tuple(starts), tuple(motions), int(repeats), int(seed), run, cluster)
        return self.trials.submit(spec)

    # --- emergency stop --------------------------------------------------------------------------
    def emergency_stop(self, source: str) -> dict[str, Any]:
        return self.loop.emergency_stop(source)

    def reset_estop(self) -> dict[str, Any]:
        return self.loop.call("reset_estop")
