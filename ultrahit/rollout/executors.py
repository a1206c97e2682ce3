"""Where a program's jobs run: in this process, in a pool of local processes, or as tasks on a
Dask distributed cluster, behind one narrow interface.

Every resumable program (``generate``, ``views``, ``trials``, ``table1``, DAgger's rollouts and
the stop refit's traces) hands an executor a module-level function and a list of picklable
arguments, one per job, and reads the results as they finish; the program's process stays the
only writer. Both executors call the same function on the same arguments, so a job's result
never depends on which one ran it.

- :class:`LocalPool`: ``multiprocessing`` on this machine (``workers`` processes; in this
  process when there is one worker or one job), a fresh pool for each batch of jobs.
- :class:`DaskCluster`: tasks on the Dask scheduler at an address (``tcp://host:8786``), or on
  a cluster of ``workers`` processes it starts on this machine's loopback (``"local"``). A task
  whose worker dies is rescheduled by the scheduler, and the death logged; a task that has lost
  more workers than the scheduler's ``allowed-failures`` (``retries`` for ``"local"``; 3, Dask's
  default, on a scheduler of one's own) stops the run. An exception raised by the job itself is
  not retried, as in the pool: the same job would raise it again. ``distributed`` is the
  optional extra ``[cluster]``, imported only here, only when asked for.

A worker keeps one environment (and policies) per process, as the programs' per-process caches
assume; a Dask worker of several threads therefore runs its tasks one at a time. A Dask worker
process outlives the command that used it: when it starts a task of another batch it empties the
caches registered with :func:`batch_cache` and runs that batch's initialiser, so it starts the
batch as a fresh pool worker would.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import re
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any

LOCAL = "local"  # the --cluster value that starts a cluster on this machine's loopback
ENV_VAR = "ULTRAHIT_CLUSTER"  # the address the CLI uses when --cluster is not given
CONNECT_TIMEOUT_S = 10.0  # how long a scheduler may take to answer before the run is refused
INSTALL_HINT = "pip install -e '.[cluster]'"
#: A scheduler address as :func:`check_address` takes it (ASCII only, and the same pattern in a
#: JSON Schema: the console's ``POST /api/trials`` declares it for its ``cluster`` field).
ADDRESS_PATTERN = r"^((tcp|tls|ws|wss)://)?[A-Za-z0-9_.\[\]:-]+:[0-9]+$"
_ADDRESS = re.compile(ADDRESS_PATTERN)

Init = tuple[Callable[..., None], tuple] | None  # run once per worker process before its first job


class ClusterJobLost(OSError):
    """A job the scheduler gave up on because the workers running it kept dying: a fault of the
    machines (killed, out of memory), not of the job, so the command line reports it in one line."""


def check_address(address: str) -> str:
    """``address`` stripped, if it is ``local`` or a scheduler address (``tcp://host:8786``,
    ``host:8786``, ``tls://...``); otherwise a one-line ``ValueError``."""
    a = address.strip()
    if a != LOCAL and not _ADDRESS.match(a):
        raise ValueError(f"--cluster {address!r} is no Dask scheduler address: give tcp://HOST:PORT (e.g. "
                         f"tcp://10.0.0.5:8786) or 'local' (a cluster of --workers processes on this machine)")
    return a


def import_distributed() -> Any:
    """The ``distributed`` package, or a one-line ``ValueError`` saying how to install it."""
    try:
        import distributed
    except ImportError as e:
        raise ValueError(f"--cluster needs Dask's distributed, the optional extra [cluster] ({e}): "
                         f"{INSTALL_HINT}") from None
    return distributed


class Executor:
    """Runs ``fn(arg)`` for every ``arg``; a context manager that closes what it started."""

    workers: int = 1

    def imap(self, fn: Callable[[Any], Any], args: Sequence[Any], init: Init = None) -> Iterator[tuple[int, Any]]:
        """``(index, fn(args[index]))`` as the jobs finish. ``init = (function, arguments)`` runs
        once in each worker process before its first job of this batch."""
        raise NotImplementedError

    def map_unordered(self, fn: Callable[[Any], Any], args: Sequence[Any], init: Init = None) -> Iterator[Any]:
        """The results of ``fn`` over ``args`` as they finish."""
        it = self.imap(fn, args, init)
        try:
            for _, r in it:
                yield r
        finally:
            it.close()  # ends the pool, or cancels the tasks still out, when the reader stops early

    def map_ordered(self, fn: Callable[[Any], Any], args: Sequence[Any], init: Init = None) -> Iterator[Any]:
        """The results of ``fn`` over ``args`` in the order of ``args`` (each as soon as the ones
        before it are in)."""
        waiting: dict[int, Any] = {}
        nxt = 0
        it = self.imap(fn, args, init)
        try:
            for i, r in it:
                waiting[i] = r
                while nxt in waiting:
                    yield waiting.pop(nxt)
                    nxt += 1
        finally:
            it.close()

    def close(self) -> None:
        """Release the processes and connections this executor holds."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _exit_with_parent(parent: int) -> None:
    """A pool worker whose parent was killed (SIGKILL gives it no chance to stop the pool) would
    wait on the task queue for ever: it exits as soon as it is re-parented."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _pool_init(parent: int, init: Init) -> None:
    # Ctrl-C reaches the whole process group: the parent alone handles it (it ends the pool and
    # keeps what it saved), so workers do not each print a KeyboardInterrupt traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()
    if init is not None:
        init[0](*init[1])


def _indexed(task: tuple[Callable[[Any], Any], int, Any]) -> tuple[int, Any]:
    fn, i, arg = task
    return i, fn(arg)


class LocalPool(Executor):
    """``workers`` processes of this machine (``start_method`` ``fork`` or ``spawn``; a worker
    is replaced after ``maxtasksperchild`` jobs when given), a new pool per batch."""

    def __init__(self, workers: int = 1, start_method: str = "fork", maxtasksperchild: int | None = None):
        if start_method not in ("fork", "spawn", "forkserver"):
            raise ValueError(f"start_method must be fork, spawn or forkserver, got {start_method!r}")
        self.workers, self.start_method, self.maxtasksperchild = int(workers), start_method, maxtasksperchild

    def imap(self, fn: Callable[[Any], Any], args: Sequence[Any], init: Init = None) -> Iterator[tuple[int, Any]]:
        args = list(args)
        if self.workers <= 1 or len(args) <= 1:
            if init is not None and args:
                init[0](*init[1])
            for i, a in enumerate(args):
                yield i, fn(a)
            return
        pool = mp.get_context(self.start_method).Pool(min(self.workers, len(args)), _pool_init, (os.getpid(), init),
                                                      maxtasksperchild=self.maxtasksperchild)
        try:
            yield from pool.imap_unordered(_indexed, [(fn, i, a) for i, a in enumerate(args)])
        finally:
            pool.terminate()


_TASK_LOCK = threading.Lock()  # one job at a time per worker process (its environment is one)
_BATCH: list[str | None] = [None]  # the batch of the last task this worker process ran
_BATCH_CACHES: list[dict] = []


def batch_cache(cache: dict) -> dict:
    """Register ``cache`` (a module's per-process cache of loaded policies, say) and return it.
    A Dask worker empties every registered cache when it starts a task of another batch than its
    last: its process outlives the command (a fresh local pool does not), and a run folder
    rewritten since at the same path must be loaded again."""
    _BATCH_CACHES.append(cache)
    return cache


def _log_above_bars(line: str) -> None:
    from tqdm import tqdm
    tqdm.write(line, file=sys.stderr)


def _dask_task(fn: Callable[[Any], Any], arg: Any, batch: str, init: Init) -> Any:
    with _TASK_LOCK:
        # On a change of batch (the next command, or another driver sharing the cluster) the
        # process starts over as a fresh pool worker would: the per-process state an initialiser
        # set (table1's output folder, say) belongs to the batch that set it.
        if batch != _BATCH[0]:
            for cache in _BATCH_CACHES:
                cache.clear()
            if init is not None:
                init[0](*init[1])
            _BATCH[0] = batch
        return fn(arg)


class DaskCluster(Executor):
    """Jobs as tasks on the Dask scheduler at ``address``, or on a cluster of ``workers``
    processes started on 127.0.0.1 for ``address = "local"``; a missing ``distributed`` or a
    scheduler that does not answer within ``timeout_s`` is a one-line ``ValueError`` here,
    before any job is sent. At most ``2 x threads + 2`` tasks are out at a time, so finished
    results wait on the workers only briefly, however slow the writer. ``retries``: the
    worker deaths a job survives on the cluster this starts (``"local"``); a scheduler of one's
    own has its own ``allowed-failures``. ``stats`` counts the tasks sent, the workers lost while
    this executor's tasks ran, and the tasks of this executor they held (rescheduled)."""

    def __init__(self, address: str, workers: int = 2, retries: int = 3, timeout_s: float | None = None,
                 log: Callable[[str], None] | None = None):
        address = check_address(address)
        timeout_s = CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
        distributed = import_distributed()
        import dask
        self.retries, self.workers = int(retries), int(workers)
        self._log = log or _log_above_bars
        self.stats = {"tasks": 0, "workers_lost": 0, "rescheduled": 0}
        self._batches: set[str] = set()  # this executor's, among the tasks of every client of the scheduler
        self._cluster = None
        self._threads, self._threads_at = 0, 0.0
        if address == LOCAL:
            # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, which makes glibc hand
            # every freed frame buffer back to the kernel: a scan inside such a worker ran about
            # half again as long as in a pool worker (bench/bench_cluster.py). The one-thread BLAS
            # settings stay (one process per core). None unsets a variable there; one set in the
            # driver's own environment still passes on.
            with dask.config.set({"distributed.scheduler.allowed-failures": self.retries,
                                  "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
                self._cluster = distributed.LocalCluster(host="127.0.0.1", n_workers=max(self.workers, 1),
                                                         threads_per_worker=1, processes=True, dashboard_address=None)
            address = self._cluster.scheduler_address
        self.address = address
        try:
            self.client = distributed.Client(address, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError) as e:
            self._close_cluster()
            cause = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ValueError(f"--cluster {address}: no Dask scheduler answered within {timeout_s:g} s ({cause}); "
                             f"start one (`dask scheduler`, docs/cluster.md) or use --cluster local") from None
        try:
            self.client.subscribe_topic("all", self._on_event)
            self._check_workers()
        except BaseException:
            self.close()
            raise

    def _check_workers(self) -> None:
        nthreads = self.client.nthreads()
        if not nthreads:
            self._log(f"cluster {self.address} has no workers yet: the jobs wait until one joins")
        many = {w: n for w, n in nthreads.items() if n > 1}
        if many:
            w, n = next(iter(many.items()))
            self._log(f"cluster worker {w} runs {n} threads: its jobs run one at a time (one simulation per "
                      "process); start workers with `dask worker --nworkers M --nthreads 1`")

    def _on_event(self, event: tuple[float, dict[str, Any]]) -> None:
        """Worker deaths, as the scheduler reports them (on the client's event thread); the jobs
        it held, running or queued on it, go back to the scheduler."""
        msg = event[1]
        if msg.get("action") != "remove-worker" or msg.get("expected"):
            return
        ours = [k for k in msg.get("processing-tasks", ())
                if isinstance(k, str) and k.startswith("ultrahit-") and k.rsplit("-", 2)[1] in self._batches]
        self.stats["workers_lost"] += 1
        self.stats["rescheduled"] += len(ours)
        self._log(f"cluster worker {msg.get('worker', '?')} died running {len(ours)} job(s); the scheduler "
                  "reschedules them (a job that loses more workers than its allowed-failures stops the run)")

    def _window(self) -> int:
        now = time.monotonic()
        if now - self._threads_at > 1.0:  # workers may join or leave during a run
            self._threads, self._threads_at = sum(self.client.nthreads().values()), now
        return 2 * max(self._threads, 1) + 2

    def imap(self, fn: Callable[[Any], Any], args: Sequence[Any], init: Init = None) -> Iterator[tuple[int, Any]]:
        from distributed import as_completed
        args = list(args)
        if not args:
            return
        batch = uuid.uuid4().hex[:12]
        self._batches.add(batch)
        name = getattr(fn, "__name__", "job").strip("_").replace("-", "_") or "job"
        todo = iter(enumerate(args))
        done = as_completed(loop=self.client.loop)
        out: dict[str, Any] = {}

        def submit() -> bool:
            nxt = next(todo, None)
            if nxt is None:
                return False
            i, a = nxt
            key = f"ultrahit-{name}-{batch}-{i}"
            out[key] = self.client.submit(_dask_task, fn, a, batch, init, key=key, pure=False)
            done.add(out[key])
            self.stats["tasks"] += 1
            return True

        try:
            while len(out) < self._window() and submit():
                pass
            for fut in done:
                try:
                    res = fut.result()
                except Exception as e:
                    if type(e).__name__ == "KilledWorker":  # the scheduler gave up on it: workers died, not the job
                        raise ClusterJobLost(
                            f"job {fut.key.rsplit('-', 1)[1]} of {name} was lost with more workers than the "
                            "scheduler's allowed-failures (workers killed or out of memory while running it); "
                            "the jobs finished so far are kept: run again to resume") from e
                    raise RuntimeError(f"job {fut.key.rsplit('-', 1)[1]} of {name} failed on the cluster "
                                       f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                                       "the jobs finished so far are kept: run again to resume") from e
                i = int(fut.key.rsplit("-", 1)[1])
                del out[fut.key]
                fut.release()  # its result leaves the worker's memory now
                while len(out) < self._window() and submit():
                    pass
                yield i, res
        finally:
            if out:
                self.client.cancel(list(out.values()))

    def _close_cluster(self) -> None:
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            try:
                client.unsubscribe_topic("all")
            finally:
                client.close()
                self.client = None
        self._close_cluster()


def resolve_cluster(cluster: str | None) -> str | None:
    """The cluster a command runs on: ``cluster`` (``--cluster``), else ``$ULTRAHIT_CLUSTER``,
    else None (the local process pool); checked as :func:`check_address` does."""
    value = cluster if cluster is not None else os.environ.get(ENV_VAR)
    if value is None or not value.strip():
        return None
    return check_address(value)
