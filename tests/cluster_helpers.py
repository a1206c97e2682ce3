"""A Dask cluster on loopback for the executor tests, and jobs its workers can import (test
modules themselves are not importable by name under ``--import-mode=importlib``)."""
from __future__ import annotations

import os
import socket
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from ultrahit.rollout.executors import batch_cache


@contextmanager
def loopback_cluster(workers: int = 2) -> Iterator[Any]:
    """A ``LocalCluster`` of ``workers`` one-thread processes, every socket on 127.0.0.1 (no
    dashboard), closed on leaving."""
    from distributed import LocalCluster
    cluster = LocalCluster(host="127.0.0.1", n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=None)
    try:
        yield cluster
    finally:
        cluster.close(timeout=30)


def worker_pids(address: str) -> dict[str, int]:
    """Worker address -> process id, asked of the workers themselves."""
    from distributed import Client
    with Client(address, set_as_default=False, timeout=10) as c:
        return c.run(os.getpid)


def wait_for_workers(address: str, n: int, timeout_s: float = 60.0) -> None:
    """Until the scheduler at ``address`` has ``n`` workers again (a nanny restarts a killed one)."""
    from distributed import Client
    with Client(address, set_as_default=False, timeout=10) as c:
        c.wait_for_workers(n, timeout=timeout_s)


def inet_addresses(pids: list[int]) -> set[str]:
    """The IP addresses the sockets of these processes are bound or connected to."""
    import psutil
    out: set[str] = set()
    for pid in pids:
        for conn in psutil.Process(pid).net_connections(kind="inet"):
            out.add(conn.laddr.ip)
            if conn.raddr:
                out.add(conn.raddr.ip)
    return out


def free_port() -> int:
    """A loopback port nothing listens on (bound and released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def square_job(arg: tuple[int, float, str]) -> tuple[int, int, int]:
    """``(i, delay_s, folder)`` -> ``(i, i * i, pid)``, after noting its start in ``folder``."""
    i, delay, folder = arg
    Path(folder, f"start-{i}-{os.getpid()}-{uuid.uuid4().hex[:6]}").touch()
    time.sleep(delay)
    return i, i * i, os.getpid()


def note_init(folder: str) -> None:
    """A worker initialiser: notes which process ran it."""
    Path(folder, f"init-{os.getpid()}-{uuid.uuid4().hex[:6]}").touch()


def starts(folder: Path) -> list[int]:
    """The job indices that started, once per start (a rescheduled job appears twice)."""
    return sorted(int(p.name.split("-")[1]) for p in Path(folder).glob("start-*"))


_TAG: list[str | None] = [None]  # set by a batch's initialiser
_SEEN = batch_cache({})  # a per-process cache, as the programs keep their loaded policies


def set_tag(tag: str) -> None:
    """A worker initialiser: the batch's per-process state."""
    _TAG[0] = tag


def tag_job(arg: tuple[int, float]) -> tuple[int, str | None, str | None]:
    """``(i, delay_s)`` -> ``(i, the initialiser's tag, the tag cached at the process's first job
    of the batch)``: both name the job's own batch when a change of batch starts over."""
    i, delay = arg
    time.sleep(delay)
    _SEEN.setdefault("tag", _TAG[0])
    return i, _TAG[0], _SEEN["tag"]


def busy_worker_pid(client: Any) -> int:
    """The process id of a worker of ``client``'s scheduler that is running a task."""
    busy = [w for w, keys in client.processing().items() if keys]
    if not busy:
        raise RuntimeError("no worker is running a task")
    return client.run(os.getpid, workers=busy[:1])[busy[0]]


def suicide_job(arg: int) -> int:
    """A job that kills the worker running it (SIGKILL to its own process), every time."""
    import signal
    os.kill(os.getpid(), signal.SIGKILL)
    return arg


def environment_variable(name: str) -> str | None:
    """The value of an environment variable in the worker process that runs this job."""
    return os.environ.get(name)
