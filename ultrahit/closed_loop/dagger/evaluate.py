"""The DAgger round's closed-loop check: a run's policy on val subjects under every start x
motion condition, one scan each, summarised by condition with Wilson intervals.

``scripts/val_closed_loop.py``, the learning curve and the stop refit run the same scans
(:func:`val_scans`) so that their figures and a round's check are comparable scan for scan.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ...anatomy import Population
from ...core.atomic import atomic_write_json
from ...rollout.executors import Executor
from .config import DaggerConfig
from .rollout import CONDITIONS

__all__ = ["evaluate_round", "val_scans"]


def val_scans(run_dir: str | Path, subjects: list, policy_options: dict[str, Any], seed: int = 0,
              workers: int = 1, progress: bool = True, env: Any = None, policy: str = "ultrahit",
              executor: Executor | None = None) -> list:
    """The round check's scans: the ``policy`` (``ultrahit``) of ``run_dir`` with ``policy_options``
    on each subject under every start x motion condition, one scan each (seed ``seed + 7919``),
    in condition order. ``scripts/val_closed_loop.py`` runs the same scans under other options
    (and the privileged ``ultrahit-state`` ceiling)."""
    from ...evaluation.trials import run_trials
    results = []
    for start, motion in CONDITIONS:
        results += run_trials(policy, subjects, starts=(start,), motions=(None if motion == "still" else motion,),
                              seed=seed + 7919, progress=progress,
                              policy_kwargs={"run": str(run_dir), "device": "cpu", **policy_options},
                              workers=workers, env=env, executor=executor)
    return results


def evaluate_round(run_dir: Path, cfg: DaggerConfig, pop: Population, report: Path,
                   progress: bool = True, executor: Executor | None = None) -> dict[str, Any]:
    """Closed loop on the first ``val_subjects`` val subjects, every condition, one scan each;
    the per-scan records go to ``report`` (JSON)."""
    from ...evaluation.stats import wilson_interval
    subjects = [pop.subject(s) for s in pop.split("val")[: cfg.val_subjects]]
    from ...env import EnvConfig, ScanEnv
    if cfg.max_scan_time_s is not None and (cfg.workers > 1 or executor is not None):
        raise ValueError("max_scan_time_s needs workers = 1 and no --cluster (the trial workers build the default "
                         "environment)")
    env = ScanEnv(EnvConfig(max_scan_time_s=cfg.max_scan_time_s)) if cfg.max_scan_time_s else None
    from ...policies.learned.run import hierarchy_policy_for
    results = val_scans(run_dir, subjects, cfg.policy_kwargs(), cfg.seed, cfg.workers, progress, env,
                        policy=hierarchy_policy_for(run_dir), executor=executor)
    by: dict[str, Any] = {}
    for start, motion in CONDITIONS + (("all", "all"),):
        rs = [r for r in results if (start == "all" or (r.start == start and r.motion == motion))]
        n, f, p = len(rs), int(sum(r.final_ica for r in rs)), int(sum(r.pass_ica for r in rs))
        fw, pw = wilson_interval(f, n), wilson_interval(p, n)
        by[f"{start}/{motion}"] = {"n": n, "final_ica": f / max(n, 1), "pass_ica": p / max(n, 1),
                                   "final_k": f, "pass_k": p, "final_ci": [fw.lo, fw.hi], "pass_ci": [pw.lo, pw.hi],
                                   "scan_time_s": float(np.mean([r.scan_time_s for r in rs])) if rs else None,
                                   "corrections": float(np.mean([r.corrections for r in rs])) if rs else None}
    fails: dict[str, int] = {}
    for r in results:
        if r.failure:
            fails[r.failure] = fails.get(r.failure, 0) + 1
    atomic_write_json(report, {"by_condition": by, "failures": fails,
                                                          "scans": [r.to_dict() for r in results]})
    return {"by_condition": by, "failures": fails}
