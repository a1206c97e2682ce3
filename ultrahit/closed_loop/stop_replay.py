"""Stage-2 stop traces: the learned policy's own stage-2 trajectories, recorded with its stop
switched off, and the exact replay of any stop rule over them.

The Corrective Gate and the Adaptive Corrector never read the Stop Model, so up to the decision
where a stop rule fires, the policy's stage-2 trajectory is the same whatever that rule is. A
scan rolled out with the stage-2 stop switched off (to the timeout or the sonographer's manual
abort) therefore holds the outcome of *every* stop rule: the first decision at which the rule
fires ends the scan, a success exactly when the success test (``ica_longitudinal``, the
environment's Final-ICA) holds at that pose; a rule that never fires is a timeout. One set of
rollouts scores any head and threshold without another closed-loop scan.

Each stage-2 decision records the Stop Model's pooled features of the newest frame (the frozen
encoder the heads share, so a new head needs no image), the current head's P(stop), and the
ground truth at that pose (training labels and evaluation only, never a policy input).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from ..anatomy import Population
from ..env import EnvConfig, ScanEnv
from ..policies.learned.history import preprocess
from ..policies.learned.policy import UltraHiTPolicy
from ..rollout.executors import Executor, LocalPool, batch_cache
from ..rollout.scan import ScanTally
from .dagger.rollout import CONDITIONS

NEVER = 2.0  # a stage-2 threshold no probability reaches: the stop switched off


@dataclass(frozen=True)
class TraceJob:
    """One stage-2 trace: a subject under one start x motion condition."""

    job_id: str
    subject_id: str
    start: str
    motion: str
    seed: int


@dataclass
class StopTrace:
    """The stage-2 decisions of one scan (``n`` rows; ``n = 0`` when stage 2 never began)."""

    job: TraceJob
    features: np.ndarray  # [n, F] float32, the Stop Model encoder's features of the newest frame
    stop_prob: np.ndarray  # [n] the run's own stage-2 P(stop)
    reached: np.ndarray  # [n] bool, the success test at that pose
    stage2_score: np.ndarray  # [n] ground-truth stage-2 view score
    guard: np.ndarray  # [n] bool, the force guard decided (the Stop Model is not asked there)
    end: str  # how the scan ended: timeout, aborted, or stage-1 (stage 2 never began)
    images: np.ndarray | None = None  # [n, S, S] uint8, the newest frame as the Stop Model sees it (optional)

    def decided(self) -> np.ndarray:
        """Rows at which the Stop Model is asked (every decision but the force guard's)."""
        return ~self.guard

    def save(self, path: Path) -> None:
        tmp = path.with_name(path.name + ".tmp.npz")
        extra = {} if self.images is None else {"images": self.images}
        np.savez(tmp, features=self.features, stop_prob=self.stop_prob, reached=self.reached,
                 stage2_score=self.stage2_score, guard=self.guard, end=np.array(self.end), **extra,
                 job=np.array([self.job.job_id, self.job.subject_id, self.job.start, self.job.motion,
                               str(self.job.seed)]))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> "StopTrace":
        z = np.load(path)
        jid, sid, start, motion, seed = (str(v) for v in z["job"])
        return cls(TraceJob(jid, sid, start, motion, int(seed)), z["features"], z["stop_prob"],
                   z["reached"].astype(bool), z["stage2_score"], z["guard"].astype(bool), str(z["end"]),
                   z["images"] if "images" in z else None)


def trace_jobs(split: str, subject_ids: Sequence[str], per_subject: int | None = None, seed: int = 0) -> list[TraceJob]:
    """Traces of ``subject_ids``. ``per_subject=None``: the val check's scans (every start x motion
    condition, condition by condition, seed ``seed + 7919 + i`` as
    :func:`~ultrahit.closed_loop.dagger.evaluate.val_scans`), so the replay of the run's own rule can be set
    beside that check. Otherwise ``per_subject`` scans each, the conditions cycled over all scans
    (every condition equally often), seeds drawn."""
    if per_subject is None:
        return [TraceJob(f"{split}-{st}-{mo}-{sid}", sid, st, mo, seed + 7919 + i)
                for st, mo in CONDITIONS for i, sid in enumerate(subject_ids)]
    rng = np.random.default_rng([seed, 4111])
    return [TraceJob(f"{split}-{sid}-{k}", sid, *CONDITIONS[(i * per_subject + k) % len(CONDITIONS)],
                     int(rng.integers(2**31)))
            for i, sid in enumerate(subject_ids) for k in range(per_subject)]


class _NoStage2Stop(UltraHiTPolicy):
    """The run's policy with its stage-2 stop switched off (stage 1 unchanged); the return to
    the best view, itself a stop, is off too, so a trace runs to the timeout."""

    def __init__(self, **kwargs: Any) -> None:
        # torch: the trace reads the Stop Model's width off its module
        super().__init__(**{**kwargs, "revisit_after_s": None, "backend": "torch"})

    def stop_threshold(self) -> float:
        return NEVER if self.stage == 2 else super().stop_threshold()


def record_trace(env: ScanEnv, policy: UltraHiTPolicy, job: TraceJob, population: Population,
                 image_size: int | None = None) -> StopTrace:
    """Roll ``job`` out with ``policy`` (whose stage-2 stop must be off) and record its stage 2;
    with ``image_size`` also each frame preprocessed as a Stop Model of that input size sees it."""
    subject = population.subject(job.subject_id)
    obs, info = env.reset(subject, start=job.start, motion=None if job.motion == "still" else job.motion, seed=job.seed,
                          render_seed=job.seed)  # (whichever worker runs the job)
    policy.reset({"subject_id": subject.subject_id, "start": job.start, "seed": job.seed})
    key = policy.models.encoder_keys["stop"]
    tally = ScanTally()
    feats: list[np.ndarray] = []
    probs: list[float] = []
    reached: list[bool] = []
    score: list[float] = []
    guard: list[bool] = []
    images: list[np.ndarray] = []
    while True:
        in_stage2 = policy.stage == 2 and obs["stage"] == 2
        dec = policy.act(obs, None)  # never reads info
        if in_stage2:
            f = policy.history.features(key, newest_only=True)
            feats.append(np.asarray(f[0], dtype=np.float32))
            probs.append(policy.stop_prob())  # unrounded (the decision's extras round it for display)
            reached.append(bool(info["view"].ica_longitudinal))
            score.append(float(info["view"].stage2))
            guard.append(bool(dec.extras.get("force_guard", False)))
            if image_size:
                images.append(np.rint(preprocess(obs["image"], image_size)[0, 0] * 255.0).astype(np.uint8))
        tally.note_action(dec.action, obs["stage"])
        obs, info = env.step(dec.action)
        if tally.note_outcome(info):
            info.update(done=True, reason="aborted")
        if info["done"]:
            break
    width = policy.models.stop.head.in_features  # the torch backend's models (the traces load with it)
    end = str(info.get("reason")) if feats else "stage-1"
    return StopTrace(job, np.array(feats, np.float32).reshape(-1, width), np.array(probs, np.float32),
                     np.array(reached, bool), np.array(score, np.float32), np.array(guard, bool), end,
                     np.array(images, np.uint8).reshape(-1, image_size, image_size) if image_size else None)


_ENV: ScanEnv | None = None
_POLICY: dict[str, UltraHiTPolicy] = batch_cache({})  # per worker process and batch


def _worker(args: tuple) -> StopTrace:
    global _ENV
    job, run, options, pop_seed, pop_size, max_time, image_size = args
    if _ENV is None or _ENV.config.max_scan_time_s != (max_time or EnvConfig().max_scan_time_s):
        _ENV = ScanEnv(EnvConfig(max_scan_time_s=max_time) if max_time else None)
    key = repr((run, sorted(options.items())))
    if key not in _POLICY:
        _POLICY[key] = _NoStage2Stop(run=run, device="cpu", **options)
    return record_trace(_ENV, _POLICY[key], job, Population(seed=pop_seed, size=pop_size), image_size)


def _has(path: Path, image_size: int | None) -> bool:
    """A recorded trace is there (with images of ``image_size`` when asked for)."""
    if not path.is_file():
        return False
    if not image_size:
        return True
    with np.load(path) as z:
        return "images" in z and (len(z["images"]) == 0 or z["images"].shape[-1] == image_size)


def collect_traces(run: str | Path, jobs: Iterable[TraceJob], folder: Path, options: dict[str, Any] | None = None,
                   population: Population | None = None, workers: int = 1, progress: bool = True,
                   desc: str = "stage-2 traces", max_scan_time_s: float | None = None,
                   image_size: int | None = None, executor: Executor | None = None) -> list[StopTrace]:
    """Record (or load, when already in ``folder``) the trace of every job; resumable per job.
    ``options`` are the policy's runtime options (its defaults where absent). The scans run on
    ``executor`` (a Dask cluster, say), else in ``workers`` local processes; this process saves
    every trace."""
    pop = population or Population()
    folder.mkdir(parents=True, exist_ok=True)
    jobs = list(jobs)
    todo = [j for j in jobs if not _has(folder / f"{j.job_id}.npz", image_size)]
    args = [(j, str(run), dict(options or {}), pop.seed, pop.size, max_scan_time_s, image_size) for j in todo]
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=desc, unit="scan", disable=not progress)
    it = (executor or LocalPool(workers, "fork")).map_unordered(_worker, args)
    try:
        for tr in it:
            tr.save(folder / f"{tr.job.job_id}.npz")
            bar.update(1)
    finally:
        it.close()
        bar.close()
    return [StopTrace.load(folder / f"{j.job_id}.npz") for j in jobs]


# ----------------------------------------------------------------------------- replay

def first_stop(prob: np.ndarray, threshold: float, consecutive: int = 1) -> int | None:
    """Index of the first decision at which ``prob >= threshold`` has held for ``consecutive``
    decisions in a row (the rule fires there), or ``None``."""
    ok = np.asarray(prob) >= threshold
    if consecutive > 1 and len(ok):
        ok = np.convolve(ok.astype(np.int64), np.ones(consecutive, np.int64), "full")[: len(ok)] >= consecutive
    hit = np.flatnonzero(ok)
    return int(hit[0]) if len(hit) else None


@dataclass(frozen=True)
class ReplayResult:
    """Replayed outcomes of one stop rule over a set of traces."""

    n: int
    final_ica: int  # fired on a pose that passes the success test
    never: int  # never fired: the scan times out (or was aborted)
    wrong: int  # fired on a pose that fails the success test
    reachable: int  # traces that pass the success test at some stage-2 decision (a perfect stop)

    def to_dict(self) -> dict[str, int]:
        return {"n": self.n, "final_ica": self.final_ica, "never": self.never, "wrong": self.wrong,
                "reachable": self.reachable}


def replay(traces: Sequence[StopTrace], probs: Sequence[np.ndarray], threshold: float,
           consecutive: int = 1) -> ReplayResult:
    """Final-ICA of the rule "stop once P >= threshold for ``consecutive`` decisions" on every
    trace. ``probs[i]`` has one value per row of trace ``i``; the force guard's rows are skipped,
    as the policy skips the Stop Model there."""
    ok = never = 0
    for tr, p in zip(traces, probs):
        asked = tr.decided()
        i = first_stop(np.asarray(p)[asked], threshold, consecutive)
        if i is None:
            never += 1
        elif tr.reached[asked][i]:
            ok += 1
    n = len(traces)
    return ReplayResult(n, ok, never, n - ok - never, sum(bool(t.reached.any()) for t in traces))


def threshold_grid() -> np.ndarray:
    return np.round(np.arange(0.05, 0.951, 0.025), 3)


def choose_rule(traces: Sequence[StopTrace], probs: Sequence[np.ndarray],
                consecutive: Sequence[int] = (1, 2, 3)) -> tuple[float, int, ReplayResult]:
    """The (threshold, consecutive) with the most replayed Final-ICA. Ties go to the shorter wait,
    then to the middle of the longest run of neighbouring thresholds that tie (the widest margin
    on both sides, so a small shift of the probabilities costs the least)."""
    grid = threshold_grid()
    best: tuple[int, int, float] | None = None
    for k in sorted(consecutive):
        scores = np.array([replay(traces, probs, float(t), k).final_ica for t in grid])
        top = int(scores.max())
        if best is not None and top <= best[0]:
            continue
        runs, start = [], None
        for i, s in enumerate(np.append(scores, -1)):
            if s == top and start is None:
                start = i
            elif s != top and start is not None:
                runs.append((start, i))
                start = None
        a, b = max(runs, key=lambda r: r[1] - r[0])
        best = (top, k, float(grid[(a + b - 1) // 2]))
    assert best is not None
    return best[2], best[1], replay(traces, probs, best[2], best[1])
