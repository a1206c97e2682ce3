"""What every ``ultrahit`` sub-command module shares: the command registry, the population
options and the ``--cluster`` option. The command modules register themselves here; :mod:`.main`
builds the parser."""
from __future__ import annotations

import argparse
from contextlib import contextmanager
from typing import TYPE_CHECKING, Callable, Iterator

if TYPE_CHECKING:
    from ..rollout.executors import Executor

from ..anatomy import Population

COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]] = {}


def command(name: str, help: str):
    """Register ``fn(args) -> exit code`` as sub-command ``name`` with its argument builder."""
    def deco(build: Callable[[argparse.ArgumentParser], None]):
        def wrap(run: Callable[[argparse.Namespace], int]):
            COMMANDS[name] = (help, build, run)
            return run
        return wrap
    return deco


def add_population(p: argparse.ArgumentParser) -> None:
    p.add_argument("--population-seed", type=int, default=Population().seed,
                   help="seed of the simulated population (its subjects and their train/val/test split; "
                        "default %(default)s)")
    p.add_argument("--population-size", type=int, default=Population().size,
                   help="subjects in the population, S0000.. (default %(default)s)")


def population_of(args: argparse.Namespace) -> Population:
    return Population(seed=args.population_seed, size=args.population_size)


def add_cluster(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cluster", default=None, metavar="ADDRESS",
                   help="run the jobs as tasks on the Dask scheduler at ADDRESS (tcp://HOST:8786), or 'local': a "
                        "Dask cluster of --workers processes on this machine's loopback (default: "
                        "$ULTRAHIT_CLUSTER, else local worker processes); needs the [cluster] extra, "
                        "docs/cluster.md")


@contextmanager
def cluster_executor(args: argparse.Namespace, workers: int) -> Iterator["Executor | None"]:
    """The Dask executor ``--cluster`` (or ``$ULTRAHIT_CLUSTER``) names, connected before any job
    starts and closed on leaving; None without one (the command's own process pool). A missing
    extra or a scheduler that does not answer is a one-line ``ValueError`` (exit status 2)."""
    from ..rollout.executors import DaskCluster, resolve_cluster
    address = resolve_cluster(getattr(args, "cluster", None))
    if address is None:
        yield None
        return
    with DaskCluster(address, workers=workers) as ex:
        yield ex
