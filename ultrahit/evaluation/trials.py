"""Closed-loop trials: run policies over subjects and conditions, report the paper's metrics.

Metrics follow Table I of the paper: Final-ICA (the scan ends on a high-quality ICA
longitudinal view), Pass-ICA (such a view is reached at any point in stage 2), scan time and
number of corrections (non-routine actions), plus the failure classes of the paper.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from tqdm import tqdm

from ..anatomy import Subject
from ..env import EnvConfig, ScanEnv
from ..policies import Policy, make_policy
from ..rollout.executors import Executor, LocalPool, batch_cache
from ..rollout.scan import FAILURE_CLASSES, ScanResult, check_counts, run_scan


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
_WORKER_POLICIES: dict[str, Policy] = batch_cache({})  # learned policies loaded once per worker process and batch


def _worker_policy(policy_name: str, policy_kwargs: dict) -> Policy:
    from ..policies.registry import takes_run_folder
    if not takes_run_folder(policy_name):
        return make_policy(policy_name, **policy_kwargs)
    key = json.dumps([policy_name, policy_kwargs], sort_keys=True, default=str)
    if key not in _WORKER_POLICIES:  # loading a run folder per scan would cost more than the scan's decisions
        _WORKER_POLICIES[key] = make_policy(policy_name, **policy_kwargs)
    return _WORKER_POLICIES[key]


def _trial_job(job: tuple) -> ScanResult:
    """One scan in a worker process (its own ScanEnv, reused across that worker's jobs). ``job``
    may end with the :class:`~ultrahit.env.EnvConfig` to scan in (the console's), else the
    default one."""
    global _WORKER_ENV
    policy_name, policy_kwargs, subject, start, motion, seed, *config = job
    env_config = config[0] if config else EnvConfig()
    if _WORKER_ENV is None or _WORKER_ENV.config != env_config:
        _WORKER_ENV = ScanEnv(env_config)
    # (The renderer seeded by the scan's own seed: the same images whichever worker runs it.)
    return run_scan(_WORKER_ENV, _worker_policy(policy_name, policy_kwargs), subject, start, motion, seed,
                    render_seed=seed)


#: The job function of a scripted batch, for an executor: ``trial_job((policy, policy_kwargs,
#: subject, start, motion, seed[, env_config]))`` is one scan, its renderer seeded by ``seed``.
trial_job = _trial_job


def run_trials(policy_name: str, subjects: Iterable[Subject], starts: Iterable[str] = ("good",),
               motions: Iterable[str | None] = (None,), repeats: int = 1, seed: int = 0,
               env: ScanEnv | None = None, progress: bool = True,
               policy_kwargs: dict | None = None, workers: int = 1,
               executor: Executor | None = None) -> list[ScanResult]:
    """Every combination of subject x start x motion x repeat, with a progress bar.

    ``workers > 1`` runs scans in that many processes, ``executor`` (a Dask cluster, say) on
    its workers; results keep the job order either way.
    """
    check_counts(repeats=repeats, workers=workers)
    policy_kwargs = dict(policy_kwargs or {})
    make_policy(policy_name, **policy_kwargs)  # fail fast on a bad name or argument
    combos = [(s, st, m, r) for s in subjects for st in starts for m in motions for r in range(repeats)]
    jobs = [(policy_name, policy_kwargs, s, st, m, seed + 1000 * r + i) for i, (s, st, m, r) in enumerate(combos)]
    results: list[ScanResult] = []
    bar = tqdm(total=len(jobs), desc=f"{policy_name} trials", unit="scan", disable=not progress)
    if workers <= 1 and executor is None:
        env = env or ScanEnv()
        policy = make_policy(policy_name, **policy_kwargs)
        for (_, _, subj, st, m, sd) in jobs:
            results.append(run_scan(env, policy, subj, st, m, seed=sd, render_seed=sd))
            bar.update(1)
            bar.set_postfix(final=f"{np.mean([x.final_ica for x in results]):.0%}")
    else:
        for res in (executor or LocalPool(workers, "fork")).map_ordered(_trial_job, jobs):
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
    from ..core.atomic import atomic_write_bytes
    atomic_write_bytes(Path(path), json.dumps([r.to_dict() for r in results], indent=1).encode())
