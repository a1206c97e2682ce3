"""What every ``ultrahit`` sub-command module shares: the command registry and the population
options. The command modules register themselves here; :mod:`.main` builds the parser."""
from __future__ import annotations

import argparse
from typing import Callable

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
