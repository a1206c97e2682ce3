"""``ultrahit gallery``, ``subject`` and ``population``: the simulated subjects and their views."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..anatomy import PARAM_SPECS
from ..anatomy.params import HIGH_BIFURCATION_PREVALENCE, MEDIAL_TAKEOFF_PREVALENCE, TORTUOSITY_PREVALENCE
from ..anatomy.specs import population_split, resolve_subject, resolve_subjects
from .common import add_population, command, population_of


def _build_gallery(p: argparse.ArgumentParser) -> None:
    p.add_argument("--subject", action="append", default=None,
                   help="subject(s) to render (default: standard, S0001, S0003); see `ultrahit subject --help`")
    p.add_argument("--out", default="outputs/gallery", help="output folder for the PNGs")
    add_population(p)


@command("gallery", "write a PNG gallery of standard views for subjects")(_build_gallery)
def _run_gallery(args: argparse.Namespace) -> int:
    from ..ultrasound.gallery import render_gallery
    pop = population_of(args)
    specs = args.subject or ["standard", "S0001", "S0003"]
    for subj in [s for spec in specs for s in resolve_subjects(spec, pop)]:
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
    add_population(p)


@command("subject", "print a subject's JSON (every parameter explicit)")(_build_subject)
def _run_subject(args: argparse.Namespace) -> int:
    if args.save is not None:
        if not args.save.strip():
            raise ValueError("--save is empty: give the .json file to write")
        if Path(args.save).is_file():
            raise ValueError(f"--save {args.save} already exists; give a new path (a saved subject, perhaps edited "
                             "by hand, is never replaced)")
    pop = population_of(args)
    subj = resolve_subject(args.subject, pop)
    d = subj.to_dict()
    split = population_split(subj, pop)
    if split is not None:
        d["split"] = split
    elif subj.subject_id in pop.ids():
        print(f"note: {subj.subject_id} here differs from population subject {subj.subject_id} "
              "(edited parameters); it belongs to no split", file=sys.stderr)
    print(json.dumps(d, indent=2))
    if args.save is not None:
        print(f"saved {subj.save(args.save)}", file=sys.stderr)
    return 0


def _build_population(p: argparse.ArgumentParser) -> None:
    add_population(p)
    p.add_argument("--census", action="store_true",
                   help="also draw every subject: rejected fraction and the variation table (~1 min)")


@command("population", "list the variation parameters, their distributions and the splits")(_build_population)
def _run_population(args: argparse.Namespace) -> int:
    pop = population_of(args)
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
    if args.census:
        from ..anatomy.census import format_census, take_census
        print("\n" + format_census(take_census(pop)))
    return 0


def _build_warm(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=2, help="actions of the warm-up scan")


@command("warm", "compile the simulator's numba kernels into their on-disk cache (make setup does this; "
                 "else each process's first scan compiles them: ~5 s and ~50 MB more)")(_build_warm)
def _run_warm(args: argparse.Namespace) -> int:
    if args.steps < 1:
        raise ValueError(f"--steps {args.steps}: give at least 1 action")
    from ..env.kernels import compile_kernels
    report = compile_kernels(steps=args.steps)
    print(f"ultrahit warm: {report.summary()}")
    for name in report.compiled:
        print(f"  compiled {name}")
    return 0
