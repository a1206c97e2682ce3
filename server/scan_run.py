"""One autonomous scan on the live robot: its bookkeeping and the policy's own thread.

The policy runs on a :class:`PolicyWorker` thread, not on the simulation thread: a learned
policy may take tens of milliseconds per decision, and the 1 kHz controller must keep holding
the probe meanwhile (as the real robot's control box does). The worker receives ``(obs, info)``
after each decision and answers by posting its :class:`~ultrahit.policies.Decision` to the
simulation thread's command queue.

The result uses the paper's metrics exactly as :func:`ultrahit.evaluation.trials.run_scan`
computes them: both count with a :class:`~ultrahit.evaluation.ScanTally` (Final-ICA, Pass-ICA,
corrections, failure class, the 12-decision lost abort).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from ultrahit.evaluation import ScanTally
from ultrahit.policies import Decision, Policy
from ultrahit.robot.backend import EpisodeSpec

from .subjects import public_subject_id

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

    def note_decision(self, dec: Decision, stage: int) -> None:
        """Count a decision taken in ``stage`` (before it executes)."""
        self.decisions += 1
        self.last_gate = dec.gate
        self.last_note = dec.note
        self.tally.note_action(dec.action, stage)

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
            "started_at": self.started_wall, "ended_at": self.ended_wall,
            "result": self.result, "error": self.error,
        }


def build_result(run: ScanRun, summary: dict[str, Any], final_info: dict[str, Any],
                 interrupted: str | None) -> dict[str, Any]:
    """The scan's ScanResult (as a dict) plus how it ended (``interrupted``: an emergency stop
    or operator abort, see :meth:`ScanTally.result`)."""
    spec = run.spec
    res = run.tally.result(run.policy_name, spec.subject.subject_id, spec.start_label, spec.motion,
                           int(spec.seed), summary, final_info, interrupted)
    out = res.to_dict()
    out["ended_by"] = interrupted or ("lost view" if run.tally.aborted else (final_info.get("reason") or "stopped"))
    return out


class PolicyWorker:
    """Runs ``policy.reset`` then ``policy.act`` per request on its own thread."""

    def __init__(self, policy: Policy, context: dict[str, Any], scan_id: str,
                 post: Callable[[str, dict[str, Any]], None]):
        self.policy = policy
        self.context = context
        self.scan_id = scan_id
        self._post = post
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
            try:
                dec = self.policy.act(obs, info)
                if not isinstance(dec, Decision):
                    dec = Decision(str(dec))
            except Exception as e:
                log.exception("policy act failed")
                self._post("policy_error", {"scan_id": self.scan_id, "error": f"policy failed: {e}"})
                return
            self._post("policy_decision", {"scan_id": self.scan_id, "decision": dec})
