"""``ultrahit views``: probe views sampled around the expert's paths and off them, each labelled
with the privileged geometry, the expert's decision variables, its deterministic label and the
success test at that pose.

A job is one subject x one expert path (the job list of :func:`.generate.make_jobs`, so starts,
motions and seeds are drawn exactly as for demonstrations). A worker runs the labelling expert
(``ExpertConfig.labelling()``) closed loop in ``ScanEnv`` and records, at every decision, the
probe pose, the contact force, the F/T reading, the stage and the expert's stage step count.
Then, without physics, it renders ``views_per_step`` views per recorded step with the env's
renderer: the path pose itself and poses perturbed in all six degrees of freedom in the probe
frame, in units of the action steps (1 mm, 2 deg), with the force perturbed around the path's.
Kinds of perturbed view (``VIEW_KINDS``): ``near`` (~1-2 steps: what one corrective action
fixes), ``recovery`` (~3-6 steps: what a learned policy drifts into) and ``search`` (~10-20
steps: far from the vessel). Each view is scored (``score_view``), read into the expert's state
(``StateReader``) and labelled by ``decide`` over that state rounded to float32, so the stored
state recomputes the stored label exactly.

The parent process is the dataset's only writer (as in ``generate``); each episode notes its job
id, so a resumed run skips finished jobs, and ``meta/ultrahit_views.json`` keeps the settings
and job list, refusing a resume that would redefine a saved job.

Presets: ``tiny`` (tests), ``cpu`` (12 train + 3 val subjects, one path each, 4 views a step),
``scale`` (the population's 140 train subjects and a cohort of 1,000 anatomies, two paths each,
three views a step, the 8 val subjects of generate's cpu preset: about 2,300 paths of ~110
labelling-expert decisions, so roughly 750k frames, ~40 kB each).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..anatomy import Population, Subject, standard_views
from ..anatomy.cohort import is_cohort_id
from ..core.actions import ROUTINE, STOP, get_action
from ..core.atomic import atomic_write_json
from ..data import NO_ACTION, DatasetWriter, Feature, rollout_schema
from ..data.schema import EXPERT_STATE_KEY, EXPERT_STATE_NAMES, LABEL_ACTION_KEY, DatasetSchema, with_expert_state
from ..env import ScanEnv
from ..env.scan_env import pose_error, pose_to_vec
from ..env.scoring import ica_target_view, score_view
from ..policies.expert import Expert, ExpertConfig
from ..policies.expert_rule import StateReader, decide, state_from_vector, state_vector
from .executors import Executor
from .generate import GenerateConfig, Job, cohort_separation, job_subject, make_jobs
from .jobs import completed, jobs_in, merge_recipe, results, worker_env, write_episode
from .scan import check_counts, run_scan

VIEW_KINDS = ("path", "near", "recovery", "search")
PERTURBATION_NAMES = ("dx_mm", "dy_mm", "dz_mm", "droll_deg", "dpitch_deg", "dyaw_deg", "dforce_n")
POSE_NAMES = ("x", "y", "z", "qw", "qx", "qy", "qz")
FORCE_RANGE_N = (0.3, 9.0)  # perturbed forces stay where the probe is in contact and safe
RECIPE_FILE = "meta/ultrahit_views.json"
_STAGE_STEPS = EXPERT_STATE_NAMES.index("stage_steps")
LABELLING = ExpertConfig.labelling()  # the deterministic expert that scans and labels every view


@dataclass(frozen=True)
class ViewsConfig:
    """What to render. Subjects and paths are chosen as ``generate`` chooses its scans."""

    subjects: dict[str, int] = field(default_factory=lambda: {"train": 12, "val": 3})
    paths_per_subject: float = 1.0  # expert paths per subject (mean; fractions spread extra paths)
    views_per_step: int = 4  # per recorded decision: the path view and views_per_step - 1 perturbed ones
    path_steps: int | None = None  # None: views of every decision; N: of N decisions evenly spread over the path
    kind_shares: tuple[float, float, float] = (0.4, 0.35, 0.25)  # near, recovery, search among perturbed views
    near_steps: tuple[float, float] = (1.0, 2.0)  # perturbation size per perturbed axis, in action steps
    recovery_steps: tuple[float, float] = (3.0, 6.0)
    search_steps: tuple[float, float] = (10.0, 20.0)
    # Force perturbation (N, uniform in +-) per kind; the result is clipped to FORCE_RANGE_N.
    force_spread_n: tuple[float, float, float] = (1.0, 2.0, 3.0)
    # The axial offset is capped: the force-controlled probe cannot sit far into or off the skin.
    max_dz_mm: float = 5.0
    translation_step_mm: float = 1.0  # the action steps (EnvConfig's)
    rotation_step_deg: float = 2.0
    poor_start_share: float = 0.3
    motion_share: float = 0.3
    workers: int = 2
    seed: int = 0
    population_seed: int = Population().seed
    population_size: int = Population().size
    cohort: int = 0  # further training anatomies C0000.. (``anatomy.cohort``), scanned as train
    cohort_seed: int = 1

    def __post_init__(self) -> None:
        v = self.views_per_step
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 64:
            raise ValueError(f"views_per_step must be an integer in [1, 64], got {v!r}")
        n = self.path_steps
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"path_steps must be None (every decision) or a positive integer, got {n!r}")
        if not (isinstance(self.paths_per_subject, (int, float)) and math.isfinite(self.paths_per_subject)
                and self.paths_per_subject > 0):
            raise ValueError(f"paths_per_subject must be a positive number, got {self.paths_per_subject!r}")
        shares = self.kind_shares
        if len(shares) != 3 or any(not math.isfinite(s) or s < 0 for s in shares) or sum(shares) <= 0:
            raise ValueError(f"kind_shares must be three non-negative numbers (near, recovery, search) with a "
                             f"positive sum, got {shares!r}")
        for name in ("near_steps", "recovery_steps", "search_steps"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise ValueError(f"{name} must be (low, high) action steps with 0 < low <= high, got {(lo, hi)!r}")
        if len(self.force_spread_n) != 3 or any(not math.isfinite(s) or s < 0 for s in self.force_spread_n):
            raise ValueError(f"force_spread_n must be three non-negative forces in N, got {self.force_spread_n!r}")
        for name in ("max_dz_mm", "translation_step_mm", "rotation_step_deg"):
            x = getattr(self, name)
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
                raise ValueError(f"{name} must be a positive number, got {x!r}")
        self.generate_config()  # subjects, shares, cohort, population and workers, checked as generate does

    def generate_config(self) -> GenerateConfig:
        """The demonstration settings whose job list (and cohort check) this run uses."""
        check_counts(workers=self.workers)
        return GenerateConfig(subjects=dict(self.subjects), trajectories_per_subject=float(self.paths_per_subject),
                              poor_start_share=self.poor_start_share, motion_share=self.motion_share,
                              workers=self.workers, seed=self.seed, population_seed=self.population_seed,
                              population_size=self.population_size, labels="consistent", cohort=self.cohort,
                              cohort_seed=self.cohort_seed)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "ViewsConfig":
        """A named preset (``tiny``, ``cpu``, ``scale``) with ``overrides`` applied."""
        presets = {
            "tiny": cls(subjects={"train": 1, "val": 1}, paths_per_subject=1.0, views_per_step=3, path_steps=4,
                        workers=1),
            "cpu": cls(subjects={"train": 12, "val": 3}, paths_per_subject=1.0, views_per_step=4),
            # 1,140 train anatomies x 2 paths x ~100 decisions x 3 views: above 500k frames.
            "scale": cls(subjects={"train": 140, "val": 8}, paths_per_subject=2.0, views_per_step=3, cohort=1000),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return replace(presets[name], **overrides)


def views_schema() -> DatasetSchema:
    """``with_expert_state(rollout_schema())`` plus the view labels: ``label.success`` (0/1),
    ``label.perturbation`` (``PERTURBATION_NAMES``, relative to the path pose), ``label.view_kind``
    (index into ``VIEW_KINDS``) and ``label.probe_pose_patient`` (float64 position in m and
    quaternion wxyz of the rendered pose in the patient frame, exact enough to re-score it)."""
    return with_expert_state(rollout_schema()).extended({
        "label.success": Feature("int64", (1,), ("success",), value_range=(0, 1)),
        "label.perturbation": Feature("float32", (7,), PERTURBATION_NAMES),
        "label.view_kind": Feature("int64", (1,), ("view_kind",), value_range=(0, len(VIEW_KINDS) - 1)),
        "label.probe_pose_patient": Feature("float64", (7,), POSE_NAMES),
    })


def rotation(rotvec_deg: np.ndarray) -> np.ndarray:
    """The rotation matrix of a rotation vector given in degrees (Rodrigues)."""
    r = np.radians(np.asarray(rotvec_deg, dtype=np.float64))
    a = float(np.linalg.norm(r))
    if a < 1e-12:
        return np.eye(3)
    k = r / a
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(a) * K + (1.0 - math.cos(a)) * (K @ K)


def perturbed_pose(T_path: np.ndarray, perturbation: np.ndarray) -> np.ndarray:
    """The path pose moved by ``perturbation`` (``PERTURBATION_NAMES``; the force is ignored):
    translation (mm) and rotation vector (deg) in the probe frame, about the face centre, as the
    probe's own actions move it."""
    D = np.eye(4)
    D[:3, :3] = rotation(perturbation[3:6])
    D[:3, 3] = np.asarray(perturbation[:3], dtype=np.float64) * 1e-3
    return np.asarray(T_path, dtype=np.float64) @ D


def pose_from_vec(v: np.ndarray) -> np.ndarray:
    """Inverse of ``env.scan_env.pose_to_vec``: (7,) position (m) + quaternion (w, x, y, z) -> 4x4."""
    v = np.asarray(v, dtype=np.float64)
    w, x, y, z = v[3:7] / np.linalg.norm(v[3:7])
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = v[:3]
    return T


def sample_perturbation(rng: np.random.Generator, kind: int, cfg: ViewsConfig) -> np.ndarray:
    """A perturbation of kind ``kind`` (1 near, 2 recovery, 3 search): one to three of the six
    axes, each by a size drawn from the kind's range (in action steps) with a random sign, and
    a force offset; the force column is the offset asked for (clipped later)."""
    lo, hi = (cfg.near_steps, cfg.recovery_steps, cfg.search_steps)[kind - 1]
    out = np.zeros(7)
    axes = rng.choice(6, size=int(rng.integers(1, 4)), replace=False)
    for ax in axes:
        unit = cfg.translation_step_mm if ax < 3 else cfg.rotation_step_deg
        out[ax] = rng.choice((-1.0, 1.0)) * rng.uniform(lo, hi) * unit
    out[2] = float(np.clip(out[2], -cfg.max_dz_mm, cfg.max_dz_mm))
    spread = cfg.force_spread_n[kind - 1]
    out[6] = rng.uniform(-spread, spread)
    return out


def view_frame(env: ScanEnv, reader: StateReader, step: dict[str, Any], T: np.ndarray, force_n: float,
               perturbation: np.ndarray, kind: int) -> dict[str, Any]:
    """Render, score and label one view of a recorded path step (no physics)."""
    stage, anat = step["stage"], env.anatomy
    frame = env.renderer.render(T, force_n=max(force_n, 0.0))
    scores = score_view(anat, T, env.config.scoring, in_contact=frame.contact_fraction > 0.25)
    info = {"T_patient_probe": T, "contact_force_n": force_n, "view": scores,
            "scores": {"stage1": scores.stage1, "stage2": scores.stage2}}
    vec = state_vector(reader.read(info, stage, step["stage_steps"]))
    # The rule decides on the stored float32 state, as the expert does, so the label recomputes.
    action = decide(state_from_vector(vec), stage, LABELLING).action
    stop = action == STOP
    index = NO_ACTION if stop else get_action(action).index
    target = step["targets"][stage]
    ft = np.array(step["force_torque"], dtype=np.float64)
    ft[2] -= perturbation[6]  # the sensor reads the patient's push on the probe: more force, lower fz
    success = scores.ica_longitudinal if stage == 2 else scores.bifurcation_visible
    return {
        "observation.images.ultrasound": frame.image[:, :, None],
        "observation.state": np.concatenate([pose_to_vec(step["T_world_patient"] @ T), ft]).astype(np.float32),
        "action": np.array([index], dtype=np.int64),
        LABEL_ACTION_KEY: np.array([index], dtype=np.int64),
        "label.stage": np.array([stage], dtype=np.int64),
        "label.gate": np.array([int(not stop and action != ROUTINE[stage])], dtype=np.int64),
        "label.stop": np.array([int(stop)], dtype=np.int64),
        "label.distances": pose_error(T, target).astype(np.float32),
        "label.view_scores": np.array([scores.stage1, scores.stage2], dtype=np.float32),
        EXPERT_STATE_KEY: vec,
        "label.success": np.array([int(bool(success))], dtype=np.int64),
        "label.perturbation": np.asarray(perturbation, dtype=np.float32),
        "label.view_kind": np.array([kind], dtype=np.int64),
        "label.probe_pose_patient": pose_to_vec(T),
    }


def record_path(env: ScanEnv, job: Job, subject: Subject) -> tuple[list[dict[str, Any]], Any]:
    """Run the labelling expert's closed-loop scan of ``job``; returns one record per decision
    (pose, force, F/T reading, world pose of the patient, stage, stage steps, the decision, the
    scores the env reported) and the scan's result."""
    steps: list[dict[str, Any]] = []
    last: dict[str, Any] = {}

    def on_reset(obs, info):
        last["obs"], last["info"] = obs, info

    def on_step(obs, info, dec):
        # The decision was taken on the previous observation: record that state with it.
        o, i = last["obs"], last["info"]
        stage_steps = int(round(float(dec.extras["expert_state"][_STAGE_STEPS])))
        steps.append({"stage": int(o["stage"]), "stage_steps": stage_steps,
                      "T": np.array(i["T_patient_probe"], dtype=np.float64), "force_n": float(i["contact_force_n"]),
                      "force_torque": np.array(o["force_torque"], dtype=np.float64),
                      "T_world_patient": np.array(i["T_world_patient"], dtype=np.float64),
                      "action": dec.action, "env_scores": dict(i["scores"])})
        last["obs"], last["info"] = obs, info

    res = run_scan(env, Expert(LABELLING), subject, job.start,
                   None if job.motion == "still" else job.motion, job.seed, on_step=on_step, on_reset=on_reset,
                   render_seed=job.seed)
    # The env's own targets (``ScanEnv._observe``'s pose errors), so d1..d6 mean what they mean there.
    targets = {1: standard_views(env.anatomy)["bifurcation_transverse"],
               2: ica_target_view(env.anatomy, env.config.scoring)}
    for s in steps:
        s["targets"] = targets
    return steps, res


def run_views_job(job: Job, cfg: ViewsConfig) -> dict[str, Any]:
    """One job in this process: the expert's path, then every view of it. Returns the frames,
    the path records and the episode's metadata."""
    env = worker_env()
    subject = job_subject(job, cfg.population_seed, cfg.population_size, cfg.cohort_seed)
    t0 = time.perf_counter()
    steps, res = record_path(env, job, subject)
    t1 = time.perf_counter()
    # Views of a job depend on the job alone: their own random stream, the renderer's noise restarted.
    rng = np.random.default_rng([job.seed, 0x5EED])
    env.renderer.restart()
    reader = StateReader(env.anatomy, env.config.scoring, LABELLING.stage2_stop)
    shares = np.asarray(cfg.kind_shares, dtype=np.float64) / sum(cfg.kind_shares)
    if cfg.path_steps is not None and cfg.path_steps < len(steps):
        steps = [steps[int(i)] for i in np.unique(np.linspace(0, len(steps) - 1, cfg.path_steps).round())]
    frames: list[dict[str, Any]] = []
    for step in steps:
        frames.append(view_frame(env, reader, step, step["T"], step["force_n"], np.zeros(7), 0))
        for _ in range(cfg.views_per_step - 1):
            kind = int(rng.choice(3, p=shares)) + 1
            p = sample_perturbation(rng, kind, cfg)
            force = float(np.clip(step["force_n"] + p[6], *FORCE_RANGE_N))
            p[6] = force - step["force_n"]  # the offset actually rendered, after the clip
            frames.append(view_frame(env, reader, step, perturbed_pose(step["T"], p), force, p, kind))
    return {"job": job, "frames": frames, "steps": steps, "success": bool(res.final_ica),
            "scan_s": t1 - t0, "views_s": time.perf_counter() - t1,
            "failure": res.failure, "subject_json": subject.to_json(indent=None), "motion_json": env.motion.to_json()}


def _settings(cfg: ViewsConfig) -> dict[str, Any]:
    return json.loads(json.dumps({k: v for k, v in asdict(cfg).items() if k != "workers"}))


def _recipe(cfg: ViewsConfig, jobs: list[Job]) -> dict[str, Any]:
    """The settings (the worker count aside) and every job's definition: its scan and the view
    sampling that turns it into frames (both define what a saved episode holds)."""
    s = _settings(cfg)
    sampling = [s[k] for k in ("views_per_step", "path_steps", "kind_shares", "near_steps", "recovery_steps",
                               "search_steps", "force_spread_n", "max_dz_mm", "translation_step_mm",
                               "rotation_step_deg")]
    return {"settings": s, "jobs": {j.job_id: [j.split, j.start, j.motion, j.seed, sampling]
                                    + ([cfg.cohort_seed] if is_cohort_id(j.subject_id) else []) for j in jobs}}


def _check_recipe(root: Path, cfg: ViewsConfig, jobs: list[Job]) -> dict[str, Any]:
    """The recipe to record (old and new jobs); a resume that would redefine a saved job is
    refused (:func:`.jobs.merge_recipe`), adding subjects or paths is allowed."""
    now = _recipe(cfg, jobs)
    return merge_recipe(root, root / RECIPE_FILE, now, "rendered") or now


def views(root: str | Path, cfg: ViewsConfig, progress: bool = True,
          executor: Executor | None = None) -> dict[str, Any]:
    """Render (or resume) a view dataset at ``root``; returns a summary with throughput. The jobs
    run on ``executor`` (a Dask cluster, say), else in ``cfg.workers`` local processes."""
    root = Path(root)
    jobs = make_jobs(cfg.generate_config())
    exists = (root / "meta" / "info.json").exists()
    if exists and not (root / RECIPE_FILE).is_file():
        raise ValueError(f"{root} is a dataset but not one `ultrahit views` made (no {RECIPE_FILE}); use another --out")
    recipe = _check_recipe(root, cfg, jobs)
    # Before anything is written: a cohort that overlaps the held-out subjects is refused.
    sep = cohort_separation(cfg.generate_config(), recipe)
    if sep is not None:
        recipe["separation"] = sep
    schema, fps = views_schema(), 1.0 / 0.667
    if exists:
        # Opening finishes a save a kill interrupted and drops an episode killed while recording.
        writer = DatasetWriter.open(root, schema, fps, on_incomplete="discard")
    else:
        writer = DatasetWriter(root, schema, fps, robot_type="panda-sim-probe")
    try:
        atomic_write_json(root / RECIPE_FILE, recipe)
        finished = jobs_in(writer.rows)
    except BaseException:
        writer.close()
        raise
    todo = [j for j in jobs if j.job_id not in finished]
    t0 = time.time()
    n_frames, errors = 0, []
    scan_s = views_s = 0.0
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="view paths", unit="path", disable=not progress)
    try:
        with results(run_views_job, [(j, cfg) for j in todo], cfg.workers, executor) as done:
            for out in completed(done, bar, errors):
                n_frames += write_episode(writer, out, "expert-views",
                                          f"views:{cfg.views_per_step} failure:{out['failure']}")
                scan_s, views_s = scan_s + out["scan_s"], views_s + out["views_s"]
                bar.set_postfix(frames=n_frames, fps=f"{n_frames / max(time.time() - t0, 1e-9):.1f}")
    finally:
        bar.close()
        writer.close()
    seconds = time.time() - t0
    return {"jobs": len(jobs), "new": len(todo), "skipped": len(jobs) - len(todo), "frames": n_frames,
            "minutes": seconds / 60.0, "frames_per_s": n_frames / seconds if seconds > 0 else math.nan,
            # Per worker: the expert's scans (physics) and the views (render, score, label) apart.
            "scan_s": scan_s, "views_s": views_s,
            "view_frames_per_s": n_frames / views_s if views_s > 0 else math.nan,
            "errors": errors}
