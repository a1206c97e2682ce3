"""Cluster executor benchmark: the same jobs through the local process pool and through a Dask
cluster on loopback (``--cluster local``), in one run.

    .venv/bin/python bench/bench_cluster.py [--workers 2] [--scans 4] [--table1-subjects 2] [--tasks 200]

Prints, for both executors:

- scheduling overhead per task: ``--tasks`` empty tasks, wall time per task;
- ``generate`` throughput (``--scans`` expert scans of the tiny preset), scans/min, and the
  bytes that cross between worker and driver per scan (arguments and pickled result);
- ``table1`` throughput (rule-based and rule-based + explore on ``--table1-subjects`` test
  subjects), scans/min, and whether both executors gave the same records;
- the fault run: the same generate on the cluster with one worker killed (SIGKILL, by its pid)
  after the first episode is saved; episodes lost and duplicated, jobs rescheduled.

Figures are printed; nothing is asserted (the tests check behaviour, not speed).
"""
from __future__ import annotations

import argparse
import os
import pickle
import shutil
import signal
import tempfile
import time
from pathlib import Path

import ultrahit.rollout.generate as gen
from ultrahit.anatomy import Population
from ultrahit.data import DatasetReader
from ultrahit.evaluation.table1.run import Table1Config, parse_methods, run_table1
from ultrahit.rollout.executors import DaskCluster, LocalPool
from ultrahit.rollout.jobs import jobs_in


def _noop(x: int) -> int:
    return x


def overhead(ex, n: int) -> float:
    """Wall seconds per empty task (after one warm-up batch)."""
    list(ex.map_unordered(_noop, range(2 * ex.workers)))
    t = time.perf_counter()
    assert sorted(ex.map_unordered(_noop, range(n))) == list(range(n))
    return (time.perf_counter() - t) / n


class Measured:
    """Wraps ``generate``'s result stream: bytes per result, and a worker kill after the first."""

    def __init__(self, kill=None):
        self.result_bytes: list[int] = []
        self.kill = kill

    def __call__(self, done, bar, errors):
        for out in gen_completed(done, bar, errors):
            self.result_bytes.append(len(pickle.dumps(out, protocol=5)))
            yield out
            if self.kill is not None and len(self.result_bytes) == 1:
                self.kill()


gen_completed, gen_write = gen.completed, gen.write_episode


def run_generate(root: Path, cfg, executor=None, kill=None) -> dict:
    m = Measured(kill)
    writes: list[float] = []

    def timed_write(*a, **k):
        t = time.perf_counter()
        n = gen_write(*a, **k)
        writes.append(time.perf_counter() - t)
        return n

    gen.completed, gen.write_episode = m, timed_write
    try:
        t = time.perf_counter()
        s = gen.generate(root, cfg, progress=False, executor=executor)
        s["wall_s"] = time.perf_counter() - t
    finally:
        gen.completed, gen.write_episode = gen_completed, gen_write
    s["result_bytes"], s["write_s"] = m.result_bytes, writes
    r = DatasetReader(root)
    ids = [j for ep in r.episodes for j in jobs_in([ep])]
    s["episodes"], s["unique_jobs"] = len(ids), len(set(ids))
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scans", type=int, default=4, help="expert scans of the generate runs")
    ap.add_argument("--table1-subjects", type=int, default=2)
    ap.add_argument("--tasks", type=int, default=200, help="empty tasks of the overhead figure")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_cluster_"))
    n_val = a.scans // 4
    cfg = gen.GenerateConfig.preset("tiny", subjects={"train": a.scans - n_val, "val": n_val}, workers=a.workers)
    jobs = gen.make_jobs(cfg)
    args_bytes = [len(pickle.dumps((gen.run_job, (j, cfg.population_seed, cfg.population_size, cfg.labels, True,
                                                  cfg.cohort_seed)), protocol=5)) for j in jobs]
    pop = Population()
    t1 = dict(methods=parse_methods(["rule-based", "rule-based-explore"]), workers=a.workers, progress=False,
              examples=False, subjects=[pop.subject(s) for s in pop.split("test")[: a.table1_subjects]])
    rows = []
    try:
        with LocalPool(a.workers) as pool:
            ov_pool = overhead(pool, a.tasks)
        g_pool = run_generate(tmp / "gen_pool", cfg)
        t = time.perf_counter()
        r_pool = run_table1(Table1Config(**t1), tmp / "t1_pool")
        t1_pool = time.perf_counter() - t
        t = time.perf_counter()
        with DaskCluster("local", workers=a.workers) as ex:
            start_s = time.perf_counter() - t
            ov_dask = overhead(ex, a.tasks)
        with DaskCluster("local", workers=a.workers) as ex:  # cold workers, as a user's run meets them
            g_dask = run_generate(tmp / "gen_dask", cfg, ex)
            t = time.perf_counter()
            r_dask = run_table1(Table1Config(**t1), tmp / "t1_dask", executor=ex)
            t1_dask = time.perf_counter() - t
        with DaskCluster("local", workers=a.workers) as ex:
            victim = next(iter(ex.client.run(os.getpid).values()))
            g_kill = run_generate(tmp / "gen_kill", cfg, ex, kill=lambda: os.kill(victim, signal.SIGKILL))
            time.sleep(2.0)  # the scheduler's event reaches the client asynchronously
            kill_stats = dict(ex.stats)
        same = [{k: v for k, v in r.items() if k != "wall_s"} for r in r_pool] == \
               [{k: v for k, v in r.items() if k != "wall_s"} for r in r_dask]
        n_t1 = len(r_pool)
        rows += [("workers", a.workers, a.workers, ""),
                 ("overhead per empty task, ms", f"{1e3 * ov_pool:.2f}", f"{1e3 * ov_dask:.2f}", ""),
                 ("cluster start (local), s", "-", f"{start_s:.1f}", ""),
                 (f"generate: {len(jobs)} scans, wall s", f"{g_pool['wall_s']:.1f}", f"{g_dask['wall_s']:.1f}", ""),
                 ("generate: scans/min", f"{60 * len(jobs) / g_pool['wall_s']:.2f}",
                  f"{60 * len(jobs) / g_dask['wall_s']:.2f}", f"{g_pool['wall_s'] / g_dask['wall_s']:.2f}x"),
                 ("generate: frames", g_pool["frames"], g_dask["frames"], ""),
                 ("generate: worker peak RSS, MiB", f"{g_pool['worker_peak_rss_mib']:.0f}",
                  f"{g_dask['worker_peak_rss_mib']:.0f}", ""),
                 ("bytes to a worker per scan (args)", f"{sum(args_bytes) / len(args_bytes):.0f}", "same", ""),
                 ("driver: writing one episode, s", f"{sum(g_pool['write_s']) / len(jobs):.2f}",
                  f"{sum(g_dask['write_s']) / len(jobs):.2f}", ""),
                 ("bytes back per scan (result)", f"{sum(g_dask['result_bytes']) / len(jobs) / 1e6:.2f} MB",
                  "same", ""),
                 (f"table1: {n_t1} scans, wall s", f"{t1_pool:.1f}", f"{t1_dask:.1f}", ""),
                 ("table1: scans/min", f"{60 * n_t1 / t1_pool:.2f}", f"{60 * n_t1 / t1_dask:.2f}",
                  f"{t1_pool / t1_dask:.2f}x"),
                 ("table1: same records", "", str(same), ""),
                 ("fault run: workers killed", "", kill_stats["workers_lost"], ""),
                 ("fault run: jobs rescheduled", "", kill_stats["rescheduled"], ""),
                 ("fault run: episodes / jobs", "", f"{g_kill['episodes']} / {len(jobs)}", ""),
                 ("fault run: lost / duplicated", "",
                  f"{len(jobs) - g_kill['unique_jobs']} / {g_kill['episodes'] - g_kill['unique_jobs']}", "")]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\n{'':38s} {'process pool':>14s} {'Dask (local)':>14s} {'Dask/pool':>9s}")
    for name, p, d, r in rows:
        print(f"{name:38s} {str(p):>14s} {str(d):>14s} {r:>9s}")


if __name__ == "__main__":
    main()
