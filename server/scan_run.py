"""One autonomous scan on the live robot: its bookkeeping and the policy's own thread.

The policy runs on a :class:`PolicyWorker` thread, not on the simulation thread: a learned
policy may take tens of milliseconds per decision, and the 1 kHz controller must keep holding
the probe meanwhile (as the real robot's control box does). The worker receives ``(obs, info)``
after each decision and answers by posting its :class:`~ultrahit.policies.Decision` to the
simulation thread's command queue.

The result uses the paper's metrics exactly as :func:`ultrahit.rollout.scan.run_scan`
computes them: both count with a :class:`~ultrahit.rollout.scan.ScanTally` (Final-ICA, Pass-ICA,
corrections, failure class, the 12-decision lost abort).
"""
from __future__ import annotations

import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from ultrahit.env.backend import EpisodeSpec
from ultrahit.policies import Decision, Policy
from ultrahit.rollout.scan import FAILURE_CLASSES, ScanTally

from .subjects import public_subject_id
from .timeline import ScanTimeline

log = logging.getLogger(__name__)


@dataclass
class ScanRun:
    """Bookkeeping of one autonomous scan (owned by the simulation thread)."""

    scan_id: str
    policy_name: str
    spec: EpisodeSpec
    record: bool
    privileged: bool
    started_wall: float = field(default_factory=time.time)
    state: str = "running"  # running | done | aborted | failed
    decisions: int = 0
    tally: ScanTally = field(default_factory=ScanTally)
    last_gate: int | None = None
    last_note: str = ""
    waiting_for_policy: bool = False
    result: dict[str, Any] | None = None
    error: str | None = None
    ended_wall: float | None = None
    run_folder: str | None = None  # the learned policy's run folder
    #: What the last decision carried for display (see :func:`decision_view`).
    last_view: dict[str, Any] | None = None
    #: Every decision of the scan, for the timeline plots and the end-of-scan report.
    timeline: ScanTimeline | None = None

    def note_decision(self, dec: Decision, stage: int, wait_ms: float | None = None,
                      obs: dict[str, Any] | None = None, info: dict[str, Any] | None = None) -> None:
        """Count a decision taken in ``stage`` (before it executes); ``wait_ms``: how long the
        simulation waited for it (the policy thread's answer time); ``obs`` / ``info``: the
        observation it was taken on, for the timeline (``info``: simulation only)."""
        self.decisions += 1
        self.last_gate = dec.gate
        self.last_note = dec.note
        self.last_view = decision_view(dec, stage, wait_ms)
        self.tally.note_action(dec.action, stage)
        if self.timeline is not None:
            self.timeline.note(self.last_view, obs, info)

    def note_outcome(self, info: dict[str, Any]) -> bool:
        """Track consecutive lost views; True when the manual-abort rule fires."""
        return self.tally.note_outcome(info)

    @property
    def corrections(self) -> int:
        return self.tally.corrections

    def public(self) -> dict[str, Any]:
        return {
            "scan_id": self.scan_id, "policy": self.policy_name,
            "subject_id": public_subject_id(self.spec.subject.subject_id),
            "start": self.spec.start_label, "motion": self.spec.motion or "still", "seed": self.spec.seed,
            "record": self.record, "state": self.state, "decisions": self.decisions,
            "corrections": self.corrections, "last_gate": self.last_gate, "last_note": self.last_note,
            "run_folder": self.run_folder, "decision": self.last_view,
            "started_at": self.started_wall, "ended_at": self.ended_wall,
            "result": self.result, "error": self.error,
        }


#: Keys of ``Decision.extras`` the console shows (the learned policies fill them; see
#: :mod:`ultrahit.policies.learned.policy`); other policies' extras are shown as they come.
LEARNED_VIEW_KEYS = ("stage", "stop_prob", "gate_prob", "corrector_top", "T", "infer_ms")


def _plain(v: Any, depth: int = 0) -> Any:
    """A JSON-ready copy of an extras value (numbers rounded, unknown objects as text)."""
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, (int, float)):
        return round(float(v), 4) if isinstance(v, float) else v
    if hasattr(v, "item") and getattr(v, "ndim", 1) == 0:  # numpy / torch scalars
        return _plain(v.item(), depth)
    if isinstance(v, (list, tuple)) and depth < 3:
        return [_plain(x, depth + 1) for x in v[:16]]
    if isinstance(v, dict) and depth < 3:
        return {str(k): _plain(x, depth + 1) for k, x in list(v.items())[:16]}
    return str(v)[:200]


def decision_view(dec: Decision, stage: int, wait_ms: float | None = None) -> dict[str, Any]:
    """What the pages show of one decision: the action, the gate's choice, and for a learned
    policy the gate's probability, the corrector's top actions, the stop probability and the
    stage it decided in (``learned``: True); for any other policy whatever its ``extras`` hold."""
    ex = dict(dec.extras or {})
    learned = "stop_prob" in ex
    view: dict[str, Any] = {
        "action": dec.action, "note": dec.note, "stage": int(ex.get("stage", stage)) if learned else stage,
        "gate": None if dec.gate is None else ("corrective" if dec.gate else "routine"),
        "learned": learned, "wait_ms": None if wait_ms is None else round(wait_ms, 2),
    }
    if learned:
        for k in LEARNED_VIEW_KEYS[1:]:
            view[k] = _plain(ex.get(k))
        view["extras"] = {k: _plain(v) for k, v in ex.items() if k not in LEARNED_VIEW_KEYS}
    else:
        view["extras"] = {k: _plain(v) for k, v in ex.items()}
    return view


def build_result(run: ScanRun, summary: dict[str, Any], final_info: dict[str, Any],
                 interrupted: str | None) -> dict[str, Any]:
    """The scan's ScanResult (as a dict) plus how it ended (``interrupted``: an emergency stop
    or operator abort, see :meth:`ScanTally.result`)."""
    spec = run.spec
    res = run.tally.result(run.policy_name, spec.subject.subject_id, spec.start_label, spec.motion,
                           int(spec.seed), summary, final_info, interrupted)
    out = res.to_dict()
    out["ended_by"] = interrupted or ("lost view" if run.tally.aborted else (final_info.get("reason") or "stopped"))
    # The paper's class of a failed scan; None on success and for an interrupted scan (an
    # emergency stop or abort is named in "failure" and "ended_by": nobody let it finish).
    out["failure_class"] = res.failure if res.failure in FAILURE_CLASSES else None
    return out


#: How much lower than the console's the policy thread's OS priority is (``nice`` steps). On a
#: loaded machine a learned policy's inference must never take the core the 1 kHz simulation
#: thread wakes up on; the policy only has to answer within a decision (~0.67 s).
POLICY_NICE = 10


def lower_thread_priority(steps: int) -> bool:
    """Raise the calling thread's nice value by ``steps`` (Linux: threads have their own nice
    value; an unprivileged process may always lower its own priority). False where unsupported."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + steps))
        return True
    except (AttributeError, OSError):
        return False


class PolicyWorker:
    """Runs ``policy.reset`` then ``policy.act`` per request on its own thread."""

    def __init__(self, policy: Policy, context: dict[str, Any], scan_id: str,
                 post: Callable[[str, dict[str, Any]], None],
                 on_exit: Callable[[Policy], None] | None = None):
        self.policy = policy
        self.context = context
        self.scan_id = scan_id
        self._post = post
        self._on_exit = on_exit
        self._requests: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=f"policy-{scan_id}", daemon=True)
        self._thread.start()

    def request(self, obs: dict[str, Any], info: dict[str, Any] | None) -> None:
        self._requests.put((obs, info))

    def stop(self) -> None:
        self._requests.put(None)

    def join(self, timeout: float = 2.0) -> None:
        self._thread.join(timeout)

    def _run(self) -> None:
        lower_thread_priority(POLICY_NICE)
        try:
            self._serve()
        finally:
            # Only now may another scan use this policy instance (its act has returned).
            if self._on_exit is not None:
                try:
                    self._on_exit(self.policy)
                except Exception:
                    log.exception("giving the policy back failed")

    def _serve(self) -> None:
        try:
            self.policy.reset(self.context)
        except Exception as e:  # a policy that cannot start must not take the console down
            log.exception("policy reset failed")
            self._post("policy_error", {"scan_id": self.scan_id, "error": f"policy reset failed: {e}"})
            return
        while True:
            item = self._requests.get()
            if item is None:
                return
            obs, info = item
            t0 = time.perf_counter()
            try:
                dec = self.policy.act(obs, info)
                if not isinstance(dec, Decision):
                    dec = Decision(str(dec))
            except Exception as e:
                log.exception("policy act failed")
                self._post("policy_error", {"scan_id": self.scan_id, "error": f"policy failed: {e}"})
                return
            self._post("policy_decision", {"scan_id": self.scan_id, "decision": dec,
                                           "wait_ms": (time.perf_counter() - t0) * 1e3})
