"""``ultrahit generate``: expert demonstrations at scale, in worker processes, resumable.

The job list is a pure function of the configuration (subjects per split, trajectories per
subject, start-condition mix, patient-motion share, seed), so an interrupted run restarts
where it stopped: every saved episode carries its job id and finished jobs are skipped.
Workers simulate and render; the parent process is the dataset's only writer (one writer per
dataset, crash-safe saves), so a kill never costs a saved episode.

Presets:

- ``paper``: the paper's data volume — stage 1: 233 trajectories over 81 subjects (76 train /
  5 val); stage 2: 164 trajectories over 28 of them (25 train / 3 val). Each trajectory is a
  full expert scan; on subjects outside the stage-2 group it is recorded up to the end of
  stage 1 only.
- ``cpu``: 48 train / 8 val subjects, two scans each (~11k frames): four times the first cpu
  preset (12 train subjects left the learned models far below the paper's Table II); about 10-15
  minutes on 2 cores.

Labels (``GenerateConfig.labels``):

- ``executed`` (default): the labels are the demonstrating expert's own decisions, human-like
  variability included (noisy error estimates, hesitations, overshoots).
- ``consistent``: the trajectory is the same demonstration (the executed ``action`` keeps its
  variability, so the data still covers recoveries), but ``label.gate`` and ``label.action``
  are what the expert's deterministic labelling mode (the one DAgger asks) would do at each
  recorded state, so the same state always gets the same label, as in DAgger's rollouts. The
  stop label stays the demonstration's. Why: measured on the ``cpu`` preset's 112 scans, the
  labelling mode agrees with the demonstrations' own labels only to gate F1 0.69 / 0.71 and
  corrector macro F1 0.52 / 0.60 (stage 1 / 2): variability the images and the action history
  only partly explain.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import resource
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from tqdm import tqdm

from .anatomy import Population
from .data import DEFAULT_SCHEMA, LABEL_ACTION_KEY, NO_ACTION, DatasetReader, DatasetWriter, rollout_schema
from .data.atomic import atomic_write_json
from .env.recording import scan_frame
from .evaluation.trials import check_counts

JOB_TAG = "job:"


LABEL_MODES = ("executed", "consistent")


@dataclass(frozen=True)
class GenerateConfig:
    """What to generate. Subjects are taken in id order from each split of the population."""

    subjects: dict[str, int] = field(default_factory=lambda: {"train": 12, "val": 3})
    trajectories_per_subject: float = 2.0  # mean; fractional values spread extra trajectories
    stage2_subjects: dict[str, int] | None = None  # None: every subject also records stage 2
    poor_start_share: float = 0.3
    motion_share: float = 0.3
    workers: int = 2
    seed: int = 0
    population_seed: int = Population().seed
    population_size: int = Population().size
    labels: str = "executed"  # or "consistent" (see the module docstring)

    def __post_init__(self) -> None:
        if self.labels not in LABEL_MODES:
            raise ValueError(f"labels must be one of {', '.join(LABEL_MODES)}, got {self.labels!r}")
        for k, v in self.subjects.items():
            if k not in ("train", "val", "test"):
                raise ValueError(f"unknown split {k!r} in subjects; allowed: train, val, test")
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"subjects[{k!r}] must be a non-negative integer, got {v!r}")
        if not 0.0 <= self.poor_start_share <= 1.0 or not 0.0 <= self.motion_share <= 1.0:
            raise ValueError("poor_start_share and motion_share must be in [0, 1]")
        if not (math.isfinite(self.trajectories_per_subject) and self.trajectories_per_subject > 0):
            raise ValueError(f"trajectories_per_subject must be a positive number, got {self.trajectories_per_subject!r}")
        if sum(self.subjects.values()) < 1:
            raise ValueError(f"no subjects to scan: subjects {self.subjects} (give at least one train or val subject)")
        check_counts(workers=self.workers)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "GenerateConfig":
        presets = {
            "paper": cls(subjects={"train": 76, "val": 5}, trajectories_per_subject=233 / 81,
                         stage2_subjects={"train": 25, "val": 3}),
            "cpu": cls(subjects={"train": 48, "val": 8}, trajectories_per_subject=2.0),
            "tiny": cls(subjects={"train": 2, "val": 1}, trajectories_per_subject=1.0, workers=1),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return replace(presets[name], **overrides)


@dataclass(frozen=True)
class Job:
    """One expert scan to record."""

    job_id: str
    subject_id: str
    split: str
    start: str
    motion: str
    seed: int
    record_stage2: bool


def make_jobs(cfg: GenerateConfig) -> list[Job]:
    """The deterministic job list of a configuration."""
    pop = Population(seed=cfg.population_seed, size=cfg.population_size)
    rng = np.random.default_rng(cfg.seed)
    jobs: list[Job] = []
    for split, n in cfg.subjects.items():
        ids = pop.split(split)
        if n > len(ids):
            raise ValueError(f"{n} {split} subjects requested but the population has {len(ids)}; "
                             f"raise --population-size")
        ids = ids[:n]
        n2 = len(ids) if cfg.stage2_subjects is None else cfg.stage2_subjects.get(split, 0)
        total = int(round(cfg.trajectories_per_subject * n))
        counts = np.full(n, total // max(n, 1))
        counts[: total - counts.sum()] += 1
        for k, (sid, c) in enumerate(zip(ids, counts)):
            for t in range(int(c)):
                start = "poor" if rng.random() < cfg.poor_start_share else "good"
                motion = "moderate" if rng.random() < cfg.motion_share else "still"
                jobs.append(Job(f"{sid}-{t}", sid, split, start, motion, int(rng.integers(2**31)), k < n2))
    return jobs


def jobs_in(episodes: list[dict[str, Any]]) -> set[str]:
    """Job ids named in the notes of episode rows."""
    out = set()
    for ep in episodes:
        for token in str(ep.get("notes", "")).split():
            if token.startswith(JOB_TAG):
                out.add(token[len(JOB_TAG):])
    return out


def done_jobs(root: Path) -> set[str]:
    """Job ids already saved in a dataset (empty if it does not exist yet).

    Read-only: a save interrupted by a kill is not counted until a writer has finished it
    (:func:`generate` therefore asks its open writer, after the roll-forward, instead).
    """
    if not (Path(root) / "meta" / "info.json").exists():
        return set()
    return jobs_in(DatasetReader(root).episodes)


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def consistent_labels(frame: dict[str, Any], label: Any) -> dict[str, Any]:
    """A demonstration frame relabelled by the expert's labelling-mode decision ``label`` at the
    same state (``labels="consistent"``): gate and action from it, the stop label kept."""
    from .robot.actions import STOP, get_action
    frame[LABEL_ACTION_KEY] = frame["action"].copy()
    if int(frame["label.stop"][0]):
        return frame  # the demonstration stopped here: its labels stand
    stop = label.action == STOP
    frame["label.gate"] = np.array([0 if stop else int(label.gate)], dtype=np.int64)
    frame[LABEL_ACTION_KEY] = np.array([NO_ACTION if stop else get_action(label.action).index], dtype=np.int64)
    return frame


def run_job(job: Job, population_seed: int, population_size: int, labels: str = "executed") -> dict[str, Any]:
    """Simulate one expert scan in this process; returns its frames and metadata."""
    # Imported here so that worker processes pay for the heavy modules themselves.
    from .env import ScanEnv
    from .evaluation.trials import run_scan
    from .policies.expert import Expert, ExpertConfig
    env = _worker_env()
    pop = Population(seed=population_seed, size=population_size)
    subject = pop.subject(job.subject_id)
    frames: list[dict[str, Any]] = []
    state = {"obs": None, "info": None}
    labeller = Expert(ExpertConfig.labelling()) if labels == "consistent" else None

    def on_reset(obs, info):
        state["obs"], state["info"] = obs, info
        if labeller is not None:
            labeller.reset({"anatomy": env.anatomy, "seed": job.seed, "scoring": env.config.scoring})

    def on_step(obs, info, dec):
        # A frame pairs the observation a decision was taken on with that decision.
        if labeller is not None:  # asked at every decision, so its stage follows the scan's
            label = labeller.act(state["obs"], state["info"])
        if job.record_stage2 or state["obs"]["stage"] == 1:
            frame = scan_frame(state["obs"], state["info"], dec)
            frames.append(frame if labeller is None else consistent_labels(frame, label))
        state["obs"], state["info"] = obs, info

    res = run_scan(env, Expert(seed=job.seed), subject, job.start,
                   None if job.motion == "still" else job.motion, job.seed, on_step=on_step, on_reset=on_reset,
                   render_seed=job.seed)  # (the same images whichever worker runs the job)
    success = res.final_ica if job.record_stage2 else (res.stage2_start_step is not None)
    return {"job": job, "frames": frames, "success": bool(success), "result": res.to_dict(),
            "subject_json": subject.to_json(indent=None), "motion_json": env.motion.to_json(),
            "rss_mib": _rss_mib()}


_ENV = None


def _worker_env():
    global _ENV
    if _ENV is None:
        from .env import ScanEnv
        _ENV = ScanEnv()
    return _ENV


def _run_job_star(args: tuple) -> dict[str, Any]:
    try:
        return run_job(*args)
    except (ValueError, RuntimeError) as e:
        # One unreachable start pose must not end a long generation run: report and go on.
        return {"job": args[0], "error": f"{type(e).__name__}: {e}"}


RECIPE_FILE = "meta/ultrahit_generation.json"  # the settings and job list a dataset was generated with


def _recipe(cfg: GenerateConfig, jobs: list[Job]) -> dict[str, Any]:
    """The settings (the worker count aside) and every job's definition."""
    settings = json.loads(json.dumps({k: v for k, v in asdict(cfg).items() if k != "workers"}))
    return {"settings": settings,
            "jobs": {j.job_id: [j.split, j.start, j.motion, j.seed, j.record_stage2] for j in jobs}}


def _check_recipe(root: Path, cfg: GenerateConfig, jobs: list[Job]) -> dict[str, Any] | None:
    """Refuse to resume ``root`` when a job it already holds would now be defined otherwise
    (another seed, start or motion share, population): job ids match, so the new settings would
    silently apply to some scans and not others. Adding subjects or scans keeps the old jobs as
    they were and is allowed. Returns the recipe to record (old and new jobs), or None for a
    dataset generated before recipes were recorded."""
    path = root / RECIPE_FILE
    if not path.is_file():
        return None
    saved, now = json.loads(path.read_text()), _recipe(cfg, jobs)
    changed = [i for i, d in now["jobs"].items() if i in saved["jobs"] and saved["jobs"][i] != d]
    if changed:
        from .training.presets import setting_changes  # (torch-free)
        diff = setting_changes(saved["settings"], now["settings"])
        raise ValueError(f"{root} was generated with other settings ({', '.join(diff)}): {len(changed)} of its "
                         f"jobs would change (e.g. {changed[0]}); resume it with the same options, or use another --out")
    return {"settings": now["settings"], "jobs": {**saved["jobs"], **now["jobs"]}}


def generate(root: str | Path, cfg: GenerateConfig, progress: bool = True) -> dict[str, Any]:
    """Generate (or resume) a dataset at ``root``; returns a summary with throughput."""
    import time
    root = Path(root)
    jobs = make_jobs(cfg)
    fps = 1.0 / 0.667
    schema = rollout_schema() if cfg.labels == "consistent" else DEFAULT_SCHEMA
    if (root / "meta" / "info.json").exists():
        has = LABEL_ACTION_KEY in json.loads((root / "meta" / "info.json").read_text()).get("features", {})
        if has != (cfg.labels == "consistent"):
            raise ValueError(f"{root} holds labels={'consistent' if has else 'executed'} demonstrations; "
                             f"resume it with --labels {'consistent' if has else 'executed'}, or use another --out")
        # Opening finishes a save that a kill interrupted (roll forward) and drops an episode
        # killed while recording; only then are the episodes the finished jobs.
        recipe = _check_recipe(root, cfg, jobs)
        writer = DatasetWriter.open(root, schema, fps, on_incomplete="discard")
    else:
        writer = DatasetWriter(root, schema, fps, robot_type="panda-sim-probe")
        recipe = _recipe(cfg, jobs)
    if recipe is not None:
        atomic_write_json(root / RECIPE_FILE, recipe)
    try:
        finished = jobs_in(writer.rows)
    except BaseException:
        writer.close()
        raise
    todo = [j for j in jobs if j.job_id not in finished]
    t0 = time.time()
    n_frames, n_ok, peak_rss = 0, 0, 0.0
    errors: list[str] = []
    args = [(j, cfg.population_seed, cfg.population_size, cfg.labels) for j in todo]
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="expert scans", unit="scan",
               disable=not progress)
    try:
        if cfg.workers == 1:
            results: Iterator[dict[str, Any]] = map(_run_job_star, args)
            pool = None
        else:
            pool = mp.get_context("fork").Pool(cfg.workers, maxtasksperchild=40)
            results = pool.imap_unordered(_run_job_star, args)
        for out in results:
            job: Job = out["job"]
            if "error" in out:
                errors.append(f"{job.job_id}: {out['error']}")
                tqdm.write(f"job {job.job_id} failed and was skipped: {out['error']}")
                bar.update(1)
                continue
            writer.start_episode(subject_id=job.subject_id, subject_json=out["subject_json"],
                                 start_condition=job.start, motion_json=out["motion_json"],
                                 operator="expert-sim", split=job.split,
                                 notes=f"{JOB_TAG}{job.job_id} stages:{'1,2' if job.record_stage2 else '1'} "
                                       f"failure:{out['result']['failure']} labels:{cfg.labels}")
            stage2 = None
            for i, fr in enumerate(out["frames"]):
                if stage2 is None and int(fr["label.stage"][0]) == 2:
                    stage2 = i
                writer.add_frame(fr)
            writer.save_episode(success=out["success"], stage2_start_frame=stage2)
            n_frames += len(out["frames"])
            n_ok += out["success"]
            peak_rss = max(peak_rss, out["rss_mib"])
            bar.update(1)
            bar.set_postfix(frames=n_frames, ok=f"{n_ok}/{bar.n - (len(jobs) - len(todo))}")
    finally:
        bar.close()
        if 'pool' in locals() and pool is not None:
            pool.terminate()
        writer.close()
    minutes = (time.time() - t0) / 60.0
    return {"jobs": len(jobs), "new": len(todo), "skipped": len(jobs) - len(todo), "frames": n_frames,
            "successes": n_ok, "minutes": minutes,
            "scans_per_min": len(todo) / minutes if minutes > 0 else math.nan,
            "frames_per_min": n_frames / minutes if minutes > 0 else math.nan,
            "worker_peak_rss_mib": peak_rss, "errors": errors}
