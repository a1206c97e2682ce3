"""Scripted trials: batches of closed-loop scans over many subjects, in the background.

A batch never touches the live robot: it runs on one worker thread with its own
:class:`~ultrahit.env.ScanEnv`, using :func:`ultrahit.rollout.scan.run_scan` (so the
numbers are the same as ``ultrahit trials``). Batches run one at a time in submission order;
each reports progress, a results table (one row per scan) and the Table-I summary, and can be
cancelled between two decisions.

A batch that names a Dask scheduler (``cluster``, docs/cluster.md) runs its scans there instead,
as tasks of the job ``ultrahit trials --cluster`` runs (:func:`ultrahit.evaluation.trials.trial_job`,
in the console's simulator configuration, each scan's renderer seeded by its own seed); this
thread still writes every row, in job order, and a cancel takes effect at the next finished scan.
"""
from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Iterator

from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.evaluation.trials import summarize
from ultrahit.rollout.scan import run_scan

from .errors import Conflict, InvalidRequest, NotFound
from .heap import return_freed_memory
from .policies import PolicyPool
from .subjects import SubjectCatalog

log = logging.getLogger(__name__)


class _Cancelled(Exception):
    pass


@dataclass(frozen=True)
class TrialSpec:
    """A batch: every subject x start x motion x repeat, scan seeds as in ``run_trials``."""

    policy: str
    subjects: tuple[str, ...]
    starts: tuple[str, ...] = ("good",)
    motions: tuple[str, ...] = ("still",)
    repeats: int = 1
    seed: int = 0
    run: str | None = None  # run folder of a learned policy (None: the console's default)
    cluster: str | None = None  # a Dask scheduler's address (tcp://HOST:PORT): the scans run there

    @property
    def total(self) -> int:
        return len(self.subjects) * len(self.starts) * len(self.motions) * self.repeats


@dataclass
class TrialJob:
    trial_id: str
    spec: TrialSpec
    state: str = "queued"  # queued | running | done | cancelled | failed
    completed: int = 0
    current: str | None = None
    results: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] | None = None
    error: str | None = None
    submitted_at: float = field(default_factory=time.time)
    started_at: float | None = None
    ended_at: float | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    run_folder: str | None = None  # the run folder the learned policy loaded (resolved)

    def public(self, with_results: bool = True) -> dict[str, Any]:
        s = self.spec
        d = {"trial_id": self.trial_id, "state": self.state, "policy": s.policy, "run": s.run,
             "run_folder": self.run_folder, "cluster": s.cluster, "subjects": list(s.subjects),
             "starts": list(s.starts), "motions": list(s.motions), "repeats": s.repeats, "seed": s.seed,
             "total": s.total, "completed": self.completed, "progress": round(self.completed / s.total, 4),
             "current": self.current, "summary": self.summary, "error": self.error,
             "submitted_at": self.submitted_at, "started_at": self.started_at, "ended_at": self.ended_at}
        if with_results:
            d["results"] = list(self.results)
        return d


class TrialManager:
    """Queue and worker of scripted-trial batches (thread-safe)."""

    def __init__(self, catalog: SubjectCatalog, env_config: EnvConfig | None = None, keep: int = 50,
                 max_scans: int = 2000, pool: PolicyPool | None = None):
        self.catalog = catalog
        self.pool = pool or PolicyPool()
        self.env_config = env_config or EnvConfig()
        self.keep = keep
        self.max_scans = max_scans
        self._jobs: dict[str, TrialJob] = {}
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._q: queue.Queue[TrialJob | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="trials", daemon=True)
        self._thread.start()

    def submit(self, spec: TrialSpec) -> dict[str, Any]:
        """Validate and queue a batch; InvalidRequest names the bad field. A learned policy's
        run folder is loaded here, so a missing or mismatched one is refused now (404 / 422 /
        409, :meth:`PolicyPool.take_requested`) rather than failing the batch later."""
        self.pool.key(spec.policy, spec.run)  # unknown policy, or a run folder it does not take
        for sid in spec.subjects:
            self.catalog.validate(sid)
        if spec.total > self.max_scans:
            raise InvalidRequest(f"a batch of {spec.total} scans is more than the {self.max_scans} allowed")
        if spec.cluster is not None:  # (whether its scheduler answers, the batch finds out when it starts)
            from ultrahit.rollout.executors import LOCAL, check_address, import_distributed
            try:
                if check_address(spec.cluster) == LOCAL:
                    raise ValueError("cluster: give the address of a running Dask scheduler (tcp://HOST:PORT)")
                import_distributed()
            except ValueError as e:
                raise InvalidRequest(str(e)) from None
        pol, key = self.pool.take_requested(spec.policy, spec.run)
        self.pool.give_back(key, pol)
        with self._lock:
            tid = f"T{next(self._ids):04d}"
            job = TrialJob(tid, spec, run_folder=key[1])
            self._jobs[tid] = job
            self._trim()
        self._q.put(job)
        return job.public()

    def _trim(self) -> None:
        done = [j for j in self._jobs.values() if j.state in ("done", "cancelled", "failed")]
        for j in sorted(done, key=lambda j: j.submitted_at)[:max(0, len(self._jobs) - self.keep)]:
            del self._jobs[j.trial_id]

    def get(self, trial_id: str) -> dict[str, Any]:
        with self._lock:
            job = self._jobs.get(trial_id)
            if job is None:
                raise NotFound(f"no scripted trial {trial_id!r}")
            return job.public()

    def list(self) -> list[dict[str, Any]]:
        with self._lock:
            return [j.public(with_results=False) for j in self._jobs.values()]

    def cancel(self, trial_id: str) -> dict[str, Any]:
        with self._lock:
            job = self._jobs.get(trial_id)
            if job is None:
                raise NotFound(f"no scripted trial {trial_id!r}")
            if job.state not in ("queued", "running"):
                raise Conflict(f"trial {trial_id} is already {job.state}")
            job.cancel.set()
            if job.state == "queued":
                job.state, job.ended_at = "cancelled", time.time()
            return job.public(with_results=False)

    def shutdown(self) -> None:
        with self._lock:
            for j in self._jobs.values():
                j.cancel.set()
        self._q.put(None)
        self._thread.join(timeout=10)

    def _cluster_scans(self, s: TrialSpec, jobs: list[tuple]) -> Iterator[Any]:
        """The batch's scans on the Dask scheduler ``s.cluster``, in job order (connected at the
        first one: an unreachable scheduler fails the batch with a one-line error)."""
        from ultrahit.evaluation.trials import trial_job
        from ultrahit.policies.registry import takes_run_folder
        from ultrahit.rollout.executors import DaskCluster
        kwargs: dict[str, Any] = {}
        if takes_run_folder(s.policy):  # the run folder by its path, the same on every worker
            from ultrahit.policies.learned.run_folder import default_run_dir
            kwargs["run"] = self.pool.key(s.policy, s.run)[1] or str(default_run_dir())
            kwargs["backend"] = self.pool.backend  # the same networks as a batch run here
        args = [(s.policy, kwargs, self.catalog.resolve(sid), st, None if m == "still" else m,
                 s.seed + 1000 * r + i, self.env_config) for i, (sid, st, m, r) in enumerate(jobs)]
        with DaskCluster(s.cluster, log=log.warning) as ex:
            yield from ex.map_ordered(trial_job, args)

    # --- worker ------------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            if job.cancel.is_set():
                continue
            # One environment per batch, let go when it ends: kept, it would hold its last
            # subject's world (physics, renderer, anatomy: ~110 MB) while no batch runs. A new
            # one costs the batch a robot build; its scans rebuild their renderers anyway.
            self._run_job(job, ScanEnv(self.env_config))
            return_freed_memory()  # (its scans rebuilt a renderer each)

    def _run_job(self, job: TrialJob, env: ScanEnv) -> None:
        s = job.spec
        with self._lock:
            job.state, job.started_at = "running", time.time()

        def check(_obs: dict, _info: dict, _dec: Any) -> None:
            if job.cancel.is_set():
                raise _Cancelled()
            time.sleep(0)  # let the real-time simulation thread have the interpreter

        policy, key = None, None
        jobs = [(sid, st, m, r) for sid in s.subjects for st in s.starts for m in s.motions
                for r in range(s.repeats)]
        remote = self._cluster_scans(s, jobs) if s.cluster is not None else None
        try:
            if remote is None:
                policy, key = self.pool.take(s.policy, s.run)
            for i, (sid, st, m, r) in enumerate(jobs):
                if job.cancel.is_set():
                    raise _Cancelled()
                with self._lock:
                    job.current = f"{sid} {st} {m} #{r}"
                if remote is not None:
                    res = next(remote)
                    if job.cancel.is_set():
                        raise _Cancelled()
                else:
                    subj = self.catalog.resolve(sid)
                    # The renderer seeded per scan as `ultrahit trials` and the cluster path seed it, so
                    # a batch gives the same figures wherever it runs (a repeated subject otherwise
                    # keeps its renderer's speckle stream across scans).
                    sd = s.seed + 1000 * r + i
                    res = run_scan(env, policy, subj, st, None if m == "still" else m, seed=sd, render_seed=sd,
                                   on_step=check)
                row = res.to_dict()
                row["n_actions"] = len(row.pop("actions"))
                with self._lock:
                    job.results.append(row)
                    job.completed += 1
            state = "done"
        except _Cancelled:
            state = "cancelled"
        except Exception as e:  # a failing policy ends its batch, not the console
            log.exception("trial %s failed", job.trial_id)
            state, job.error = "failed", f"{type(e).__name__}: {e}"
        finally:
            if remote is not None:
                remote.close()  # cancels the scans still out and closes the connection
        if policy is not None and key is not None:
            self.pool.give_back(key, policy)
        with self._lock:
            job.state, job.current, job.ended_at = state, None, time.time()
            if job.results:
                from ultrahit.rollout.scan import ScanResult
                rs = [ScanResult(**{k: v for k, v in r.items() if k != "n_actions"}) for r in job.results]
                job.summary = summarize(rs)
