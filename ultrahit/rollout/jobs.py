"""What every resumable dataset program shares: one environment per worker process, jobs that
report a failure instead of ending the run, the recipe check that refuses a resume redefining a
saved job, the executor that runs the jobs (a local pool, or a Dask cluster: :mod:`.executors`),
and the single writer that commits one episode per job.

``ultrahit generate`` (expert demonstrations) and ``ultrahit views`` (views around the expert's
paths) are both a list of jobs, each a function of its definition alone, whose results the
parent process writes as episodes noting their job id; a resumed run skips the ids it finds.
"""
from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ..core.settings import setting_changes
from ..data import DatasetWriter
from ..env import ScanEnv
from .executors import Executor, LocalPool

JOB_TAG = "job:"  # episode-notes token naming the job an episode records

_ENV: ScanEnv | None = None


def worker_env() -> ScanEnv:
    """This process's environment, built on first use and reused by every job it runs (an
    episode depends on its job alone: ``ScanEnv.reset`` restarts what carries over)."""
    global _ENV
    if _ENV is None:
        _ENV = ScanEnv()
    return _ENV


def guarded(fn: Callable[..., dict[str, Any]], args: tuple) -> dict[str, Any]:
    """``fn(*args)``, or ``{"job": args[0], "error": ...}`` when the job cannot be done (an
    unreachable start pose): one bad job must not end a run of thousands."""
    try:
        return fn(*args)
    except (ValueError, RuntimeError) as e:
        return {"job": args[0], "error": f"{type(e).__name__}: {e}"}


def jobs_in(episodes: Iterable[dict[str, Any]]) -> set[str]:
    """Job ids named in the notes of episode rows."""
    out = set()
    for ep in episodes:
        for token in str(ep.get("notes", "")).split():
            if token.startswith(JOB_TAG):
                out.add(token[len(JOB_TAG):])
    return out


def merge_recipe(root: Path, path: Path, now: dict[str, Any], made: str) -> dict[str, Any] | None:
    """The recipe to record at ``path`` (old and new jobs), or None when ``root`` holds none
    (made before recipes were recorded). Refuses, naming the settings that differ, a resume that
    would redefine a job ``root`` already holds: job ids match, so the new settings would apply
    to some episodes and not to others. Adding jobs is allowed. ``made``: "generated", "rendered"."""
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    changed = [i for i, d in now["jobs"].items() if i in saved["jobs"] and saved["jobs"][i] != d]
    if changed:
        diff = setting_changes(saved["settings"], now["settings"])
        raise ValueError(f"{root} was {made} with other settings ({', '.join(diff)}): {len(changed)} of its "
                         f"jobs would change (e.g. {changed[0]}); resume it with the same options, "
                         "or use another --out")
    return {**saved, "settings": now["settings"], "jobs": {**saved["jobs"], **now["jobs"]}}


@contextmanager
def results(fn: Callable[..., dict[str, Any]], args: list[tuple], workers: int,
            executor: Executor | None = None) -> Iterator[Iterator[dict[str, Any]]]:
    """The results of ``fn`` over ``args`` (each guarded), as they finish, from ``executor``
    (a :class:`.executors.DaskCluster`, say), else in this process (``workers == 1``) or a pool of
    ``workers`` processes; the pool is ended on leaving, whatever happened (an executor passed
    in stays open: its owner closes it)."""
    ex = executor or LocalPool(workers, "fork", maxtasksperchild=40)
    done = ex.map_unordered(_guarded_star, [(fn, a) for a in args])
    try:
        yield done
    finally:
        done.close()


def _guarded_star(fa: tuple[Callable[..., dict[str, Any]], tuple]) -> dict[str, Any]:
    return guarded(*fa)


def write_episode(writer: DatasetWriter, out: dict[str, Any], operator: str, notes: str) -> int:
    """One job's frames as one episode (its stage-2 start marked); returns the frame count."""
    job = out["job"]
    writer.start_episode(subject_id=job.subject_id, subject_json=out["subject_json"], start_condition=job.start,
                         motion_json=out["motion_json"], operator=operator, split=job.split,
                         notes=f"{JOB_TAG}{job.job_id} {notes}")
    stage2 = None
    for i, fr in enumerate(out["frames"]):
        if stage2 is None and int(fr["label.stage"][0]) == 2:
            stage2 = i
        writer.add_frame(fr)
    writer.save_episode(success=out["success"], stage2_start_frame=stage2)
    return len(out["frames"])


def completed(done: Iterable[dict[str, Any]], bar: Any, errors: list[str]) -> Iterator[dict[str, Any]]:
    """The results of the jobs that succeeded, each counted on the progress ``bar``; a failed
    job is reported, appended to ``errors`` and skipped."""
    for out in done:
        bar.update(1)
        if "error" in out:
            errors.append(f"{out['job'].job_id}: {out['error']}")
            bar.write(f"job {out['job'].job_id} failed and was skipped: {out['error']}")
            continue
        yield out

