"""Executors: the local process pool and a Dask cluster on loopback run the same jobs to the same
results; a worker killed mid-run costs no job and repeats none; a bad address or a missing
``distributed`` is a one-line error before any job starts."""
from __future__ import annotations

import os
import signal
import sys
import time

import numpy as np
import pytest
from cluster_helpers import (
    busy_worker_pid,
    environment_variable,
    free_port,
    inet_addresses,
    loopback_cluster,
    note_init,
    set_tag,
    square_job,
    starts,
    suicide_job,
    tag_job,
    wait_for_workers,
    worker_pids,
)

from ultrahit.cli.main import main
from ultrahit.rollout import executors
from ultrahit.rollout.executors import DaskCluster, LocalPool, check_address, resolve_cluster


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes on 127.0.0.1, for the whole module; closed at its end."""
    with loopback_cluster(2) as c:
        yield c


def test_addresses_are_checked_and_the_environment_names_the_default(monkeypatch) -> None:
    assert check_address(" tcp://10.0.0.5:8786 ") == "tcp://10.0.0.5:8786"
    assert check_address("local") == "local" and check_address("127.0.0.1:8786") == "127.0.0.1:8786"
    for bad in ("", "tcp://host", "http://x:1", "two words:1"):
        with pytest.raises(ValueError, match="no Dask scheduler address"):
            check_address(bad)
    monkeypatch.delenv(executors.ENV_VAR, raising=False)
    assert resolve_cluster(None) is None
    monkeypatch.setenv(executors.ENV_VAR, "tcp://127.0.0.1:8786")
    assert resolve_cluster(None) == "tcp://127.0.0.1:8786" and resolve_cluster("local") == "local"


def test_missing_distributed_is_a_one_line_error_before_anything_is_written(monkeypatch, tmp_path, capsys) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # what `import distributed` meets without the extra
    with pytest.raises(ValueError, match=r"\[cluster\]") as e:
        DaskCluster("local")
    assert "\n" not in str(e.value) and "pip install" in str(e.value)
    out = tmp_path / "ds"
    assert main(["generate", "--preset", "tiny", "--out", str(out), "--cluster", "local"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ultrahit generate: error: --cluster needs") and len(err.splitlines()) == 1
    assert not out.exists()


def test_every_job_program_takes_cluster(capsys) -> None:
    for command in ("generate", "views", "trials", "table1", "dagger", "stop-refit"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert "--cluster ADDRESS" in capsys.readouterr().out, command


@pytest.mark.timeout(60)
def test_an_unreachable_scheduler_is_a_one_line_error_before_any_job(monkeypatch, tmp_path, capsys) -> None:
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT_S", 2.0)
    address = f"tcp://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    out = tmp_path / "t1"
    assert main(["table1", "--method", "rule-based", "--subjects", "1", "--out", str(out), "--cluster", address]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--cluster {address}: no Dask scheduler answered within 2 s" in err
    assert time.monotonic() - t0 < 30 and not out.exists()
    monkeypatch.setenv(executors.ENV_VAR, "nonsense")  # the environment's address is checked the same way
    assert main(["generate", "--preset", "tiny", "--out", str(tmp_path / "ds")]) == 2
    assert "no Dask scheduler address" in capsys.readouterr().err


@pytest.mark.timeout(120)
def test_both_executors_give_the_same_results_with_every_socket_on_loopback(cluster, tmp_path) -> None:
    args = [(i, 0.05, str(tmp_path)) for i in range(12)]
    with LocalPool(2) as pool:
        local = sorted(r[:2] for r in pool.map_unordered(square_job, args))
    with DaskCluster(cluster.scheduler_address) as ex:
        remote = sorted(r[:2] for r in ex.map_unordered(square_job, args, init=(note_init, (str(tmp_path),))))
        ordered = [r[0] for r in ex.map_ordered(square_job, args)]
        assert ex.stats["tasks"] == 24 and ex.stats["workers_lost"] == 0
    assert local == remote == [(i, i * i) for i in range(12)]
    assert ordered == list(range(12))
    pids = list(worker_pids(cluster.scheduler_address).values())
    assert len(list(tmp_path.glob("init-*"))) <= len(pids)  # once per worker process and batch
    # The scheduler lives in this process, the workers and their nannies in children.
    import psutil
    family = [os.getpid(), *pids, *(p.pid for p in psutil.Process().children(recursive=True))]
    assert inet_addresses(family) <= {"127.0.0.1"}


@pytest.mark.timeout(120)
def test_interleaved_batches_each_see_their_own_worker_state(cluster) -> None:
    # Two batches out at once on the same workers (two commands sharing a cluster): a worker
    # switching batch runs the initialiser again and empties the registered caches.
    with DaskCluster(cluster.scheduler_address) as ex:
        a = ex.imap(tag_job, [(i, 0.05) for i in range(10)], init=(set_tag, ("a",)))
        b = ex.imap(tag_job, [(i, 0.05) for i in range(10)], init=(set_tag, ("b",)))
        got: dict[str, list] = {"a": [], "b": []}
        for _ in range(10):
            got["a"].append(next(a)[1])
            got["b"].append(next(b)[1])
    for tag, results in got.items():
        assert sorted(r[0] for r in results) == list(range(10))
        assert {r[1:] for r in results} == {(tag, tag)}, tag


@pytest.mark.timeout(180)
def test_a_worker_killed_mid_run_costs_no_job_and_repeats_none(cluster, tmp_path) -> None:
    n = 16
    args = [(i, 0.4, str(tmp_path)) for i in range(n)]
    seen: list[int] = []
    logged: list[str] = []
    with DaskCluster(cluster.scheduler_address, log=logged.append) as ex:
        victim = next(iter(worker_pids(cluster.scheduler_address).values()))
        for i, _, _ in ex.map_unordered(square_job, args):
            seen.append(i)
            if len(seen) == 2:
                os.kill(victim, signal.SIGKILL)  # it is running a job: the window keeps every worker busy
        deadline = time.monotonic() + 10
        while not ex.stats["workers_lost"] and time.monotonic() < deadline:  # the event comes asynchronously
            time.sleep(0.1)
        stats = dict(ex.stats)
    assert sorted(seen) == list(range(n))  # every job once
    assert stats["workers_lost"] == 1 and stats["rescheduled"] >= 1
    # The dead worker's jobs (running, or queued on it) were rescheduled: the one it was running
    # started again, and its result was still read once.
    assert len(starts(tmp_path)) > n
    assert any("died running" in m for m in logged)
    wait_for_workers(cluster.scheduler_address, 2)  # the nanny restarted it


@pytest.mark.timeout(120)
def test_a_job_that_keeps_killing_its_workers_stops_the_run_with_one_line() -> None:
    # allowed-failures 0: the first worker lost with the job makes the scheduler give up on it.
    with DaskCluster("local", workers=1, retries=0) as ex:
        with pytest.raises(executors.ClusterJobLost, match="allowed-failures.*run again to resume"):
            list(ex.map_unordered(suicide_job, [1]))
    assert issubclass(executors.ClusterJobLost, OSError)  # what the command line prints in one line


def _episodes_by_job(root) -> dict[str, dict[str, np.ndarray]]:
    """Every episode's frames, column by column, keyed by its job id (episodes are saved in the
    order jobs finish, which depends on the scheduling); a job saved twice is a failure."""
    from ultrahit.data import DatasetReader
    from ultrahit.rollout.jobs import jobs_in
    r = DatasetReader(root)
    out = {}
    for ep in r.episodes:
        (job,) = jobs_in([ep])
        assert job not in out, f"job {job} saved twice"
        frames = r.episode_frames(ep["episode_index"])
        out[job] = {k: v for k, v in frames.items() if k not in ("index", "episode_index")}
        out[job]["_meta"] = np.array([ep["subject_id"], ep["split"], ep["notes"], str(ep["success"])])
    return out


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_generate_through_both_executors_is_identical_resumes_across_them_and_survives_a_killed_worker(
        cluster, tmp_path, monkeypatch) -> None:
    import ultrahit.rollout.generate as gen
    cfg = gen.GenerateConfig.preset("tiny", subjects={"train": 3, "val": 1}, workers=2)
    pool_root, dask_root = tmp_path / "pool", tmp_path / "dask"
    a = gen.generate(pool_root, cfg, progress=False)
    # The first job by the pool, the other three on the cluster: the resume skips what the pool
    # finished, and a worker killed (by its pid) while running a job costs no episode and
    # repeats none.
    gen.generate(dask_root, gen.GenerateConfig.preset("tiny", subjects={"train": 1, "val": 0}), progress=False)
    killed: list[int] = []
    write = gen.write_episode

    def write_then_kill(*args, **kwargs):
        n = write(*args, **kwargs)
        if not killed:  # the first episode is in; both workers are running the next jobs
            killed.append(busy_worker_pid(ex.client))
            os.kill(killed[0], signal.SIGKILL)
        return n

    monkeypatch.setattr(gen, "write_episode", write_then_kill)
    with DaskCluster(cluster.scheduler_address) as ex:
        b = gen.generate(dask_root, cfg, progress=False, executor=ex)
        deadline = time.monotonic() + 10
        while not ex.stats["workers_lost"] and time.monotonic() < deadline:  # the event comes asynchronously
            time.sleep(0.1)
        stats = dict(ex.stats)
    assert a["new"] == 4 and b["skipped"] == 1 and b["new"] == 3 and not a["errors"] and not b["errors"]
    assert killed and stats["workers_lost"] == 1 and stats["rescheduled"] >= 1
    pa, pb = _episodes_by_job(pool_root), _episodes_by_job(dask_root)
    assert set(pa) == set(pb) == {j.job_id for j in gen.make_jobs(cfg)}
    for job in pa:
        assert pa[job].keys() == pb[job].keys()
        for key in pa[job]:
            x, y = pa[job][key], pb[job][key]
            assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), (job, key)  # (a state may be NaN)
    wait_for_workers(cluster.scheduler_address, 2)  # the nanny restarted it, for the next test


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_table1_through_both_executors_gives_the_same_scans(cluster, tmp_path) -> None:
    from ultrahit.anatomy import Population
    from ultrahit.evaluation.table1.run import Table1Config, parse_methods, run_table1
    pop = Population()
    cfg = dict(methods=parse_methods(["rule-based", "rule-based-explore"]),
               subjects=[pop.subject(pop.split("test")[0])], workers=2, progress=False, examples=False)
    pool = run_table1(Table1Config(**cfg), tmp_path / "pool")
    with DaskCluster(cluster.scheduler_address) as ex:
        dask = run_table1(Table1Config(**cfg), tmp_path / "dask", executor=ex)
    strip = lambda recs: [{k: v for k, v in r.items() if k != "wall_s"} for r in recs]  # noqa: E731
    assert len(pool) == 2 and strip(pool) == strip(dask)


def test_distributed_is_imported_only_when_asked_for() -> None:
    # Every program that takes --cluster, imported and run without one, leaves Dask alone.
    import subprocess
    code = ("import argparse, sys\n"
            "import ultrahit.cli.main, ultrahit.rollout.generate, ultrahit.rollout.views, ultrahit.evaluation.trials\n"
            "import ultrahit.evaluation.table1.run, ultrahit.closed_loop.stop_refit, ultrahit.closed_loop.dagger.loop\n"
            "import server.trial_jobs, server.api.models\n"
            "from ultrahit.cli.common import cluster_executor\n"
            "with cluster_executor(argparse.Namespace(cluster=None), 2) as ex:\n"
            "    assert ex is None\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))\n")
    env = {k: v for k, v in os.environ.items() if k != executors.ENV_VAR}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def _trial_manager():
    from server.policies import PolicyPool
    from server.subjects import SubjectCatalog
    from server.trial_jobs import TrialManager
    from ultrahit.anatomy import Population
    return TrialManager(SubjectCatalog(Population()), pool=PolicyPool())


def _wait_for_batch(trials, trial_id: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = trials.get(trial_id)
        if job["state"] in ("done", "failed", "cancelled"):
            return job
        time.sleep(0.2)
    raise AssertionError(f"batch {trial_id} still {job['state']} after {timeout_s} s")


@pytest.mark.timeout(120)
def test_the_consoles_trials_take_a_cluster_address_and_refuse_a_bad_one(monkeypatch) -> None:
    from pydantic import ValidationError

    from server.api.models import TrialBody
    from server.errors import InvalidRequest
    from server.trial_jobs import TrialSpec
    assert TrialBody(policy="rule-based", split="test", cluster="tcp://127.0.0.1:8786").cluster == "tcp://127.0.0.1:8786"
    assert TrialBody(policy="rule-based", split="test").cluster is None
    for bad in ("local", "tcp://host", "http://x:1", " tcp://x:1", "tcp://hé:1"):
        with pytest.raises(ValidationError):
            TrialBody(policy="rule-based", split="test", cluster=bad)
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT_S", 2.0)
    trials = _trial_manager()
    try:
        with pytest.raises(InvalidRequest, match="running Dask scheduler"):
            trials.submit(TrialSpec("rule-based", ("standard",), cluster="local"))
        address = f"tcp://127.0.0.1:{free_port()}"
        job = trials.submit(TrialSpec("rule-based", ("standard",), cluster=address))
        assert job["cluster"] == address
        end = _wait_for_batch(trials, job["trial_id"], 60)
        assert end["state"] == "failed" and end["completed"] == 0 and "\n" not in end["error"]
        assert f"{address}: no Dask scheduler answered within 2 s" in end["error"]
    finally:
        trials.shutdown()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_consoles_trials_on_a_cluster_are_the_scans_of_ultrahit_trials(cluster) -> None:
    # A repeated subject: the console's own simulator keeps its renderer across the repeats, so
    # the local batch gives the same scans only if it seeds the renderer per scan as the others do.
    from server.trial_jobs import TrialSpec
    from ultrahit.anatomy import Population
    from ultrahit.evaluation.trials import run_trials
    pop = Population()
    ids = tuple(pop.split("test")[:1])
    here = [r.to_dict() for r in run_trials("rule-based", [pop.subject(s) for s in ids], repeats=2, seed=3,
                                            progress=False)]
    for r in here:
        r["n_actions"] = len(r.pop("actions"))
    for where in (cluster.scheduler_address, None):
        trials = _trial_manager()
        try:
            job = trials.submit(TrialSpec("rule-based", ids, repeats=2, seed=3, cluster=where))
            end = _wait_for_batch(trials, job["trial_id"], 540)
        finally:
            trials.shutdown()
        assert end["state"] == "done", end["error"]
        assert end["completed"] == 2 and end["progress"] == 1.0 and end["summary"]["scans"] == 2
        assert end["results"] == here, where



@pytest.mark.timeout(120)
def test_a_local_clusters_workers_keep_the_default_allocator(monkeypatch) -> None:
    # Dask's default trims the heap on every free, which slowed a scan by half inside a worker;
    # the one-thread BLAS setting (one worker process per core) stays. A nanny writes its
    # variables into its own process's environment, so an earlier cluster of this test process
    # left it there: a command starts from a clean one.
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    with DaskCluster("local", workers=1) as ex:
        got = list(ex.map_ordered(environment_variable, ["MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS"]))
    assert got == [None, "1"]
