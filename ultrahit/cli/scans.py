"""``ultrahit scan``, ``trials``, ``table1``, ``executor`` and ``policies``: closed-loop scans."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..anatomy import Population, Subject
from ..anatomy.specs import resolve_subject, resolve_subjects
from .common import add_cluster, add_population, cluster_executor, command, population_of

_RUN_HELP = ("trained run folder (`ultrahit train --out`) for the learned policies (ultrahit, ultrahit-single, "
             "e2e-single); default: the shipped models/ultrahit-cpu/")


def _output_file(path: str, suffix: str, option: str, overwrite: bool) -> Path:
    """``path`` as the file a command will write, checked before any work is done: not a folder,
    ending in ``suffix`` (added when it has none), and, unless ``overwrite``, not an existing file
    (results already saved are never replaced)."""
    if not path.strip():
        raise ValueError(f"{option} is empty: give the {suffix} file to write")
    out = Path(path)
    if out.is_dir():
        raise ValueError(f"{option} {path} is a folder; give the file to write, e.g. {out / ('result' + suffix)}")
    if not out.suffix:
        out = out.with_suffix(suffix)
    if out.suffix.lower() != suffix:
        raise ValueError(f"{option} {path} must be a {suffix} file")
    if not overwrite and out.exists():
        raise ValueError(f"{option} {out} already exists; give a new path (results already saved are never replaced)")
    return out


def _build_scan(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default="rule-based", help="registered policy name (see `ultrahit policies`)")
    p.add_argument("--subject", default="standard", help="subject spec (see `ultrahit subject --help`)")
    p.add_argument("--start", default="good", choices=["good", "poor"],
                   help="start pose: good, or poor (CCA faint, near the edge)")
    p.add_argument("--motion", default="still", choices=["still", "moderate"], help="patient motion during the scan")
    p.add_argument("--seed", type=int, default=0, help="seed of the start pose, motion and image noise")
    p.add_argument("--out", default="outputs/scan.png", help="PNG report path")
    p.add_argument("--run", default=None, help=_RUN_HELP)
    add_population(p)


@command("scan", "run one closed-loop scan and write a PNG report (path, force, scores, frames)")(_build_scan)
def _run_scan(args: argparse.Namespace) -> int:
    from ..env import ScanEnv
    from ..evaluation.plots import key_steps, scan_report
    from ..evaluation.trials import policy_kwargs_for
    from ..policies import make_policy
    from ..rollout.scan import run_scan
    report = _output_file(args.out, ".png", "--out", overwrite=True)  # a report PNG is redrawn, like a plot
    subj = resolve_subject(args.subject, population_of(args))
    policy = make_policy(args.policy, **policy_kwargs_for([args.policy], args.run)[args.policy])
    env = ScanEnv()
    images: list = []
    res = run_scan(env, policy, subj, args.start, None if args.motion == "still" else args.motion, args.seed,
                   on_step=lambda o, i, d: images.append(o["image"]), on_reset=lambda o, i: images.append(o["image"]))
    frames = {i: images[i] for i in key_steps(env.trace)}
    title = (f"{args.policy} on {subj.subject_id} ({args.start} start, {args.motion}): "
             f"{'SUCCESS' if res.final_ica else 'failed: ' + str(res.failure)}, {res.scan_time_s:.0f} s, "
             f"{res.corrections} corrections")
    out = scan_report(env.anatomy, env.trace, frames, title, report,
                      safe_force_n=env.config.sim.impedance.safe_force_n)
    print(title)
    print(f"report: {out}")
    return 0


_SUBJECT_HELP = ("subject(s) to run instead of a split: any subject spec (see `ultrahit subject --help`), "
                 "a subject .json file or a folder of them; repeat for more")


def _build_trials(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", action="append", default=None, help="policy name(s); default rule-based")
    p.add_argument("--split", default="test", choices=["train", "val", "test"], help="population split of the subjects")
    p.add_argument("--subjects", type=int, default=None, help="first N subjects of the split (default all)")
    p.add_argument("--subject", action="append", default=None, help=_SUBJECT_HELP)
    p.add_argument("--start", action="append", default=None, choices=["good", "poor"],
                   help="start condition(s), repeatable (default good)")
    p.add_argument("--motion", action="append", default=None, choices=["still", "moderate"],
                   help="patient motion(s), repeatable (default still)")
    p.add_argument("--repeats", type=int, default=1, help="scans per subject x start x motion")
    p.add_argument("--seed", type=int, default=0, help="seed of the start pose, motion and image noise")
    p.add_argument("--save", help="write per-scan results as JSON here")
    p.add_argument("--workers", type=int, default=1, help="scans in parallel processes")
    p.add_argument("--run", default=None, help=_RUN_HELP)
    add_population(p)
    add_cluster(p)


@command("trials", "closed-loop trials of policies over a subject split; prints Table-I metrics")(_build_trials)
def _run_trials(args: argparse.Namespace) -> int:
    from ..evaluation.trials import format_table, policy_kwargs_for, run_trials, save_results, summarize
    save = _output_file(args.save, ".json", "--save", overwrite=False) if args.save is not None else None
    pop = population_of(args)
    subjects = _trial_subjects(args, pop)
    motions = [None if m == "still" else m for m in (args.motion or ["still"])]
    summaries, all_results = [], []
    kwargs = policy_kwargs_for(args.policy or ["rule-based"], getattr(args, "run", None))
    with cluster_executor(args, args.workers) as ex:
        for name in args.policy or ["rule-based"]:
            res = run_trials(name, subjects, starts=args.start or ["good"], motions=motions, repeats=args.repeats,
                             seed=args.seed, workers=args.workers, policy_kwargs=kwargs[name], executor=ex)
            all_results += res
            summaries.append(summarize(res))
    cohort = "given" if getattr(args, "subject", None) else args.split
    print(f"\n{len(subjects)} {cohort} subjects\n" + format_table(summaries))
    for s in summaries:
        fails = ", ".join(f"{k}: {v}" for k, v in s["failures"].items() if v)
        print(f"{s['policy']}: failures {fails or 'none'}")
    if save is not None:
        save_results(all_results, save)
        print(f"results: {save}")
    return 0


def _trial_subjects(args: argparse.Namespace, pop: Population) -> list[Subject]:
    """The subjects of ``trials`` / ``executor``: the ``--subject`` specs, else the split."""
    if args.subjects is not None and args.subjects < 1:
        raise ValueError(f"--subjects must be at least 1, got {args.subjects}")
    if getattr(args, "subject", None):
        subjects = [s for spec in args.subject for s in resolve_subjects(spec, pop)]
    else:
        subjects = [pop.subject(i) for i in pop.split(args.split)]
    return subjects if args.subjects is None else subjects[:args.subjects]


def _build_table1(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="report folder (created, or continued with the same settings)")
    p.add_argument("--method", action="append", default=None, metavar="POLICY[=RUN]",
                   help="registered policy, optionally with its training run folder (ultrahit=runs/cpu); "
                        "repeat for more (default: every registered method of the paper's Table I + expert)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"], help="population split of the subjects")
    p.add_argument("--subjects", type=int, default=None, help="first N subjects of the split (default all)")
    p.add_argument("--subject", action="append", default=None, help=_SUBJECT_HELP)
    p.add_argument("--start", action="append", default=None, choices=["good", "poor"], help="default good")
    p.add_argument("--motion", action="append", default=None, choices=["still", "moderate"], help="default still")
    p.add_argument("--repeats", type=int, default=1, help="scans per subject x start x motion")
    p.add_argument("--seed", type=int, default=0, help="seed of the start pose, motion and image noise")
    p.add_argument("--encoder", default=None, metavar="RUN",
                   help="run folder whose Stop Model encodes frames for the cosine similarity "
                        "(default: the first --method run folder; none: the column is n/a)")
    p.add_argument("--workers", type=int, default=1, help="scans in parallel processes")
    p.add_argument("--no-examples", action="store_true", help="skip the example scan PNG per method")
    p.add_argument("--option", action="append", default=[], metavar="NAME=JSON",
                   help="a runtime option of the learned methods (LearnedPolicyConfig), e.g. revisit_after_s=null "
                        "or stop_threshold_s2=0.5; repeat for more (recorded in settings.json)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a field of the run's configuration (Table1Config), e.g. repeats=2 or start_method=spawn "
                        "(VALUE is JSON, else the bare string); repeat for more")
    add_population(p)
    add_cluster(p)


@command("table1", "the paper's Table I and robustness study: every method x subject x start x motion, "
                   "closed loop, resumable; writes table1.md, PNGs and per-scan JSON")(_build_table1)
def _run_table1(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from ..evaluation.table1.report import write_report
    from ..evaluation.table1.run import (
        Table1Config,
        default_methods,
        parse_methods,
        parse_options,
        run_table1,
        set_fields,
    )
    from ..policies.registry import takes_run_folder
    pop = population_of(args)
    if args.method:
        methods = parse_methods(args.method)
    else:
        methods, missing = default_methods()
        if missing:
            print(f"note: not registered, left out: {', '.join(missing)}", file=sys.stderr)
    if args.option:
        opts = tuple(sorted(parse_options(args.option).items()))
        methods = [replace(m, options=opts) if takes_run_folder(m.policy) else m for m in methods]
    cfg = Table1Config(methods=methods, subjects=_trial_subjects(args, pop),
                       cohort="given" if args.subject else args.split, starts=tuple(args.start or ["good"]),
                       motions=tuple(args.motion or ["still"]), repeats=args.repeats, seed=args.seed,
                       encoder_run=args.encoder, workers=args.workers, examples=not args.no_examples,
                       population={"seed": pop.seed, "size": pop.size})
    cfg = set_fields(cfg, args.set)
    with cluster_executor(args, cfg.workers) as ex:
        records = run_table1(cfg, args.out, executor=ex)  # loads the encoder of cfg.encoder_run (in each worker too)
    rep = write_report(cfg, records, args.out, json.loads((Path(args.out) / "settings.json").read_text()))
    print(rep["markdown"])
    for name, path in rep["paths"].items():
        print(f"{name}: {path}")
    return 0


def _build_executor(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split", default="test", choices=["train", "val", "test"], help="population split of the subjects")
    p.add_argument("--subjects", type=int, default=None, help="first N subjects (default all)")
    p.add_argument("--subject", action="append", default=None, help=_SUBJECT_HELP)
    p.add_argument("--start", default="good", choices=["good", "poor"],
                   help="start pose: good, or poor (CCA faint, near the edge)")
    p.add_argument("--seed", type=int, default=0, help="seed of the start pose, motion and image noise")
    p.add_argument("--workers", type=int, default=1, help="scans in parallel processes")
    add_population(p)


@command("executor", "run the Standardized Path Executor with ground-truth stopping; "
                     "print its success rate")(_build_executor)
def _run_executor(args: argparse.Namespace) -> int:
    args.policy, args.motion, args.repeats, args.save = ["rule-based"], None, 1, None
    args.workers = getattr(args, "workers", 1)
    args.start = [args.start]
    return _run_trials(args)


@command("policies", "list the registered policies")(lambda p: None)
def _run_policies(args: argparse.Namespace) -> int:
    from ..policies import available_policies
    for name, desc in available_policies().items():
        print(f"{name:22s} {desc}")
    return 0
