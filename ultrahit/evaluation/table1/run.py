"""``ultrahit table1``: every method of the paper's Table I, closed loop, over subjects x start x
motion, in worker processes, resumable.

A report folder holds ``settings.json`` (what was asked: methods, subjects with fingerprints,
conditions, seeds, encoder), one JSON per finished scan under ``scans/<method>/`` (written
atomically as each scan finishes, so a killed run continues from the scans already done), the
expert's reference views under ``reference/`` (for the feature cosine similarity) and, once
every scan is in, the report (:mod:`.report`). Running again with other settings on the
same folder is refused: results of different settings never mix. Methods are the exception: a
run naming methods the folder lacks adds them (the same subjects, conditions, seeds and encoder
make them a paired comparison), and a run naming fewer continues the folder's; either way the
report covers every method the folder holds. The folder's files are :mod:`.folder`.

Methods are registered policies (``ultrahit policies``), each optionally with a training run
folder, ``ultrahit=runs/cpu``: the policy is built with ``make_policy(name, run=Path(folder))``.
Every method meets the same start pose and patient motion on a subject: a scan's seed depends on
subject, start, motion and repeat, not on the method (a paired comparison).
"""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from tqdm import tqdm

from ...anatomy import Subject
from ...core.settings import override, parse_overrides
from ...env import ScanEnv
from ...policies import available_policies, make_policy
from ...policies.registry import LEARNED_POLICIES, refuses_run_folder, takes_run_folder
from ...rollout.executors import Executor, LocalPool
from ...rollout.scan import check_counts, run_scan
from ..features import FeatureEncoder, load_run_encoder
from ..stats import cosine_max, scan_force_figures
from .folder import (
    SETTINGS_SCHEMA,
    open_folder,
    read_reference,
    read_scan,
    reference_path,
    remove_interrupted_writes,
    safe_name,
    write_reference,
    write_scan,
)

#: The paper's Table I rows, in its order, plus the privileged expert as the upper bound.
PAPER_METHODS = ("rule-based", "rule-based-explore", "e2e-single", "ultrahit-single", "ultrahit", "expert")
STARTS = ("good", "poor")
MOTIONS = ("still", "moderate")


@dataclass(frozen=True)
class MethodSpec:
    """One Table-I method: a registered policy, optionally with its training run folder."""

    policy: str
    run: str | None = None
    label: str = ""  # unique name in the report (default: the policy name)
    options: tuple[tuple[str, Any], ...] = ()  # LearnedPolicyConfig fields (learned policies only)

    @property
    def name(self) -> str:
        return self.label or self.policy

    def make(self):
        """The policy object (``run`` passed as ``run=Path(...)``)."""
        return make_policy(self.policy, **({"run": Path(self.run)} if self.run else {}), **dict(self.options))


#: LearnedPolicyConfig fields that are no decision option (where and how the model runs).
OPTION_FIXED = ("run", "device", "threads")
#: Table1Config fields ``--set`` leaves to their own options (``--method``, ``--subject``...).
SET_FIXED = ("methods", "subjects", "population", "progress")


def parse_options(specs: Sequence[str]) -> dict[str, Any]:
    """``["revisit_after_s=null", "stop_threshold_s2=0.5"]`` -> ``LearnedPolicyConfig`` overrides
    for the learned methods (:func:`ultrahit.core.settings.override`: JSON values, typed); an
    unknown field or a bad value is a one-line error."""
    from ...policies.learned.config import LearnedPolicyConfig
    changes = parse_overrides(specs, flag="--option")
    cfg = override(LearnedPolicyConfig(), changes, flag="--option", fixed=OPTION_FIXED)  # its own range checks too
    return {k: getattr(cfg, k) for k in changes}


def set_fields(cfg: "Table1Config", specs: Sequence[str]) -> "Table1Config":
    """``cfg`` with ``--set FIELD=VALUE`` applied to its fields (less :data:`SET_FIXED`)."""
    changes = parse_overrides(specs)
    if not changes:
        return cfg
    # the workers' start method follows from the run folders involved: chosen again unless set
    return override(cfg, {"start_method": None, **changes}, fixed=SET_FIXED)


def parse_methods(specs: Sequence[str]) -> list[MethodSpec]:
    """``["rule-based", "ultrahit=runs/cpu"]`` -> methods; unknown policies are a clear error.

    The same policy twice (two run folders) gets labels ``policy[folder name]``.
    """
    known = available_policies()
    out: list[MethodSpec] = []
    for s in specs:
        name, _, run = s.partition("=")
        name, run = name.strip(), run.strip() or None
        if name not in known:
            raise ValueError(f"method {name!r} is not a registered policy; registered: {', '.join(known)}"
                             + (" (the learned policies register when their package is installed)"
                                if name in PAPER_METHODS else ""))
        if run is not None and not Path(run).is_dir():
            raise ValueError(f"run folder {run!r} of method {name!r} "
                             + ("is a file, not a folder" if Path(run).exists() else "does not exist"))
        if run is not None and refuses_run_folder(name):
            raise ValueError(f"method {name!r} takes no run folder (of the built-in policies only the learned ones "
                             f"do: {', '.join(LEARNED_POLICIES)}); write it as {name!r} alone")
        out.append(MethodSpec(name, run))
    names = [m.policy for m in out]
    out = [MethodSpec(m.policy, m.run, f"{m.policy}[{Path(m.run).name}]" if names.count(m.policy) > 1 and m.run
                      else m.policy) for m in out]
    labels = [m.name for m in out]
    if len(set(labels)) != len(labels):
        raise ValueError(f"each method may appear once (with one run folder): got {labels}")
    return out


def default_methods() -> tuple[list[MethodSpec], list[str]]:
    """The paper's methods that are registered, and the names of those that are not."""
    known = available_policies()
    return ([MethodSpec(m) for m in PAPER_METHODS if m in known], [m for m in PAPER_METHODS if m not in known])


@dataclass
class Table1Config:
    """What ``ultrahit table1`` runs.

    Attributes:
        methods: the methods (rows of the table).
        subjects: the subjects (default: a split, see ``cohort``).
        cohort: how the subjects were chosen ("test", "given"), for the report.
        starts / motions: the conditions (``good``/``poor``, ``still``/``moderate``).
        repeats: scans per subject x start x motion.
        seed: base seed of start poses, motions and the renderer's speckle.
        encoder_run: the run folder whose Stop Model encodes frames for the cosine similarity
            (None: the first method's run folder, if any; ``"none"``, or no run folder at all:
            the column is n/a).
        workers: worker processes (1: in this process).
        examples: write one example scan report PNG per method.
        start_method: multiprocessing start method of the workers (None: ``fork``, or
            ``spawn`` when a run folder is involved, since a process forked after torch loaded
            a model may hang in torch's thread pool).
    """

    methods: list[MethodSpec]
    subjects: list[Subject]
    cohort: str = "test"
    starts: tuple[str, ...] = ("good",)
    motions: tuple[str, ...] = ("still",)
    repeats: int = 1
    seed: int = 0
    encoder_run: str | None = None
    workers: int = 1
    progress: bool = True
    examples: bool = True
    start_method: str | None = None
    population: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.methods:
            raise ValueError("no methods to run")
        if not self.subjects:
            raise ValueError("no subjects to run")
        for name, vals, allowed in (("start", self.starts, STARTS), ("motion", self.motions, MOTIONS)):
            bad = [v for v in vals if v not in allowed]
            if bad or not vals:
                raise ValueError(f"{name} must be among {list(allowed)}, got {list(vals)}")
        self.starts, self.motions = tuple(dict.fromkeys(self.starts)), tuple(dict.fromkeys(self.motions))
        check_counts(repeats=self.repeats, workers=self.workers)
        if self.encoder_run is None:
            self.encoder_run = next((m.run for m in self.methods if m.run), None)
        elif str(self.encoder_run).lower() in ("", "none"):  # asked for no encoder: the column is n/a
            self.encoder_run = None
        if self.start_method is None:
            self.start_method = "spawn" if self.encoder_run or any(m.run for m in self.methods) else "fork"


@dataclass(frozen=True)
class ScanJob:
    """One scan of the table: method x subject x start x motion x repeat."""

    method: MethodSpec
    subject: Subject
    start: str
    motion: str
    repeat: int
    seed: int
    render_seed: int

    @property
    def key(self) -> str:
        return f"{self.subject.subject_id}__{self.start}__{self.motion}__r{self.repeat}"

    def path(self, out: Path) -> Path:
        return out / "scans" / safe_name(self.method.name) / f"{self.key}.json"


def scan_seed(base: int, subject_id: str, start: str, motion: str, repeat: int) -> int:
    """Seed of a scan: the same for every method (paired), stable when subjects are added."""
    return (base + zlib.crc32(f"{subject_id}|{start}|{motion}|{repeat}".encode())) % (2 ** 31)


def make_jobs(cfg: Table1Config) -> list[ScanJob]:
    """Every scan, subject-major (a worker then rebuilds its simulation rarely)."""
    return [ScanJob(m, s, st, mo, r, scan_seed(cfg.seed, s.subject_id, st, mo, r), cfg.seed)
            for s in cfg.subjects for st in cfg.starts for mo in cfg.motions for r in range(cfg.repeats)
            for m in cfg.methods]


def _learned_options(options: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
    """The learned policies' runtime decision options (force guard, loop escape, thresholds),
    with a method's ``--option`` overrides."""
    from ...policies.learned.config import LearnedPolicyConfig
    return LearnedPolicyConfig(**dict(options)).decision_options()


def settings_of(cfg: Table1Config, encoder: FeatureEncoder | None) -> dict[str, Any]:
    """Everything that decides the scans' results (not ``workers``): compared on resume. A learned
    run's own runtime recommendations (``run.json`` ``runtime``) decide them too."""
    from ...policies.learned.run_folder import run_runtime
    return {"schema": SETTINGS_SCHEMA,
            "methods": [{"label": m.name, "policy": m.policy, "run": str(Path(m.run).resolve()) if m.run else None,
                         **({"options": _learned_options(m.options), "run_runtime": run_runtime(m.run)}
                            if takes_run_folder(m.policy) else {})}
                        for m in cfg.methods],
            "cohort": cfg.cohort,
            "subjects": [[s.subject_id, s.fingerprint()] for s in cfg.subjects],
            "starts": list(cfg.starts), "motions": list(cfg.motions), "repeats": cfg.repeats, "seed": cfg.seed,
            "encoder": None if encoder is None else encoder.name,
            "population": dict(cfg.population)}


def method_from_settings(entry: dict[str, Any]) -> MethodSpec:
    """The method a folder's ``settings.json`` entry describes (to continue or report it)."""
    opts = entry.get("options")
    return MethodSpec(entry["policy"], entry.get("run"), entry["label"],
                      tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in opts.items()))
                      if opts else ())


class ScanWorker:
    """What one process keeps between scans: the simulation, policies and the encoder.

    The simulation is rebuilt when the subject changes, its renderer seeded by the job's
    ``render_seed``, so a scan's images never depend on which scans a worker ran before it.
    """

    def __init__(self, encoder: FeatureEncoder | str | None, out: Path):
        self._encoder_spec, self.out = encoder, out
        self._encoder: FeatureEncoder | None = None
        self.env: ScanEnv | None = None
        self._fp: str | None = None
        self._policies: dict[MethodSpec, Any] = {}
        self._refs: dict[str, np.ndarray] = {}

    @property
    def encoder(self) -> FeatureEncoder | None:
        if self._encoder is None and self._encoder_spec is not None:
            spec = self._encoder_spec
            self._encoder = load_run_encoder(spec) if isinstance(spec, (str, Path)) else spec
        return self._encoder

    def env_for(self, subject: Subject, render_seed: int) -> ScanEnv:
        fp = f"{subject.fingerprint()}|{render_seed}"
        if self.env is None or fp != self._fp:
            self.env = ScanEnv()
            self.env.reset(subject, seed=render_seed)  # builds robot + renderer with this seed
            self._fp = fp
        return self.env

    def policy(self, m: MethodSpec):
        if m not in self._policies:
            self._policies[m] = m.make()
        return self._policies[m]

    def reference_features(self, subject_id: str) -> np.ndarray:
        if subject_id not in self._refs:
            img = read_reference(self.out, subject_id)
            self._refs[subject_id] = self.encoder.encode(img[None])[0]
        return self._refs[subject_id]

    def scan(self, job: ScanJob, keep_frames: bool = False) -> tuple[dict[str, Any], list[np.ndarray]]:
        """Run one scan; its JSON record and (when needed) its frames."""
        t0 = time.perf_counter()
        env = self.env_for(job.subject, job.render_seed)
        frames: list[np.ndarray] = []
        forces: list[float] = []
        source: list[str] = []
        need_frames = keep_frames or self.encoder is not None

        def on_reset(obs: dict, info: dict) -> None:
            if need_frames:
                frames.append(obs["image"])

        def on_step(obs: dict, info: dict, dec) -> None:
            on_reset(obs, info)
            if dec.action != "stop":  # a stop takes no time: its sample would count no seconds
                total = obs.get("total_force_n")
                forces.append(float(total if total is not None else info["contact_force_n"]))
                source.append("total_force_n" if total is not None else "contact_force_n")

        res = run_scan(env, self.policy(job.method), job.subject, job.start,
                       None if job.motion == "still" else job.motion, job.seed, on_step=on_step, on_reset=on_reset)
        period = env.config.decision_period_s
        cos = None
        if self.encoder is not None and frames:
            cos = cosine_max(self.encoder.encode(np.stack(frames)), self.reference_features(job.subject.subject_id))
        rec = {**res.to_dict(), "method": job.method.name, "run": job.method.run, "repeat": job.repeat,
               "decision_period_s": period, "force": scan_force_figures(forces, period),
               "force_source": source[0] if source else None, "force_samples": [round(f, 3) for f in forces],
               "cosine": cos, "wall_s": round(time.perf_counter() - t0, 2)}
        return rec, frames

    def reference(self, subject: Subject, seed: int, render_seed: int) -> tuple[np.ndarray, dict[str, Any]]:
        """The expert's final ICA view on ``subject`` (good start, still); if the expert does
        not end on one, the rendered ICA target view."""
        from ...env.scoring import ica_target_view
        env = self.env_for(subject, render_seed)
        frames: list[np.ndarray] = []
        res = run_scan(env, make_policy("expert"), subject, "good", None, seed,
                       on_step=lambda o, i, d: frames.append(o["image"]),
                       on_reset=lambda o, i: frames.append(o["image"]))
        if res.final_ica:
            return frames[-1], {"kind": "expert final ICA view", "expert_steps": res.steps}
        T = ica_target_view(env.anatomy, env.config.scoring)
        img = env.renderer.render(T, force_n=env.config.press_force_n).image
        return img, {"kind": "ICA target view (the expert did not end on an ICA view)", "expert_failure": res.failure}


_WORKER: ScanWorker | None = None


def _init_worker(encoder: FeatureEncoder | str | None, out: Path) -> None:
    global _WORKER
    _WORKER = ScanWorker(encoder, out)
    try:
        import torch
        torch.set_num_threads(1)  # the worker processes already share the cores
    except ImportError:
        pass


def _do(task: tuple) -> tuple:
    kind, arg = task
    if kind == "ref":
        subject, seed, render_seed = arg
        img, meta = _WORKER.reference(subject, seed, render_seed)
        return kind, subject.subject_id, img, meta
    rec, _ = _WORKER.scan(arg)
    return kind, arg, rec, None


def _execute(tasks: list[tuple], cfg: Table1Config, encoder, out: Path,
             executor: Executor | None = None) -> Iterator[tuple]:
    """Run tasks on ``executor``, else in this process or in ``cfg.workers`` processes; yield
    results as they come. Each worker process builds its :class:`ScanWorker` once per batch."""
    ex = executor or LocalPool(cfg.workers, cfg.start_method)
    yield from ex.map_unordered(_do, tasks, init=(_init_worker, (encoder, out)))


def _check_rebuilt(cfg: Table1Config, encoder: FeatureEncoder | None, folder: dict[str, Any], asked: set[str],
                   pending: set[str]) -> None:
    """A folder's method that this run did not name but must still scan for has to decide as it
    did when the folder was made (its run folder's runtime recommendation may have changed)."""
    rebuilt = [m for m in cfg.methods if m.name in pending - asked]
    if not rebuilt:
        return
    now = {e["label"]: e for e in settings_of(replace(cfg, methods=rebuilt), encoder)["methods"]}
    for e in folder["methods"]:
        if e["label"] in now and now[e["label"]] != e:
            raise ValueError(f"method {e['label']!r} of the report folder has scans to run, but it no longer "
                             "decides as when the folder was made (its run folder or options changed): name it "
                             "on the command line to see the difference, or use another --out")


def run_table1(cfg: Table1Config, out: str | Path, encoder: FeatureEncoder | None = None,
               executor: Executor | None = None) -> list[dict[str, Any]]:
    """Run (or continue) the scans of ``cfg`` into ``out``; every scan's record, job order. The
    scans run on ``executor`` (a Dask cluster, say), else in ``cfg.workers`` local processes;
    this process writes every record.

    A folder made with other methods keeps them: ``cfg.methods`` becomes the folder's methods
    (theirs first, then those ``cfg`` adds), and the records cover all of them.

    ``encoder`` overrides ``cfg.encoder_run`` (tests, or an encoder made elsewhere).
    """
    out = Path(out)
    # Workers load a run folder's encoder themselves (a model is not shared across a fork).
    enc_arg: FeatureEncoder | str | None = encoder
    if encoder is None and cfg.encoder_run is not None:
        encoder = load_run_encoder(cfg.encoder_run)  # fail fast, and name it in the settings
        enc_arg = cfg.encoder_run
    for m in cfg.methods:
        m.make()  # fail fast on a policy that cannot be built (bad run folder, missing model)
    folder = open_folder(out, settings_of(cfg, encoder))
    asked = {m.name for m in cfg.methods}
    # The folder's other methods join the run (their saved scans resume, nothing reruns) and
    # the report; ``cfg.methods`` becomes the folder's, in its order.
    cfg.methods = [next(m for m in cfg.methods if m.name == e["label"]) if e["label"] in asked
                   else method_from_settings(e) for e in folder["methods"]]
    remove_interrupted_writes(out)
    if encoder is not None:
        todo = [("ref", (s, cfg.seed, cfg.seed)) for s in cfg.subjects
                if not reference_path(out, s.subject_id).is_file()]
        for _, sid, img, meta in tqdm(_execute(todo, cfg, enc_arg, out, executor), total=len(todo),
                                      desc="expert reference views", unit="subject",
                                      disable=not cfg.progress or not todo):
            write_reference(out, sid, img, meta)
    jobs = make_jobs(cfg)
    records: dict[tuple[str, str], dict[str, Any]] = {}
    for j in jobs:
        rec = read_scan(j.path(out))
        if rec is not None:
            records[j.method.name, j.key] = rec
    todo = [("scan", j) for j in jobs if (j.method.name, j.key) not in records]
    _check_rebuilt(cfg, encoder, folder, asked, {j.method.name for _, j in todo})
    bar = tqdm(total=len(jobs), initial=len(records), desc="Table I scans", unit="scan", disable=not cfg.progress)
    for _, job, rec, _ in _execute(todo, cfg, enc_arg, out, executor):
        write_scan(job.path(out), rec)
        records[job.method.name, job.key] = rec
        bar.update(1)
        bar.set_postfix(method=job.method.name, final="ok" if rec["final_ica"] else rec["failure"])
    bar.close()
    return [records[j.method.name, j.key] for j in jobs]
