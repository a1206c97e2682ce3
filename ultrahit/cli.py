"""``ultrahit`` command line. Each sub-command imports its heavy modules lazily."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable

from .anatomy import PARAM_SPECS, Population, Subject
from .anatomy.specs import population_split, resolve_subject, resolve_subjects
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


def _add_population(p: argparse.ArgumentParser) -> None:
    p.add_argument("--population-seed", type=int, default=Population().seed,
                   help="seed of the simulated population (its subjects and their train/val/test split; "
                        "default %(default)s)")
    p.add_argument("--population-size", type=int, default=Population().size,
                   help="subjects in the population, S0000.. (default %(default)s)")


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
    _add_population(p)


@command("subject", "print a subject's JSON (every parameter explicit)")(_build_subject)
def _run_subject(args: argparse.Namespace) -> int:
    if args.save is not None:
        if not args.save.strip():
            raise ValueError("--save is empty: give the .json file to write")
        if Path(args.save).is_file():
            raise ValueError(f"--save {args.save} already exists; give a new path (a saved subject, perhaps edited "
                             "by hand, is never replaced)")
    pop = _population(args)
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
    _add_population(p)


@command("scan", "run one closed-loop scan and write a PNG report (path, force, scores, frames)")(_build_scan)
def _run_scan(args: argparse.Namespace) -> int:
    from .env import ScanEnv
    from .evaluation.plots import key_steps, scan_report
    from .evaluation.trials import policy_kwargs_for, run_scan
    from .policies import make_policy
    report = _output_file(args.out, ".png", "--out", overwrite=True)  # a report PNG is redrawn, like a plot
    subj = resolve_subject(args.subject, _population(args))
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
    _add_population(p)


@command("trials", "closed-loop trials of policies over a subject split; prints Table-I metrics")(_build_trials)
def _run_trials(args: argparse.Namespace) -> int:
    from .evaluation.trials import format_table, policy_kwargs_for, run_trials, save_results, summarize
    save = _output_file(args.save, ".json", "--save", overwrite=False) if args.save is not None else None
    pop = _population(args)
    subjects = _trial_subjects(args, pop)
    motions = [None if m == "still" else m for m in (args.motion or ["still"])]
    summaries, all_results = [], []
    kwargs = policy_kwargs_for(args.policy or ["rule-based"], getattr(args, "run", None))
    for name in args.policy or ["rule-based"]:
        res = run_trials(name, subjects, starts=args.start or ["good"], motions=motions,
                         repeats=args.repeats, seed=args.seed, workers=args.workers, policy_kwargs=kwargs[name])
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
    _add_population(p)


@command("table1", "the paper's Table I and robustness study: every method x subject x start x motion, "
                   "closed loop, resumable; writes table1.md, PNGs and per-scan JSON")(_build_table1)
def _run_table1(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from .evaluation.table1 import Table1Config, default_methods, parse_methods, parse_options, run_table1
    from .evaluation.table1_report import write_report
    from .policies.registry import takes_run_folder
    pop = _population(args)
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
    records = run_table1(cfg, args.out)  # loads the encoder of cfg.encoder_run (in each worker too)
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
    p.add_argument("--labels", choices=["executed", "consistent"], default="executed",
                   help="executed: the demonstrating expert's own decisions (default); consistent: the same "
                        "trajectories, labelled by the expert's deterministic labelling mode at each state "
                        "(label.action beside the executed action, as in DAgger rollouts)")
    _add_population(p)


@command("generate", "record expert demonstrations into a LeRobot v3.0 dataset (resumable)")(_build_generate)
def _run_generate(args: argparse.Namespace) -> int:
    from .generation import GenerateConfig, generate
    if not args.out.strip():
        raise ValueError("--out is empty: give the dataset folder to create or resume")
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
    cfg = GenerateConfig.preset(args.preset, labels=args.labels, **over)
    s = generate(args.out, cfg)
    print(f"{args.out}: {s['new']} new scans ({s['skipped']} already there), {s['frames']} frames, "
          f"{s['successes']} successful, {s['minutes']:.1f} min: {s['scans_per_min']:.1f} scans/min, "
          f"{s['frames_per_min']:.0f} samples/min; worker peak RSS {s['worker_peak_rss_mib']:.0f} MiB")
    return 0


def _build_dataset(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    info = sub.add_parser("info", help="counts, action histogram, routine/corrective, consistency check, PNG",
                          description="Summarise a dataset and check its metadata against its data; exit 1 "
                                      "on any inconsistency, 2 when PATH is not a readable dataset.")
    info.add_argument("path", help="dataset folder ('.' works)")
    info.add_argument("--png", help="summary PNG path (default: PATH_summary.png beside the dataset folder, "
                                    "e.g. datasets/expert_summary.png; a free numbered name if that exists). "
                                    "An existing file is never overwritten")
    imp = sub.add_parser("import-ultrabot", help="import an UltraBot training CSV (meta.csv) into a dataset",
                         description="Import UltraBot's CSV (path, action_key, stage, supervise_distance, "
                                     "d1..d6) into a new dataset, or append to one made by an earlier import. "
                                     "The same CSV is never imported twice into one dataset.")
    imp.add_argument("csv", help="UltraBot meta.csv")
    imp.add_argument("dest", help="dataset folder (created, or appended to)")
    imp.add_argument("--split", default="train", choices=["train", "val", "test"])
    imp.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=(256, 256),
                     help="resize images to H W (default 256 256)")
    imp.add_argument("--keep-size", action="store_true", help="keep the images' own size (all must match)")
    imp.add_argument("--fps", type=float, default=1.5, help="decision steps per second (default 1.5)")
    imp.add_argument("--image-root", help="folder the CSV's relative image paths start from (default: the CSV's)")
    exp = sub.add_parser("export-ultrabot", help="export a dataset as UltraBot's CSV + PNG images",
                         description="Write OUT/meta.csv and OUT/images/episode_NNNNNN/frame_NNNNNN.png "
                                     "(lossless copies of the stored PNGs). OUT must be new or empty.")
    exp.add_argument("path", help="dataset folder")
    exp.add_argument("out", help="output folder (must not exist or be empty)")
    exp.add_argument("--split", action="append", choices=["train", "val", "test"], default=None,
                     help="only episodes of this split (repeat for more; default all)")


@command("dataset", "datasets: `ultrahit dataset info PATH`, `import-ultrabot CSV DEST`, "
                    "`export-ultrabot PATH OUT`")(_build_dataset)
def _run_dataset(args: argparse.Namespace) -> int:
    from .data.cli import run_dataset
    return run_dataset(args)


def _build_serve(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="bind address of both servers (default: this machine only)")
    p.add_argument("--port", type=int, default=8000, help="REST API, /docs and operator page port (8000)")
    p.add_argument("--viser-port", type=int, default=8080, help="3-D console (viser) port (8080)")
    p.add_argument("--no-viser", action="store_true", help="do not start the viser 3-D console")
    p.add_argument("--viser-detail", default="full", choices=["full", "light"],
                   help="3-D detail: 'light' for browsers without a GPU (coarse robot meshes)")
    p.add_argument("--public-host", default=None, help="host name the operator page links the 3-D console with")
    p.add_argument("--dataset", default="datasets/console", help="where recordings are saved")
    p.add_argument("--subject", default="standard", help="subject loaded at start (see `ultrahit subject --help`)")
    p.add_argument("--policy", default=None,
                   help="default autonomous policy (default: ultrahit when its model folder loads, else expert)")
    p.add_argument("--run", default=None, help="run folder of the learned policies (default: models/ultrahit-cpu/ "
                                               "or $ULTRAHIT_MODEL)")
    p.add_argument("--display-fps", type=float, default=20.0, help="ultrasound display frames per second")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="another web origin (https://host:port) whose pages may open the console's WebSockets "
                        "(repeatable; the console's own and the viser console's are always allowed)")
    _add_population(p)


@command("serve", "run the console: REST API + operator page + viser 3-D console, one simulated robot")(_build_serve)
def _run_serve(args: argparse.Namespace) -> int:
    from server.app import serve
    from server.config import ConsoleConfig
    cfg = ConsoleConfig(host=args.host, api_port=args.port, viser_port=args.viser_port, viser=not args.no_viser,
                        viser_detail=args.viser_detail,
                        public_host=args.public_host, dataset_root=Path(args.dataset),
                        population_seed=args.population_seed,
                        population_size=args.population_size, default_subject=args.subject,
                        display_fps=args.display_fps, log_level=args.log_level,
                        allowed_origins=tuple(args.allow_origin), policy=args.policy,
                        run=None if args.run is None else Path(args.run))
    return serve(cfg)


def _build_train(p: argparse.ArgumentParser) -> None:
    from .training.cli import build_train
    build_train(p)


@command("train", "train the UltraHiT models (stop, gate, corrector, e2e) on an expert dataset")(_build_train)
def _run_train(args: argparse.Namespace) -> int:
    from .training.cli import run_train
    return run_train(args)


def _build_evaluate_offline(p: argparse.ArgumentParser) -> None:
    from .training.cli import build_evaluate
    build_evaluate(p)


@command("evaluate-offline", "offline metrics of a trained run (Table II, T ablation, confusion matrices)")(
    _build_evaluate_offline)
def _run_evaluate_offline(args: argparse.Namespace) -> int:
    from .training.cli import run_evaluate
    return run_evaluate(args)


def _build_dagger(p: argparse.ArgumentParser) -> None:
    from .training.cli import build_dagger
    build_dagger(p)


@command("dagger", "DAgger: roll the learned policy out, let the privileged expert label its states, retrain; "
                   "per-round closed-loop figures and learning curve (resumable)")(_build_dagger)
def _run_dagger(args: argparse.Namespace) -> int:
    from .training.cli import run_dagger_cli
    return run_dagger_cli(args)


def _build_stop_refit(p: argparse.ArgumentParser) -> None:
    from .training.cli import build_stop_refit
    build_stop_refit(p)


@command("stop-refit", "refit the stage-2 Stop Model on the policy's own scans against the success test; the "
                       "stop rule chosen by exact replay; writes a new run folder (resumable)")(_build_stop_refit)
def _run_stop_refit(args: argparse.Namespace) -> int:
    from .training.cli import run_stop_refit_cli
    return run_stop_refit_cli(args)


class _DefaultsFormatter(argparse.HelpFormatter):
    """Help that states each option's default, unless its help already says it or it has none."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if ("default" in text or d is None or d is False or d == [] or d is argparse.SUPPRESS
                or not action.option_strings or action.nargs == 0):
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ultrahit", description=__doc__)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_, build, _) in COMMANDS.items():
        build(sub.add_parser(name, help=help_, description=help_, formatter_class=_DefaultsFormatter))
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("ultrahit")
    except PackageNotFoundError:
        return "(not installed)"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command][2](args)
    except (ValueError, OSError) as e:  # bad input (or a path that cannot be written): a message, not a traceback
        print(f"ultrahit {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
