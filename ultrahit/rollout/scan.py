"""One closed-loop scan: a policy in the scanning environment until it stops in stage 2, times
out or loses the carotid, counted as the paper counts it (Final-ICA, Pass-ICA, corrections,
failure classes). Trials, Table I, demonstration generation, DAgger and the console all roll
out through :func:`run_scan` / :class:`ScanTally`, so every one of them reports the same numbers.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable

from ..anatomy import Subject
from ..core.actions import OPPOSITE, ROUTINE
from ..core.decisions import Decision, Policy
from ..env import ScanEnv

MAX_WORKERS = 64  # worker processes one run may ask for (trials, Table I, generation, DAgger)
FAILURE_CLASSES = ("complete deviation", "mis-targeted vessel", "ICA not fully aligned", "timeout",
                   "motion loop")
LOST_ABORT_STEPS = 12  # consecutive decisions without any carotid in view = manual abort


@dataclass
class ScanResult:
    """Outcome of one closed-loop scan."""

    policy: str
    subject_id: str
    start: str
    motion: str
    seed: int
    final_ica: bool
    pass_ica: bool
    scan_time_s: float
    steps: int
    corrections: int
    failure: str | None
    final_stage2_score: float
    stage2_start_step: int | None
    actions: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _motion_loop(actions: list[str], repeats: int = 3) -> bool:
    """Opposite actions alternating ``repeats`` times in a row (a, -a, a, -a, ...)."""
    run = 0
    for a, b in zip(actions, actions[1:]):
        run = run + 1 if OPPOSITE.get(a) == b else 0
        if run >= 2 * repeats - 1:
            return True
    return False


def classify_failure(final_info: dict, actions: list[str], aborted: bool, success: bool) -> str | None:
    """The paper's failure class of a scan (None on success)."""
    if success:
        return None
    if aborted:
        return "complete deviation"
    if final_info.get("reason") == "timeout":
        return "motion loop" if _motion_loop(actions) else "timeout"
    v = final_info["view"]
    if v.mistargeted:
        return "mis-targeted vessel"
    if _motion_loop(actions):
        return "motion loop"
    return "ICA not fully aligned"


@dataclass
class ScanTally:
    """A scan's per-decision bookkeeping, counted as the paper counts it.

    ``actions`` are the motions taken (stops excluded), ``corrections`` the non-routine ones
    (anything but Forward in stage 1 / +Yaw in stage 2), and ``aborted`` the manual abort of a
    sonographer who sees no carotid for ``LOST_ABORT_STEPS`` consecutive decisions. Shared by
    :func:`run_scan` and the console's autonomous scans, so both report the same numbers.
    """

    actions: list[str] = field(default_factory=list)
    corrections: int = 0
    lost_run: int = 0
    aborted: bool = False

    def note_action(self, action: str, stage: int) -> None:
        """Count the action decided in ``stage`` (before it executes)."""
        if action != "stop":
            self.actions.append(action)
            if action != ROUTINE[stage]:
                self.corrections += 1

    def note_outcome(self, info: dict[str, Any]) -> bool:
        """Track consecutive lost views after a decision; True once the manual abort fires."""
        self.lost_run = self.lost_run + 1 if info.get("lost") else 0
        if self.lost_run >= LOST_ABORT_STEPS:
            self.aborted = True
        return self.aborted

    def result(self, policy: str, subject_id: str, start: str, motion: str | None, seed: int,
               summary: dict[str, Any], final_info: dict[str, Any],
               interrupted: str | None = None) -> ScanResult:
        """The scan's :class:`ScanResult` from ``ScanEnv.episode_summary`` and the last info.

        ``interrupted`` names an emergency stop or operator abort: such a scan is a failure of
        that name (not one of the paper's classes: nobody let the policy finish).
        """
        success = bool(summary["final_ica"]) and interrupted is None
        failure = interrupted or classify_failure(final_info, self.actions, self.aborted, success)
        return ScanResult(policy=policy, subject_id=subject_id, start=start, motion=motion or "still",
                          seed=int(seed), final_ica=success, pass_ica=bool(summary["pass_ica"]),
                          scan_time_s=float(summary["scan_time_s"]), steps=int(summary["steps"]),
                          corrections=self.corrections, failure=failure,
                          final_stage2_score=float(final_info["scores"]["stage2"]),
                          stage2_start_step=summary["stage2_start_step"], actions=list(self.actions))


def run_scan(env: ScanEnv, policy: Policy, subject: Subject, start: str = "good",
             motion: str | None = None, seed: int = 0,
             on_step: Callable[[dict, dict, Decision], None] | None = None,
             on_reset: Callable[[dict, dict], None] | None = None,
             render_seed: int | None = None) -> ScanResult:
    """Run one scan to completion (stop in stage 2, timeout, or a manual-abort deviation).
    ``render_seed``: see :meth:`ScanEnv.reset`."""
    obs, info = env.reset(subject, start=start, motion=motion, seed=seed, render_seed=render_seed)
    if on_reset is not None:
        on_reset(obs, info)
    policy.reset({"subject_id": subject.subject_id, "start": start, "seed": seed, "anatomy": env.anatomy,
                  "scoring": env.config.scoring})
    tally = ScanTally()
    while True:
        dec = policy.act(obs, info if policy.privileged else None)
        tally.note_action(dec.action, obs["stage"])
        obs, info = env.step(dec.action)
        if on_step is not None:
            on_step(obs, info, dec)
        if tally.note_outcome(info):
            info.update(done=True, reason="aborted")
        if info["done"]:
            break
    return tally.result(policy.name, subject.subject_id, start, motion, seed, env.episode_summary(info), info)


def check_counts(*, repeats: int = 1, workers: int = 1) -> None:
    """Refuse a ``repeats`` below 1 or a ``workers`` outside ``[1, MAX_WORKERS]`` before any scan
    runs, saying which was wrong and what is allowed. The trials, ``ultrahit table1`` and
    ``ultrahit generate`` share it, so one count means the same everywhere; each default is
    valid, so a caller passes only the counts it has."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be an integer of at least 1, got {repeats!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"workers must be an integer in [1, {MAX_WORKERS}], got {workers!r}")
