"""Cluster executor benchmark: the same jobs through the local process pool and through a Dask
cluster on loopback (what ``--cluster local`` starts), in one run.

    .venv/bin/python bench/bench_cluster.py [--workers 2] [--subjects 6] [--table1-subjects 4]
                                            [--tasks 200] [--no-fault] [--json PATH]

Prints, for both executors:

- scheduling overhead per task: ``--tasks`` empty tasks, wall time per task (``workers`` of
  them in flight), and the cluster's start-up time (its worker processes started, and the job
  modules imported in them: what a pool's forked workers inherit from the driver, and what a
  long-lived cluster's workers pay once);
- ``generate`` throughput on the first jobs of ``generate --preset cpu`` (its ``--subjects``
  first training subjects, two scans each), scans/min and the ratio cluster / pool, the
  seconds a scan spends inside its worker and the share of the workers' time spent inside jobs
  (the rest: starting the workers, scheduling, the run's tail), whether both datasets hold the
  same episodes, and per scan: the bytes sent to a worker (the pickled
  job), the bytes sent back (the pickled result: frames and labels), the images' share of them,
  the bytes the dataset stores (frames with PNG images: what a worker writing shards on shared
  storage would move instead) and the driver's time to write the episode (where the single
  writer saturates);
- ``table1`` throughput (rule-based and rule-based + explore on ``--table1-subjects`` test
  subjects), scans/min, the ratio, the seconds inside the worker and the share as above, the
  bytes of a scan's job and of its record, and whether both executors gave the same records;
- the fault run (unless ``--no-fault``): the same generate on the cluster, one busy worker
  killed (SIGKILL, by its pid) as soon as the first episode is saved; workers lost, jobs
  rescheduled, episodes lost and duplicated.

Figures are printed (and written to ``--json``); nothing is asserted (the tests check the
behaviour). The pool runs first, the cluster after, on the same machine: on a shared machine
the ratio carries the drift of the other load between the two. Smallest run (a check that it
works, not a measurement): ``--subjects 1 --table1-subjects 1 --tasks 20``.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import os
import pickle
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import ultrahit.evaluation.table1.run as t1run  # noqa: E402
import ultrahit.rollout.generate as gen  # noqa: E402
from ultrahit.anatomy import Population  # noqa: E402
from ultrahit.data import DatasetReader  # noqa: E402
from ultrahit.evaluation.table1.run import Table1Config, parse_methods, run_table1  # noqa: E402
from ultrahit.rollout.executors import DaskCluster, Executor, LocalPool  # noqa: E402
from ultrahit.rollout.jobs import _guarded_star, jobs_in  # noqa: E402

IMAGE_KEY = "observation.images.ultrasound"
JOB_MODULES = ("ultrahit.rollout.generate", "ultrahit.evaluation.table1.run")  # what the jobs run


def _noop(x: int) -> int:
    return x


def overhead(ex: Executor, n: int) -> float:
    """Wall seconds per empty task (after a warm-up batch)."""
    list(ex.map_unordered(_noop, range(2 * ex.workers)))
    t = time.perf_counter()
    assert sorted(ex.map_unordered(_noop, range(n))) == list(range(n))
    return (time.perf_counter() - t) / n


def _import(names: tuple[str, ...]) -> None:
    for name in names:
        importlib.import_module(name)


def _busy_worker_pid(ex: DaskCluster) -> int | None:
    """The process id of a worker running a task, None when none is (the last jobs are in)."""
    busy = [w for w, keys in ex.client.processing().items() if keys]
    return ex.client.run(os.getpid, workers=busy[:1])[busy[0]] if busy else None


def start_cluster(workers: int) -> tuple[DaskCluster, float]:
    """``--cluster local``'s cluster, its workers having imported the job modules; the seconds
    that took."""
    t = time.perf_counter()
    ex = DaskCluster("local", workers=workers)
    ex.client.run(_import, JOB_MODULES)
    return ex, time.perf_counter() - t


class _Timed:
    """A job function that also returns the seconds it ran in its worker (``task_s``)."""

    def __init__(self, fn: Any):
        self.fn = fn

    def __call__(self, *args: Any) -> dict[str, Any]:
        t = time.perf_counter()
        out = self.fn(*args)
        out["task_s"] = time.perf_counter() - t
        return out


def utilisation(task_s: list[float], wall_s: float, workers: int) -> float:
    """The share of the workers' time spent inside the jobs."""
    return sum(task_s) / (wall_s * workers)


def run_generate(root: Path, cfg: gen.GenerateConfig, executor: DaskCluster | None = None,
                 kill: bool = False) -> dict[str, Any]:
    """``generate`` with the job arguments, results and episode writes measured (and, with
    ``kill``, a busy cluster worker killed once the first episode is saved)."""
    sent, back, images, writes, killed, task_s = [], [], [], [], [], []
    real_results, real_completed, real_write = gen.results, gen.completed, gen.write_episode

    def results(fn, args, workers, ex=None):
        sent.extend(len(pickle.dumps((_guarded_star, (fn, a)), protocol=5)) for a in args)
        return real_results(_Timed(fn), args, workers, ex)

    def completed(done, bar, errors):
        for out in real_completed(done, bar, errors):
            task_s.append(out.pop("task_s"))
            back.append(len(pickle.dumps(out, protocol=5)))
            images.append(sum(fr[IMAGE_KEY].nbytes for fr in out["frames"]))
            yield out

    def write_episode(*a, **k):
        t = time.perf_counter()
        n = real_write(*a, **k)
        writes.append(time.perf_counter() - t)
        if kill and not killed:  # the other worker runs a job, and this one the next
            pid = _busy_worker_pid(executor)
            killed.append(pid)
            if pid is not None:
                os.kill(pid, signal.SIGKILL)
        return n

    gen.results, gen.completed, gen.write_episode = results, completed, write_episode
    try:
        t = time.perf_counter()
        s = gen.generate(root, cfg, progress=False, executor=executor)
        s["wall_s"] = time.perf_counter() - t
    finally:
        gen.results, gen.completed, gen.write_episode = real_results, real_completed, real_write
    ids = [j for ep in DatasetReader(root).episodes for j in jobs_in([ep])]
    stored = sum(p.stat().st_size for p in (root / "data").rglob("*.parquet"))  # frames, PNG images inside
    s.update(sent=sent, back=back, images=images, writes=writes, episodes=len(ids), unique_jobs=len(set(ids)),
             stored_bytes=stored, killed=sum(p is not None for p in killed), task_s=task_s)
    return s


def run_table1_measured(out: Path, t1: dict[str, Any], executor: DaskCluster | None = None) -> dict[str, Any]:
    """``run_table1`` with its wall time and the pickled size of each scan's job."""
    sent: list[int] = []
    real = t1run._execute

    def execute(tasks, cfg, encoder, out, ex=None):
        sent.extend(len(pickle.dumps((t1run._do, t), protocol=5)) for t in tasks if t[0] == "scan")
        return real(tasks, cfg, encoder, out, ex)

    t1run._execute = execute
    try:
        t = time.perf_counter()
        records = run_table1(Table1Config(**t1), out, executor=executor)
        wall = time.perf_counter() - t
    finally:
        t1run._execute = real
    return {"records": records, "wall_s": wall, "sent": sent}


def episode_digests(root: Path) -> dict[str, str]:
    """Job id -> a digest of the episode's frames and metadata (episode order aside)."""
    r = DatasetReader(root)
    out = {}
    for ep in r.episodes:
        (job,) = jobs_in([ep])
        h = hashlib.sha256(repr([ep["subject_id"], ep["split"], ep["notes"], ep["success"]]).encode())
        for k, v in sorted(r.episode_frames(ep["episode_index"]).items()):
            if k not in ("index", "episode_index"):
                h.update(k.encode())
                h.update(v.tobytes())
        out[job] = h.hexdigest()
    return out


def _mean(v: list[float]) -> float:
    return sum(v) / len(v) if v else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--subjects", type=int, default=6, help="training subjects of the cpu preset (2 scans each)")
    ap.add_argument("--table1-subjects", type=int, default=4, help="test subjects (2 scans each)")
    ap.add_argument("--tasks", type=int, default=200, help="empty tasks of the overhead figure")
    ap.add_argument("--no-fault", action="store_true", help="skip the fault run")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_cluster_"))
    cfg = gen.GenerateConfig.preset("cpu", subjects={"train": a.subjects, "val": 0}, workers=a.workers)
    n_gen = len(gen.make_jobs(cfg))
    pop = Population()
    t1 = dict(methods=parse_methods(["rule-based", "rule-based-explore"]), workers=a.workers, progress=False,
              examples=False, subjects=[pop.subject(s) for s in pop.split("test")[: a.table1_subjects]])
    fig: dict[str, Any] = {"workers": a.workers, "generate_scans": n_gen, "cpu_count": os.cpu_count()}
    try:
        with LocalPool(a.workers) as pool:
            fig["overhead_ms"] = {"pool": 1e3 * overhead(pool, a.tasks)}
        g_pool = run_generate(tmp / "gen_pool", cfg)
        t_pool = run_table1_measured(tmp / "t1_pool", t1)
        ex, fig["cluster_start_s"] = start_cluster(a.workers)
        with ex:  # one cluster, as a run of several commands meets it
            fig["overhead_ms"]["dask"] = 1e3 * overhead(ex, a.tasks)
            g_dask = run_generate(tmp / "gen_dask", cfg, ex)
            t_dask = run_table1_measured(tmp / "t1_dask", t1, ex)
        r_pool, r_dask, t1_pool, t1_dask = t_pool["records"], t_dask["records"], t_pool["wall_s"], t_dask["wall_s"]
        # (as JSON: a record's NaN equals itself there)
        strip = lambda recs: json.dumps([{k: v for k, v in r.items() if k != "wall_s"} for r in recs])  # noqa: E731
        fig["generate"] = {
            "wall_s": {"pool": g_pool["wall_s"], "dask": g_dask["wall_s"]},
            "scans_per_min": {"pool": 60 * n_gen / g_pool["wall_s"], "dask": 60 * n_gen / g_dask["wall_s"]},
            "throughput_ratio": g_pool["wall_s"] / g_dask["wall_s"],
            "task_s_per_scan": {"pool": _mean(g_pool["task_s"]), "dask": _mean(g_dask["task_s"])},
            "utilisation": {"pool": utilisation(g_pool["task_s"], g_pool["wall_s"], a.workers),
                            "dask": utilisation(g_dask["task_s"], g_dask["wall_s"], a.workers)},
            "same_episodes": episode_digests(tmp / "gen_pool") == episode_digests(tmp / "gen_dask"),
            "frames": g_dask["frames"], "errors": g_pool["errors"] + g_dask["errors"],
            "bytes_to_worker_per_scan": _mean(g_dask["sent"]),
            "bytes_back_per_scan": _mean(g_dask["back"]),
            "image_bytes_per_scan": _mean(g_dask["images"]),
            "stored_bytes_per_scan": g_dask["stored_bytes"] / max(g_dask["new"], 1),
            "driver_write_s_per_scan": {"pool": _mean(g_pool["writes"]), "dask": _mean(g_dask["writes"])},
            "worker_peak_rss_mib": {"pool": g_pool["worker_peak_rss_mib"], "dask": g_dask["worker_peak_rss_mib"]}}
        fig["table1"] = {
            "scans": len(r_pool), "wall_s": {"pool": t1_pool, "dask": t1_dask},
            "scans_per_min": {"pool": 60 * len(r_pool) / t1_pool, "dask": 60 * len(r_dask) / t1_dask},
            "throughput_ratio": t1_pool / t1_dask, "same_records": strip(r_pool) == strip(r_dask),
            # (a record's wall_s is the scan's own time, in its worker)
            "task_s_per_scan": {"pool": _mean([r["wall_s"] for r in r_pool]),
                                "dask": _mean([r["wall_s"] for r in r_dask])},
            "utilisation": {"pool": utilisation([r["wall_s"] for r in r_pool], t1_pool, a.workers),
                            "dask": utilisation([r["wall_s"] for r in r_dask], t1_dask, a.workers)},
            "job_bytes_per_scan": _mean(t_dask["sent"]),
            "record_bytes_per_scan": _mean([len(pickle.dumps(r, protocol=5)) for r in r_dask])}
        if not a.no_fault:
            ex, _ = start_cluster(a.workers)
            with ex:
                g_kill = run_generate(tmp / "gen_kill", cfg, ex, kill=True)
                deadline = time.monotonic() + 10
                while not ex.stats["workers_lost"] and time.monotonic() < deadline:  # the event is asynchronous
                    time.sleep(0.1)
                st = dict(ex.stats)
            fig["fault"] = {"workers_killed": g_kill["killed"], "workers_lost": st["workers_lost"],
                            "rescheduled": st["rescheduled"], "episodes": g_kill["episodes"], "jobs": n_gen,
                            "lost": n_gen - g_kill["unique_jobs"],
                            "duplicated": g_kill["episodes"] - g_kill["unique_jobs"],
                            "wall_s": g_kill["wall_s"], "errors": g_kill["errors"],
                            "same_episodes": episode_digests(tmp / "gen_kill") == episode_digests(tmp / "gen_pool")}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _print(fig)
    if a.json:
        Path(a.json).write_text(json.dumps(fig, indent=2) + "\n")


def _print(fig: dict[str, Any]) -> None:
    g, t = fig["generate"], fig["table1"]
    rows = [("workers", fig["workers"], fig["workers"], ""),
            ("overhead per empty task, ms", f"{fig['overhead_ms']['pool']:.2f}",
             f"{fig['overhead_ms']['dask']:.2f}", ""),
            ("cluster start + imports (local), s", "-", f"{fig['cluster_start_s']:.1f}", ""),
            (f"generate (cpu): {fig['generate_scans']} scans, wall s", f"{g['wall_s']['pool']:.1f}",
             f"{g['wall_s']['dask']:.1f}", ""),
            ("generate: scans/min", f"{g['scans_per_min']['pool']:.2f}", f"{g['scans_per_min']['dask']:.2f}",
             f"{g['throughput_ratio']:.2f}x"),
            ("generate: s per scan inside its worker", f"{g['task_s_per_scan']['pool']:.1f}",
             f"{g['task_s_per_scan']['dask']:.1f}", ""),
            ("generate: workers' time in jobs", f"{g['utilisation']['pool']:.0%}", f"{g['utilisation']['dask']:.0%}",
             ""),
            ("generate: same episodes", "", str(g["same_episodes"]), ""),
            ("generate: bytes to a worker per scan", "", f"{g['bytes_to_worker_per_scan']:.0f}", ""),
            ("generate: bytes back per scan, MB", "", f"{g['bytes_back_per_scan'] / 1e6:.2f}", ""),
            ("  of which images (raw uint8), MB", "", f"{g['image_bytes_per_scan'] / 1e6:.2f}", ""),
            ("  as the dataset stores them (PNG), MB", "", f"{g['stored_bytes_per_scan'] / 1e6:.2f}", ""),
            ("driver: writing one episode, s", f"{g['driver_write_s_per_scan']['pool']:.2f}",
             f"{g['driver_write_s_per_scan']['dask']:.2f}", ""),
            ("generate: worker peak RSS, MiB", f"{g['worker_peak_rss_mib']['pool']:.0f}",
             f"{g['worker_peak_rss_mib']['dask']:.0f}", ""),
            (f"table1: {t['scans']} scans, wall s", f"{t['wall_s']['pool']:.1f}", f"{t['wall_s']['dask']:.1f}", ""),
            ("table1: scans/min", f"{t['scans_per_min']['pool']:.2f}", f"{t['scans_per_min']['dask']:.2f}",
             f"{t['throughput_ratio']:.2f}x"),
            ("table1: s per scan inside its worker", f"{t['task_s_per_scan']['pool']:.1f}",
             f"{t['task_s_per_scan']['dask']:.1f}", ""),
            ("table1: workers' time in jobs", f"{t['utilisation']['pool']:.0%}", f"{t['utilisation']['dask']:.0%}",
             ""),
            ("table1: bytes of a scan's job", "", f"{t['job_bytes_per_scan']:.0f}", ""),
            ("table1: bytes of a record", "", f"{t['record_bytes_per_scan']:.0f}", ""),
            ("table1: same records", "", str(t["same_records"]), "")]
    if "fault" in fig:
        f = fig["fault"]
        rows += [("fault run: workers killed / lost", "", f"{f['workers_killed']} / {f['workers_lost']}", ""),
                 ("fault run: jobs rescheduled", "", f["rescheduled"], ""),
                 ("fault run: episodes / jobs", "", f"{f['episodes']} / {f['jobs']}", ""),
                 ("fault run: lost / duplicated", "", f"{f['lost']} / {f['duplicated']}", ""),
                 ("fault run: same episodes, wall s", "", f"{f['same_episodes']}, {f['wall_s']:.1f}", "")]
    print(f"\n{'':40s} {'process pool':>14s} {'Dask (local)':>14s} {'Dask/pool':>9s}")
    for name, p, d, r in rows:
        print(f"{name:40s} {str(p):>14s} {str(d):>14s} {r:>9s}")


if __name__ == "__main__":
    main()
