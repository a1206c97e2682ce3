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
  stop label stays the demonstration's. Why: the labelling mode agrees with the
  demonstrations' own labels far less than the paper's offline scores, variability the images
  and the action history only partly explain (figures in docs/experiments/runtime-guards.md).
"""

from __future__ import annotations

import json
import math
import resource
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..anatomy import Population, Subject
from ..anatomy.cohort import Cohort, check_separation, is_cohort_id
from ..core.atomic import atomic_write_json
from ..data import DEFAULT_SCHEMA, LABEL_ACTION_KEY, NO_ACTION, DatasetReader, DatasetWriter, rollout_schema
from ..data.schema import EXPERT_STATE_KEY, with_expert_state
from ..env.recording import scan_frame
from .executors import Executor
from .jobs import completed, jobs_in, merge_recipe, results, worker_env, write_episode
from .scan import check_counts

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
    cohort: int = 0  # further training anatomies C0000.. (``anatomy.cohort``), scanned as train
    cohort_seed: int = 1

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
            raise ValueError("trajectories_per_subject must be a positive number, "
                             f"got {self.trajectories_per_subject!r}")
        if sum(self.subjects.values()) + (self.cohort if isinstance(self.cohort, int) else 0) < 1:
            raise ValueError(f"no subjects to scan: subjects {self.subjects}, cohort {self.cohort} "
                             f"(give at least one train, val or cohort subject)")
        if isinstance(self.cohort, bool) or not isinstance(self.cohort, int) or self.cohort < 0:
            raise ValueError(f"cohort must be a non-negative integer (training anatomies beyond the population), "
                             f"got {self.cohort!r}")
        Cohort(seed=self.cohort_seed, size=self.cohort)  # checks the seed and the size
        check_counts(workers=self.workers)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "GenerateConfig":
        presets = {
            "paper": cls(subjects={"train": 76, "val": 5}, trajectories_per_subject=233 / 81,
                         stage2_subjects={"train": 25, "val": 3}),
            "cpu": cls(subjects={"train": 48, "val": 8}, trajectories_per_subject=2.0),
            "tiny": cls(subjects={"train": 2, "val": 1}, trajectories_per_subject=1.0, workers=1),
            # Simulator scale: every train subject of the population and a thousand further
            # anatomies, consistent labels, the val subjects of the cpu preset.
            "scale": cls(subjects={"train": 140, "val": 8}, trajectories_per_subject=1.5, cohort=1000,
                         labels="consistent"),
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
    groups = [(split, n, None) for split, n in cfg.subjects.items()]
    if cfg.cohort:
        groups.append(("train", cfg.cohort, Cohort(seed=cfg.cohort_seed, size=cfg.cohort).ids()))
    for split, n, cohort_ids in groups:
        ids = pop.split(split) if cohort_ids is None else cohort_ids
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
    from ..core.actions import STOP, get_action
    frame[LABEL_ACTION_KEY] = frame["action"].copy()
    if int(frame["label.stop"][0]):
        return frame  # the demonstration stopped here: its labels stand
    stop = label.action == STOP
    frame["label.gate"] = np.array([0 if stop else int(label.gate)], dtype=np.int64)
    frame[LABEL_ACTION_KEY] = np.array([NO_ACTION if stop else get_action(label.action).index], dtype=np.int64)
    return frame


def job_subject(job: Job, population_seed: int, population_size: int, cohort_seed: int) -> Subject:
    """The subject a job scans: a population id (``S0007``) or a cohort one (``C0007``)."""
    if is_cohort_id(job.subject_id):
        return Cohort(seed=cohort_seed, size=int(job.subject_id[1:]) + 1).subject(job.subject_id)
    return Population(seed=population_seed, size=population_size).subject(job.subject_id)


def run_job(job: Job, population_seed: int, population_size: int, labels: str = "executed",
            expert_state: bool = True, cohort_seed: int = 1) -> dict[str, Any]:
    """Simulate one expert scan in this process; returns its frames and metadata.

    ``expert_state``: record the expert's decision variables (``label.expert_state``) of the
    decision each frame is labelled with (the labelling mode's with consistent labels)."""
    # Imported here so that worker processes pay for the heavy modules themselves.
    from ..policies.expert import Expert, ExpertConfig
    from .scan import run_scan
    env = worker_env()
    subject = job_subject(job, population_seed, population_size, cohort_seed)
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
            if labeller is not None:
                frame = consistent_labels(frame, label)
            if expert_state:
                frame[EXPERT_STATE_KEY] = (dec if labeller is None else label).extras["expert_state"]
            frames.append(frame)
        state["obs"], state["info"] = obs, info

    res = run_scan(env, Expert(seed=job.seed), subject, job.start,
                   None if job.motion == "still" else job.motion, job.seed, on_step=on_step, on_reset=on_reset,
                   render_seed=job.seed)  # (the same images whichever worker runs the job)
    success = res.final_ica if job.record_stage2 else (res.stage2_start_step is not None)
    return {"job": job, "frames": frames, "success": bool(success), "result": res.to_dict(),
            "subject_json": subject.to_json(indent=None), "motion_json": env.motion.to_json(),
            "rss_mib": _rss_mib()}


RECIPE_FILE = "meta/ultrahit_generation.json"  # the settings and job list a dataset was generated with


def _recipe(cfg: GenerateConfig, jobs: list[Job]) -> dict[str, Any]:
    """The settings (the worker count aside) and every job's definition."""
    settings = json.loads(json.dumps({k: v for k, v in asdict(cfg).items() if k != "workers"}))
    # A cohort job's anatomy depends on the cohort seed too, so it is part of the job.
    return {"settings": settings,
            "jobs": {j.job_id: [j.split, j.start, j.motion, j.seed, j.record_stage2]
                     + ([cfg.cohort_seed] if is_cohort_id(j.subject_id) else []) for j in jobs}}


def _check_recipe(root: Path, cfg: GenerateConfig, jobs: list[Job]) -> dict[str, Any] | None:
    """The recipe to record (old and new jobs), or None for a dataset generated before recipes
    were recorded; a resume that would redefine a saved job (another seed, start or motion
    share, population) is refused (:func:`.jobs.merge_recipe`)."""
    return merge_recipe(root, root / RECIPE_FILE, _recipe(cfg, jobs), "generated")


def cohort_separation(cfg: GenerateConfig, saved: dict[str, Any] | None) -> dict[str, Any] | None:
    """The measured separation of the cohort's anatomies from the default population's val and
    test subjects (raises if any is too close), reused from the saved recipe when it measured
    the same cohort. None without a cohort."""
    if not cfg.cohort:
        return None
    key = {"cohort_seed": cfg.cohort_seed, "cohort": cfg.cohort}
    old = (saved or {}).get("separation")
    if old and all(old.get(k) == v for k, v in key.items()):
        return old
    tqdm.write(f"checking that the {cfg.cohort} cohort anatomies are none of the val/test subjects ...")
    sep = check_separation(Cohort(seed=cfg.cohort_seed, size=cfg.cohort).subjects())
    tqdm.write(sep.describe())
    return {**key, "identical": len(sep.identical), "min_distance": sep.min_distance,
            "closest": list(sep.closest), "summary": sep.describe()}


def generate(root: str | Path, cfg: GenerateConfig, progress: bool = True,
             executor: Executor | None = None) -> dict[str, Any]:
    """Generate (or resume) a dataset at ``root``; returns a summary with throughput. The jobs
    run on ``executor`` (a Dask cluster, say), else in ``cfg.workers`` local processes; either
    way this process writes every episode."""
    import time
    root = Path(root)
    jobs = make_jobs(cfg)
    fps = 1.0 / 0.667
    schema = rollout_schema() if cfg.labels == "consistent" else DEFAULT_SCHEMA
    expert_state = True
    if (root / "meta" / "info.json").exists():
        features = json.loads((root / "meta" / "info.json").read_text()).get("features", {})
        has = LABEL_ACTION_KEY in features
        # A dataset generated before the expert's state was recorded resumes as it was made.
        expert_state = EXPERT_STATE_KEY in features
        if has != (cfg.labels == "consistent"):
            raise ValueError(f"{root} holds labels={'consistent' if has else 'executed'} demonstrations; "
                             f"resume it with --labels {'consistent' if has else 'executed'}, or use another --out")
        recipe = _check_recipe(root, cfg, jobs)
    else:
        recipe = _recipe(cfg, jobs)
    # Before anything is written: a cohort that overlaps the held-out subjects is refused.
    sep = cohort_separation(cfg, recipe)
    if recipe is not None and sep is not None:
        recipe["separation"] = sep
    if (root / "meta" / "info.json").exists():
        # Opening finishes a save that a kill interrupted (roll forward) and drops an episode
        # killed while recording; only then are the episodes the finished jobs.
        writer = DatasetWriter.open(root, with_expert_state(schema) if expert_state else schema, fps,
                                    on_incomplete="discard")
    else:
        writer = DatasetWriter(root, with_expert_state(schema), fps, robot_type="panda-sim-probe")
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
    args = [(j, cfg.population_seed, cfg.population_size, cfg.labels, expert_state, cfg.cohort_seed) for j in todo]
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="expert scans", unit="scan",
               disable=not progress)
    try:
        with results(run_job, args, cfg.workers, executor) as done:
            for out in completed(done, bar, errors):
                job: Job = out["job"]
                n_frames += write_episode(writer, out, "expert-sim",
                                          f"stages:{'1,2' if job.record_stage2 else '1'} "
                                          f"failure:{out['result']['failure']} labels:{cfg.labels}")
                n_ok += out["success"]
                peak_rss = max(peak_rss, out["rss_mib"])
                bar.set_postfix(frames=n_frames, ok=f"{n_ok}/{bar.n - (len(jobs) - len(todo))}")
    finally:
        bar.close()
        writer.close()
    minutes = (time.time() - t0) / 60.0
    return {"jobs": len(jobs), "new": len(todo), "skipped": len(jobs) - len(todo), "frames": n_frames,
            "successes": n_ok, "minutes": minutes,
            "scans_per_min": len(todo) / minutes if minutes > 0 else math.nan,
            "frames_per_min": n_frames / minutes if minutes > 0 else math.nan,
            "worker_peak_rss_mib": peak_rss, "errors": errors}
