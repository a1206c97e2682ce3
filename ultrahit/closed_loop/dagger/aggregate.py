"""The DAgger aggregate: the expert demonstrations copied once, then each round's rollouts.

The aggregate (``OUT/data``) is an ordinary LeRobot dataset in the rollout schema: the base
demonstrations (each episode copied once, resumably, with ``label.action`` beside the executed
``action``) and the episodes the rounds' rollouts add (``operator = policy-rollout``, their job
ids in the notes, so a resumed round skips the rollouts already saved).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ...anatomy import Population
from ...data import DatasetReader, DatasetWriter, EpisodeMeta, rollout_schema
from ...data.schema import EXPERT_STATE_KEY, with_expert_state
from ...policies.learned.run import hierarchy_policy_for
from ...rollout.executors import Executor, LocalPool
from ...rollout.jobs import JOB_TAG, jobs_in
from .config import DaggerConfig
from .rollout import _worker_rollout, noted_stats, rollout_args, rollout_jobs, rollout_subject_ids

__all__ = ["ROLLOUT_OPERATOR", "collect_rollouts", "open_aggregate"]

ROLLOUT_OPERATOR = "policy-rollout"  #: the ``operator`` of a rollout episode in the aggregate


def _base_notes(notes: str) -> str:
    """A copied episode's notes with its job tags renamed (``job:X`` -> ``base-job:X``): when the
    base data is itself a DAgger aggregate (a run retrained on it), its rollouts' job ids are the
    new run's, and would otherwise count as this run's rollouts already done."""
    return " ".join("base-" + t if t.startswith(JOB_TAG) else t for t in str(notes).split())


def open_aggregate(root: Path, base_data: Path, progress: bool = True) -> DatasetWriter:
    """The DAgger dataset at ``root``, created as a copy of the expert demonstrations (each
    episode once, resumable: episodes copied before a kill are kept) in the rollout schema."""
    base = DatasetReader(base_data)
    schema = rollout_schema(*base.schema.features["observation.images.ultrasound"].shape[:2])
    if EXPERT_STATE_KEY in base.schema.features:  # kept, so that state runs and privileged losses can use it
        schema = with_expert_state(schema)
    if (root / "meta" / "info.json").exists():
        writer = DatasetWriter.open(root, schema, base.fps, on_incomplete="discard")
    else:
        writer = DatasetWriter(root, schema, base.fps, robot_type="panda-sim-probe")
    done = {int(t.split(":")[1]) for r in writer.rows for t in str(r.get("notes", "")).split()
            if t.startswith("base-episode:")}
    todo = [r for r in base.all_episode_rows if int(r["episode_index"]) not in done]
    try:
        for row in tqdm(todo, desc="copy expert demonstrations", unit="ep", disable=not progress or not todo):
            ep = int(row["episode_index"])
            fr = base.episode_frames(ep)
            writer.start_episode(EpisodeMeta(
                subject_id=row["subject_id"], subject_json=row.get("subject_json", ""),
                start_condition=row.get("start_condition", "good"), motion_json=row.get("motion_json", "[]"),
                operator=row.get("operator", "expert-sim"), split=row["split"],
                notes=f"{_base_notes(row.get('notes', ''))} base-episode:{ep}".strip()))
            for i in range(int(row["length"])):
                frame = {k: (v[i][:, :, None] if v.ndim == 3 else v[i]) if k == "observation.images.ultrasound"
                         else np.atleast_1d(v[i]) for k, v in fr.items() if k in base.schema.features}
                if "label.action" not in frame:  # (demonstrations with consistent labels have their own)
                    frame["label.action"] = np.atleast_1d(fr["action"][i]).astype(np.int64)
                writer.add_frame(frame)
            s2 = row.get("stage2_start_frame")
            writer.save_episode(success=bool(row.get("success", True)),
                                stage2_start_frame=None if s2 is None or s2 < 0 else int(s2))
    except BaseException:
        writer.close()
        raise
    return writer


def collect_rollouts(writer: DatasetWriter, round_: int, cfg: DaggerConfig, policy_run: Path,
                     pop: Population, progress: bool = True, executor: Executor | None = None) -> dict[str, Any]:
    """Roll the round's jobs out (skipping those already saved) and save them as episodes; the
    rollouts run on ``executor`` (a Dask cluster, say), else in ``cfg.workers`` local processes."""
    ids = rollout_subject_ids(round_, pop, cfg.train_subjects, cfg.cohort_subjects, cfg.cohort_seed, cfg.variants)
    jobs = rollout_jobs(round_, ids, cfg.rollouts_per_subject, cfg.beta(round_), cfg.seed)
    finished = jobs_in(writer.rows)
    todo = [j for j in jobs if j.job_id not in finished]
    policy = hierarchy_policy_for(policy_run)  # decided once here, so the record names what every worker ran
    stats: dict[str, Any] = {"jobs": len(jobs), "new": len(todo), "errors": [], "policy": policy}
    frames = 0
    args = rollout_args(todo, policy_run, pop, cfg.max_scan_time_s, cfg.policy_kwargs(),
                        expert_state=EXPERT_STATE_KEY in writer.schema.features, policy=policy,
                        cohort_seed=cfg.cohort_seed)
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo),
               desc=f"round {round_} rollouts (beta {cfg.beta(round_):.2f})", unit="scan", disable=not progress)
    results = (executor or LocalPool(cfg.workers, "fork", maxtasksperchild=40)).map_unordered(_worker_rollout, args)
    try:
        for out in results:
            job = out["job"]
            bar.update(1)
            if "error" in out:
                stats["errors"].append(f"{job.job_id}: {out['error']}")
                tqdm.write(f"rollout {job.job_id} failed and was skipped: {out['error']}")
                continue
            writer.start_episode(EpisodeMeta(
                subject_id=job.subject_id, subject_json=out["subject_json"], start_condition=job.start,
                motion_json=out["motion_json"], operator=ROLLOUT_OPERATOR, split="train",
                notes=f"{JOB_TAG}{job.job_id} dagger-round:{round_} beta:{job.beta:.4f} "
                      f"policy-failure:{out['result']['failure']} "
                      f"expert-executed:{int(out['stats']['expert_executed'])} "
                      f"agreement:{float(out['stats']['agreement']):.6f}"))
            s2 = None
            for i, fr in enumerate(out["frames"]):
                if s2 is None and int(fr["label.stage"][0]) == 2:
                    s2 = i
                writer.add_frame(fr)
            writer.save_episode(success=bool(out["result"]["final_ica"]), stage2_start_frame=s2)
            frames += len(out["frames"])
            bar.set_postfix(frames=frames)
    finally:
        bar.close()
        results.close()
    # The round's totals count every rollout saved for it, also those of an earlier call that
    # was killed afterwards (a resumed round would otherwise report only what it added).
    ids = {j.job_id for j in jobs}
    saved = [r for r in writer.rows if jobs_in([r]) & ids]
    stats["saved"] = len(saved)
    stats["frames"] = int(sum(r["length"] for r in saved))
    per = [noted_stats(r.get("notes", "")) for r in saved]
    if all(p is not None for p in per):
        stats["expert_executed"] = int(sum(p[0] for p in per))
        stats["agreement"] = float(np.mean([p[1] for p in per])) if per else None
    else:  # saved before these figures were noted: unknown, not zero
        stats["expert_executed"], stats["agreement"] = None, None
    return stats
