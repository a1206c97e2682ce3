"""``ultrahit`` command line. Each sub-command imports its heavy modules lazily."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable

from .anatomy import PARAM_SPECS, Population, Subject
from .anatomy.params import (HIGH_BIFURCATION_PREVALENCE, MEDIAL_TAKEOFF_PREVALENCE,
                             TORTUOSITY_PREVALENCE)

COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]] = {}


def command(name: str, help: str):
    """Register ``fn(args) -> exit code`` as sub-command ``name`` with its argument builder."""
    def deco(build: Callable[[argparse.ArgumentParser], None]):
        def wrap(run: Callable[[argparse.Namespace], int]):
            COMMANDS[name] = (help, build, run)
            return run
        return wrap
    return deco


def resolve_subject(spec: str, population: Population | None = None) -> Subject:
    """A subject from 'standard', 'standard-F', an id like 'S0007', 'seed:123' or a JSON path."""
    population = population or Population()
    if spec in ("standard", "standard-X"):
        return Subject.standard()
    if spec in ("standard-F", "standard-M"):
        return Subject.standard(spec[-1])
    if spec.startswith("seed:"):
        try:
            return Subject.sample(int(spec[5:]))
        except ValueError as e:
            raise ValueError(f"bad subject {spec!r}: {e}") from None
    if spec.endswith(".json"):
        path = Path(spec)
        if not path.is_file():
            raise ValueError(f"subject file {spec} does not exist")
        return Subject.load(path)
    if spec.startswith("S"):
        return population.subject(spec)
    raise ValueError(f"unknown subject {spec!r}: use 'standard', 'standard-F', 'standard-M', an id "
                     f"S0000..S{population.size - 1:04d}, 'seed:N' or a subject .json file")


def _add_population(p: argparse.ArgumentParser) -> None:
    p.add_argument("--population-seed", type=int, default=Population().seed)
    p.add_argument("--population-size", type=int, default=Population().size)


def _population(args: argparse.Namespace) -> Population:
    return Population(seed=args.population_seed, size=args.population_size)


def _build_gallery(p: argparse.ArgumentParser) -> None:
    p.add_argument("--subject", action="append", default=None,
                   help="subject(s) to render (default: standard, S0001, S0003); see `ultrahit subject --help`")
    p.add_argument("--out", default="outputs/gallery", help="output folder for the PNGs")
    _add_population(p)


@command("gallery", "write a PNG gallery of standard views for subjects")(_build_gallery)
def _run_gallery(args: argparse.Namespace) -> int:
    from .ultrasound.gallery import render_gallery
    pop = _population(args)
    specs = args.subject or ["standard", "S0001", "S0003"]
    for spec in specs:
        subj = resolve_subject(spec, pop)
        out = Path(args.out) / subj.subject_id
        paths = render_gallery(subj, out)
        subj.save(out / "subject.json")
        print(f"{subj.subject_id}: {len(paths)} images in {out}")
        for path in paths:
            print(f"  {path}")
    return 0


def _build_subject(p: argparse.ArgumentParser) -> None:
    p.add_argument("subject", help="'standard', 'standard-F', an id like S0007, 'seed:N' or a .json file")
    p.add_argument("--save", help="write the subject JSON to this path")
    _add_population(p)


@command("subject", "print a subject's JSON (every parameter explicit)")(_build_subject)
def _run_subject(args: argparse.Namespace) -> int:
    pop = _population(args)
    subj = resolve_subject(args.subject, pop)
    d = subj.to_dict()
    if subj.subject_id.startswith("S"):
        d["split"] = pop.split_of(subj.subject_id)
    print(json.dumps(d, indent=2))
    if args.save:
        print(f"saved {subj.save(args.save)}", file=sys.stderr)
    return 0


@command("population", "list the variation parameters, their distributions and the splits")(_add_population)
def _run_population(args: argparse.Namespace) -> int:
    pop = _population(args)
    print(f"population seed {pop.seed}, {pop.size} subjects")
    for name, ids in pop.splits().items():
        print(f"  {name:5s} {len(ids):4d}: {' '.join(ids[:8])}{' ...' if len(ids) > 8 else ''}")
    print("\ncategorical: sex F/M 50/50; ica_tortuosity " +
          ", ".join(f"{k} {v:.0%}" for k, v in TORTUOSITY_PREVALENCE.items()) +
          f"; ica_takeoff_variant medial {MEDIAL_TAKEOFF_PREVALENCE:.0%}; high bifurcation "
          f"{HIGH_BIFURCATION_PREVALENCE:.0%}")
    print(f"\n{'parameter':26s} {'unit':5s} {'range':>12s}  distribution")
    for s in PARAM_SPECS:
        print(f"{s.name:26s} {s.unit:5s} {f'[{s.lo:g}, {s.hi:g}]':>12s}  {s.describe()}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ultrahit", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_, build, _) in COMMANDS.items():
        build(sub.add_parser(name, help=help_, description=help_))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command][2](args)
    except ValueError as e:
        print(f"ultrahit {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
