"""Closed-loop trials: run policies over subjects and conditions, report the paper's metrics.

Metrics follow Table I of the paper: Final-ICA (the scan ends on a high-quality ICA
longitudinal view), Pass-ICA (such a view is reached at any point in stage 2), scan time and
number of corrections (non-routine actions), plus the failure classes of the paper.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from tqdm import tqdm

from ..anatomy import Population, Subject
from ..env import ScanEnv
from ..policies import Decision, Policy, make_policy
from ..policies.rule_based import OPPOSITE, ROUTINE

FAILURE_CLASSES = ("complete deviation", "mis-targeted vessel", "ICA not fully aligned", "timeout",
                   "motion loop")
LOST_ABORT_STEPS = 12  # consecutive decisions without any carotid in view = manual abort
MAX_WORKERS = 64  # worker processes one run may ask for (trials, Table I, generation)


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


def policy_kwargs_for(names: Iterable[str], run: str | None) -> dict[str, dict[str, Any]]:
    """Constructor keywords of each policy when a run folder is given (``--run``): the learned
    policies get ``run``, the others nothing. A run folder no given policy takes is an error."""
    from ..policies.registry import LEARNED_POLICIES, takes_run_folder
    names = list(names)
    if run is not None and not any(takes_run_folder(n) for n in names):
        raise ValueError(f"--run names a trained run folder for the learned policies "
                         f"({', '.join(LEARNED_POLICIES)}); none of {', '.join(names)} takes one")
    return {n: ({"run": run} if run is not None and takes_run_folder(n) else {}) for n in names}


_WORKER_ENV: ScanEnv | None = None
_WORKER_POLICIES: dict[str, Policy] = {}  # learned policies loaded once per worker process


def _worker_policy(policy_name: str, policy_kwargs: dict) -> Policy:
    from ..policies.registry import takes_run_folder
    if not takes_run_folder(policy_name):
        return make_policy(policy_name, **policy_kwargs)
    key = json.dumps([policy_name, policy_kwargs], sort_keys=True, default=str)
    if key not in _WORKER_POLICIES:  # loading a run folder per scan would cost more than the scan's decisions
        _WORKER_POLICIES[key] = make_policy(policy_name, **policy_kwargs)
    return _WORKER_POLICIES[key]


def _trial_job(job: tuple) -> ScanResult:
    """One scan in a worker process (its own ScanEnv, reused across that worker's jobs)."""
    global _WORKER_ENV
    policy_name, policy_kwargs, subject, start, motion, seed = job
    if _WORKER_ENV is None:
        _WORKER_ENV = ScanEnv()
    # (The renderer seeded by the scan's own seed: the same images whichever worker runs it.)
    return run_scan(_WORKER_ENV, _worker_policy(policy_name, policy_kwargs), subject, start, motion, seed,
                    render_seed=seed)


def check_counts(*, repeats: int = 1, workers: int = 1) -> None:
    """Refuse a ``repeats`` below 1 or a ``workers`` outside ``[1, MAX_WORKERS]`` before any scan
    runs, saying which was wrong and what is allowed. The trials, ``ultrahit table1`` and
    ``ultrahit generate`` share it, so one count means the same everywhere; each default is
    valid, so a caller passes only the counts it has."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be an integer of at least 1, got {repeats!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"workers must be an integer in [1, {MAX_WORKERS}], got {workers!r}")


def run_trials(policy_name: str, subjects: Iterable[Subject], starts: Iterable[str] = ("good",),
               motions: Iterable[str | None] = (None,), repeats: int = 1, seed: int = 0,
               env: ScanEnv | None = None, progress: bool = True,
               policy_kwargs: dict | None = None, workers: int = 1) -> list[ScanResult]:
    """Every combination of subject x start x motion x repeat, with a progress bar.

    ``workers > 1`` runs scans in that many processes; results keep the job order.
    """
    check_counts(repeats=repeats, workers=workers)
    policy_kwargs = dict(policy_kwargs or {})
    make_policy(policy_name, **policy_kwargs)  # fail fast on a bad name or argument
    combos = [(s, st, m, r) for s in subjects for st in starts for m in motions for r in range(repeats)]
    jobs = [(policy_name, policy_kwargs, s, st, m, seed + 1000 * r + i) for i, (s, st, m, r) in enumerate(combos)]
    results: list[ScanResult] = []
    bar = tqdm(total=len(jobs), desc=f"{policy_name} trials", unit="scan", disable=not progress)
    if workers <= 1:
        env = env or ScanEnv()
        policy = make_policy(policy_name, **policy_kwargs)
        for (_, _, subj, st, m, sd) in jobs:
            results.append(run_scan(env, policy, subj, st, m, seed=sd, render_seed=sd))
            bar.update(1)
            bar.set_postfix(final=f"{np.mean([x.final_ica for x in results]):.0%}")
    else:
        import multiprocessing as mp
        with mp.get_context("fork").Pool(workers) as pool:
            for res in pool.imap(_trial_job, jobs):
                results.append(res)
                bar.update(1)
                bar.set_postfix(final=f"{np.mean([x.final_ica for x in results]):.0%}")
    bar.close()
    return results


def _mean_range(v: list[float], fmt: str = "{:.1f}") -> str:
    if not v:
        return "-"
    return f"{fmt.format(np.mean(v))} ({fmt.format(min(v))}-{fmt.format(max(v))})"


def summarize(results: list[ScanResult]) -> dict[str, Any]:
    """Table-I style summary of a list of scans."""
    n = len(results)
    if n == 0:
        raise ValueError("no scan results to summarise")
    fails = {c: sum(r.failure == c for r in results) for c in FAILURE_CLASSES}
    return {
        "policy": results[0].policy,
        "scans": n,
        "final_ica": sum(r.final_ica for r in results) / n,
        "pass_ica": sum(r.pass_ica for r in results) / n,
        "scan_time_s": _mean_range([r.scan_time_s for r in results]),
        "corrections": _mean_range([float(r.corrections) for r in results]),
        "failures": fails,
    }


def format_table(summaries: list[dict[str, Any]]) -> str:
    """Plain-text table of summaries (one row per policy / condition)."""
    head = f"{'method':28s} {'scans':>5s} {'Final-ICA':>9s} {'Pass-ICA':>9s} {'scan time s':>20s} {'corrections':>16s}"
    rows = [head, "-" * len(head)]
    for s in summaries:
        rows.append(f"{s['policy']:28s} {s['scans']:5d} {s['final_ica']:9.0%} {s['pass_ica']:9.0%} "
                    f"{s['scan_time_s']:>20s} {s['corrections']:>16s}")
    return "\n".join(rows)


def save_results(results: list[ScanResult], path: str | Path) -> None:
    """Per-scan results as JSON, written atomically (a kill never leaves half a file)."""
    from ..data.atomic import atomic_write_bytes
    atomic_write_bytes(Path(path), json.dumps([r.to_dict() for r in results], indent=1).encode())
