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


def _build_population(p: argparse.ArgumentParser) -> None:
    _add_population(p)
    p.add_argument("--census", action="store_true",
                   help="also draw every subject: rejected fraction and the variation table (~1 min)")


@command("population", "list the variation parameters, their distributions and the splits")(_build_population)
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
    if args.census:
        from .anatomy.census import format_census, take_census
        print("\n" + format_census(take_census(pop)))
    return 0


def _build_scan(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default="rule-based", help="registered policy name (see `ultrahit policies`)")
    p.add_argument("--subject", default="standard", help="subject spec (see `ultrahit subject --help`)")
    p.add_argument("--start", default="good", choices=["good", "poor"])
    p.add_argument("--motion", default="still", choices=["still", "moderate"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/scan.png", help="PNG report path")
    _add_population(p)


@command("scan", "run one closed-loop scan and write a PNG report (path, force, scores, frames)")(_build_scan)
def _run_scan(args: argparse.Namespace) -> int:
    from .env import ScanEnv
    from .evaluation.plots import key_steps, scan_report
    from .evaluation.trials import run_scan
    from .policies import make_policy
    subj = resolve_subject(args.subject, _population(args))
    env = ScanEnv()
    images: list = []
    policy = make_policy(args.policy)
    res = run_scan(env, policy, subj, args.start, None if args.motion == "still" else args.motion, args.seed,
                   on_step=lambda o, i, d: images.append(o["image"]), on_reset=lambda o, i: images.append(o["image"]))
    frames = {i: images[i] for i in key_steps(env.trace)}
    title = (f"{args.policy} on {subj.subject_id} ({args.start} start, {args.motion}): "
             f"{'SUCCESS' if res.final_ica else 'failed: ' + str(res.failure)}, {res.scan_time_s:.0f} s, "
             f"{res.corrections} corrections")
    out = scan_report(env.anatomy, env.trace, frames, title, args.out,
                      safe_force_n=env.config.sim.impedance.safe_force_n)
    print(title)
    print(f"report: {out}")
    return 0


def _build_trials(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", action="append", default=None, help="policy name(s); default rule-based")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--subjects", type=int, default=None, help="first N subjects of the split (default all)")
    p.add_argument("--start", action="append", default=None, choices=["good", "poor"])
    p.add_argument("--motion", action="append", default=None, choices=["still", "moderate"])
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save", help="write per-scan results as JSON here")
    p.add_argument("--workers", type=int, default=1, help="scans in parallel processes")
    _add_population(p)


@command("trials", "closed-loop trials of policies over a subject split; prints Table-I metrics")(_build_trials)
def _run_trials(args: argparse.Namespace) -> int:
    from .evaluation.trials import format_table, run_trials, save_results, summarize
    pop = _population(args)
    ids = pop.split(args.split)
    if args.subjects is not None:
        if args.subjects < 1:
            raise ValueError(f"--subjects must be at least 1, got {args.subjects}")
        ids = ids[:args.subjects]
    subjects = [pop.subject(i) for i in ids]
    motions = [None if m == "still" else m for m in (args.motion or ["still"])]
    summaries, all_results = [], []
    for name in args.policy or ["rule-based"]:
        res = run_trials(name, subjects, starts=args.start or ["good"], motions=motions,
                         repeats=args.repeats, seed=args.seed, workers=args.workers)
        all_results += res
        summaries.append(summarize(res))
    print(f"\n{len(subjects)} {args.split} subjects\n" + format_table(summaries))
    for s in summaries:
        fails = ", ".join(f"{k}: {v}" for k, v in s["failures"].items() if v)
        print(f"{s['policy']}: failures {fails or 'none'}")
    if args.save:
        save_results(all_results, args.save)
        print(f"results: {args.save}")
    return 0


def _build_executor(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--subjects", type=int, default=None)
    p.add_argument("--start", default="good", choices=["good", "poor"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="scans in parallel processes")
    _add_population(p)


@command("executor", "run the Standardized Path Executor with ground-truth stopping; print its success rate")(_build_executor)
def _run_executor(args: argparse.Namespace) -> int:
    args.policy, args.motion, args.repeats, args.save = ["rule-based"], None, 1, None
    args.workers = getattr(args, "workers", 1)
    args.start = [args.start]
    return _run_trials(args)


@command("policies", "list the registered policies")(lambda p: None)
def _run_policies(args: argparse.Namespace) -> int:
    from .policies import available_policies
    for name, desc in available_policies().items():
        print(f"{name:22s} {desc}")
    return 0


def _build_generate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="datasets/expert", help="dataset folder (created or resumed)")
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper", "tiny"])
    p.add_argument("--train-subjects", type=int, help="override the preset's number of train subjects")
    p.add_argument("--val-subjects", type=int, help="override the preset's number of val subjects")
    p.add_argument("--trajectories", type=float, help="trajectories per subject (mean)")
    p.add_argument("--poor-share", type=float, help="share of poor starts (0..1)")
    p.add_argument("--motion-share", type=float, help="share of scans with patient motion (0..1)")
    p.add_argument("--workers", type=int, help="worker processes (default 2)")
    p.add_argument("--seed", type=int)
    _add_population(p)


@command("generate", "record expert demonstrations into a LeRobot v3.0 dataset (resumable)")(_build_generate)
def _run_generate(args: argparse.Namespace) -> int:
    from .generation import GenerateConfig, generate
    over: dict = {"population_seed": args.population_seed, "population_size": args.population_size}
    base = GenerateConfig.preset(args.preset)
    if args.train_subjects is not None or args.val_subjects is not None:
        subj = dict(base.subjects)
        if args.train_subjects is not None:
            subj["train"] = args.train_subjects
        if args.val_subjects is not None:
            subj["val"] = args.val_subjects
        over["subjects"] = subj
    for name, key in (("trajectories", "trajectories_per_subject"), ("poor_share", "poor_start_share"),
                      ("motion_share", "motion_share"), ("workers", "workers"), ("seed", "seed")):
        if getattr(args, name) is not None:
            over[key] = getattr(args, name)
    cfg = GenerateConfig.preset(args.preset, **over)
    s = generate(args.out, cfg)
    print(f"{args.out}: {s['new']} new scans ({s['skipped']} already there), {s['frames']} frames, "
          f"{s['successes']} successful, {s['minutes']:.1f} min: {s['scans_per_min']:.1f} scans/min, "
          f"{s['frames_per_min']:.0f} samples/min; worker peak RSS {s['worker_peak_rss_mib']:.0f} MiB")
    return 0


def _build_dataset(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["info"])
    p.add_argument("path", help="dataset folder")
    p.add_argument("--png", help="PNG path (default PATH/meta/summary.png... written next to the dataset)")


@command("dataset", "inspect a demonstration dataset: `ultrahit dataset info PATH`")(_build_dataset)
def _run_dataset(args: argparse.Namespace) -> int:
    from .data.info import dataset_summary, format_summary, summary_png
    if not (Path(args.path) / "meta" / "info.json").is_file():
        raise ValueError(f"{args.path} is not a dataset (no meta/info.json)")
    s = dataset_summary(args.path)
    print(format_summary(s))
    png = summary_png(s, args.png or Path(args.path).with_name(Path(args.path).name + "_summary.png"))
    print(f"png: {png}")
    return 0


def _build_serve(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="bind address of both servers (default: this machine only)")
    p.add_argument("--port", type=int, default=8000, help="REST API, /docs and operator page port (8000)")
    p.add_argument("--viser-port", type=int, default=8080, help="3-D console (viser) port (8080)")
    p.add_argument("--no-viser", action="store_true", help="do not start the viser 3-D console")
    p.add_argument("--viser-detail", default="full", choices=["full", "light"],
                   help="3-D detail: 'light' for browsers without a GPU (coarse robot meshes)")
    p.add_argument("--public-host", default=None, help="host name the operator page links the 3-D console with")
    p.add_argument("--dataset", default="datasets/console", help="where recordings are saved")
    p.add_argument("--checkpoints", default="checkpoints", help="where learned policies look for checkpoints")
    p.add_argument("--subject", default="standard", help="subject loaded at start (see `ultrahit subject --help`)")
    p.add_argument("--display-fps", type=float, default=20.0, help="ultrasound display frames per second")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    _add_population(p)


@command("serve", "run the console: REST API + operator page + viser 3-D console, one simulated robot")(_build_serve)
def _run_serve(args: argparse.Namespace) -> int:
    from server.app import serve
    from server.config import ConsoleConfig
    cfg = ConsoleConfig(host=args.host, api_port=args.port, viser_port=args.viser_port, viser=not args.no_viser,
                        viser_detail=args.viser_detail,
                        public_host=args.public_host, dataset_root=Path(args.dataset),
                        checkpoints_root=Path(args.checkpoints), population_seed=args.population_seed,
                        population_size=args.population_size, default_subject=args.subject,
                        display_fps=args.display_fps, log_level=args.log_level)
    return serve(cfg)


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
