"""``ultrahit generate``, ``views``, ``dataset``, ``serve``, ``train``, ``pretrain``, ``evaluate-offline``,
``dagger`` and ``stop-refit``: the data, learning and console programs."""
from __future__ import annotations

import argparse
import re
from pathlib import Path

from ..models.families import families
from .common import add_cluster, add_population, cluster_executor, command


def _build_generate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="datasets/expert", help="dataset folder (created or resumed)")
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper", "scale", "tiny"],
                   help="cpu: 48 train + 8 val subjects; paper: the paper's counts; scale: every train subject "
                        "and a cohort of 1,000 further anatomies, consistent labels; tiny: tests")
    p.add_argument("--train-subjects", type=int, help="override the preset's number of train subjects")
    p.add_argument("--val-subjects", type=int, help="override the preset's number of val subjects")
    p.add_argument("--trajectories", type=float, help="trajectories per subject (mean)")
    p.add_argument("--poor-share", type=float, help="share of poor starts (0..1)")
    p.add_argument("--motion-share", type=float, help="share of scans with patient motion (0..1)")
    p.add_argument("--workers", type=int, help="worker processes (default 2)")
    p.add_argument("--seed", type=int)
    p.add_argument("--cohort", type=int, help="further training anatomies C0000.. beyond the population "
                                             "(checked to be none of its val/test subjects)")
    p.add_argument("--cohort-seed", type=int, help="seed of the cohort's anatomies (default 1)")
    p.add_argument("--labels", choices=["executed", "consistent"], default=None,
                   help="executed: the demonstrating expert's own decisions (default); consistent: the same "
                        "trajectories, labelled by the expert's deterministic labelling mode at each state "
                        "(label.action beside the executed action, as in DAgger rollouts); default: the "
                        "preset's (executed, consistent for scale)")
    add_population(p)
    add_cluster(p)


@command("generate", "record expert demonstrations into a LeRobot v3.0 dataset (resumable)")(_build_generate)
def _run_generate(args: argparse.Namespace) -> int:
    from ..rollout.generate import GenerateConfig, generate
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
                      ("motion_share", "motion_share"), ("workers", "workers"), ("seed", "seed"),
                      ("cohort", "cohort"), ("cohort_seed", "cohort_seed"), ("labels", "labels")):
        if getattr(args, name) is not None:
            over[key] = getattr(args, name)
    cfg = GenerateConfig.preset(args.preset, **over)
    with cluster_executor(args, cfg.workers) as ex:
        s = generate(args.out, cfg, executor=ex)
    print(f"{args.out}: {s['new']} new scans ({s['skipped']} already there), {s['frames']} frames, "
          f"{s['successes']} successful, {s['minutes']:.1f} min: {s['scans_per_min']:.1f} scans/min, "
          f"{s['frames_per_min']:.0f} samples/min; worker peak RSS {s['worker_peak_rss_mib']:.0f} MiB")
    return 0


def _build_views(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="datasets/views", help="dataset folder (created or resumed)")
    p.add_argument("--preset", default="cpu", choices=["cpu", "scale", "tiny"],
                   help="cpu: 12 train + 3 val subjects, one path each, 4 views a step; scale: every train "
                        "subject and a cohort of 1,000 further anatomies, 2 paths each, 3 views a step "
                        "(about 750k frames); tiny: tests")
    p.add_argument("--workers", type=int, help="worker processes (default 2)")
    p.add_argument("--cohort", type=int, help="further training anatomies C0000.. beyond the population "
                                             "(checked to be none of its val/test subjects)")
    p.add_argument("--views-per-step", type=int,
                   help="views per expert decision: the path pose and K-1 perturbed poses (default: the preset's)")
    p.add_argument("--paths-per-subject", type=float,
                   help="expert paths per subject, a mean (fractions spread the extra paths; default: the "
                        "preset's): 1 gives the most distinct anatomies for the same rendering time")
    p.add_argument("--seed", type=int)
    add_population(p)
    add_cluster(p)


@command("views", "render probe views around and off the expert's paths, each labelled with the privileged "
                  "geometry, the expert's state and label and the success test (resumable)")(_build_views)
def _run_views(args: argparse.Namespace) -> int:
    from ..rollout.views import ViewsConfig, views
    if not args.out.strip():
        raise ValueError("--out is empty: give the dataset folder to create or resume")
    over: dict = {"population_seed": args.population_seed, "population_size": args.population_size}
    for name in ("workers", "cohort", "views_per_step", "paths_per_subject", "seed"):
        if getattr(args, name) is not None:
            over[name] = getattr(args, name)
    cfg = ViewsConfig.preset(args.preset, **over)
    with cluster_executor(args, cfg.workers) as ex:
        s = views(args.out, cfg, executor=ex)
    print(f"{args.out}: {s['new']} new paths ({s['skipped']} already there), {s['frames']} frames, "
          f"{s['minutes']:.1f} min: {s['frames_per_s']:.1f} frames/s (views alone {s['view_frames_per_s']:.1f} "
          f"frames/s per worker){'; ' + str(len(s['errors'])) + ' failed paths' if s['errors'] else ''}")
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
    from .dataset import run_dataset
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
    p.add_argument("--reports", default=None, metavar="DIR",
                   help="where each autonomous scan's end-of-scan report is saved (default: beside the dataset, "
                        "DATASET-reports)")
    p.add_argument("--subject", default="standard", help="subject loaded at start (see `ultrahit subject --help`)")
    p.add_argument("--subjects-kept", type=int, default=2, metavar="N",
                   help="subjects whose anatomy (~50 MB each) stays in memory for a quick return; older ones "
                        "are let go and built again when chosen again")
    p.add_argument("--policy", default=None,
                   help="default autonomous policy (default: ultrahit when its model folder loads, else expert)")
    p.add_argument("--run", default=None, help="run folder of the learned policies (default: models/ultrahit-cpu/ "
                                               "or $ULTRAHIT_MODEL)")
    p.add_argument("--backend", default="auto", choices=["auto", "onnx", "torch"],
                   help="what runs the learned policies' networks: onnx (the run's export, `ultrahit export-onnx`: "
                        "no torch in the console, ~600 MB less), torch, or auto (onnx where the run has a "
                        "current export; default)")
    p.add_argument("--display-fps", type=float, default=20.0, help="ultrasound display frames per second")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="another web origin (https://host:port) whose pages may open the console's WebSockets "
                        "(repeatable; the console's own and the viser console's are always allowed)")
    add_population(p)


@command("serve", "run the console: REST API + operator page + viser 3-D console, one simulated robot")(_build_serve)
def _run_serve(args: argparse.Namespace) -> int:
    from server.app import serve
    from server.config import ConsoleConfig
    cfg = ConsoleConfig(host=args.host, api_port=args.port, viser_port=args.viser_port, viser=not args.no_viser,
                        viser_detail=args.viser_detail,
                        public_host=args.public_host, dataset_root=Path(args.dataset),
                        reports_root=None if args.reports is None else Path(args.reports),
                        population_seed=args.population_seed,
                        population_size=args.population_size, default_subject=args.subject,
                        subjects_kept=args.subjects_kept,
                        display_fps=args.display_fps, log_level=args.log_level,
                        allowed_origins=tuple(args.allow_origin), policy=args.policy,
                        run=None if args.run is None else Path(args.run), backend=args.backend)
    return serve(cfg)


def _build_train(p: argparse.ArgumentParser) -> None:
    from .train import build_train
    build_train(p)


@command("train", f"train the UltraHiT models ({', '.join(families())}) on an expert dataset")(_build_train)
def _run_train(args: argparse.Namespace) -> int:
    from .train import run_train
    return run_train(args)


def _build_pretrain(p: argparse.ArgumentParser) -> None:
    from .train import build_pretrain
    build_pretrain(p)


@command("pretrain", "pre-train the shared image encoder on privileged targets (the expert's state, view "
                     "scores, success test, stage) from view datasets and demonstrations (resumable)")(_build_pretrain)
def _run_pretrain(args: argparse.Namespace) -> int:
    from .train import run_pretrain_cli
    return run_pretrain_cli(args)


def _build_compose(p: argparse.ArgumentParser) -> None:
    from .train import build_compose
    build_compose(p)


@command("compose", "one image-policy run from heads trained on the expert's state (--preset state) and an "
                    "encoder pre-trained to estimate that state from the image (`ultrahit pretrain`)")(_build_compose)
def _run_compose(args: argparse.Namespace) -> int:
    from .train import run_compose
    return run_compose(args)


def _build_ensemble(p: argparse.ArgumentParser) -> None:
    p.add_argument("--member", action="append", required=True, metavar="RUN",
                   help="a run of heads trained on the expert's state (a composed run, say); at least two, all "
                        "fed the same perception")
    p.add_argument("--out", required=True, help="the ensemble folder to write (new or empty)")


@command("ensemble", "one policy from twin runs (another seed or data draw of one recipe): every decision on "
                     "the mean of their probabilities")(_build_ensemble)
def _run_ensemble(args: argparse.Namespace) -> int:
    from ..policies.learned.ensemble import write_ensemble
    out = write_ensemble(args.member, args.out)
    print(f"wrote {out}: {len(args.member)} members; run it with `ultrahit scan --policy ultrahit --run {out}` or "
          f"`scripts/val_closed_loop.py {out}`")
    return 0


def _build_export_onnx(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", nargs="?", default=None,
                   help="run folder (default: the shipped model, models/ultrahit-cpu/ or $ULTRAHIT_MODEL)")
    p.add_argument("--check", action="store_true",
                   help="export nothing: say whether the run's export is current (exit 0) or not (exit 1)")


@command("export-onnx", "export a run's runtime networks (into .cache/onnx/, or $ULTRAHIT_CACHE) so the learned "
                        "policies run on ONNX "
                        "Runtime without torch (the console's ~600 MB; make setup does this for the shipped "
                        "model)")(_build_export_onnx)
def _run_export_onnx(args: argparse.Namespace) -> int:
    from ..policies.learned.onnx_runtime import export_dir, export_problem
    from ..policies.learned.run_folder import resolve_run
    root = resolve_run(args.run)
    problem = export_problem(root)
    if args.check:
        print(f"ultrahit export-onnx: {problem}" if problem else
              f"ultrahit export-onnx: the export of {root} is current ({export_dir(root)})")
        return 1 if problem else 0
    from ..policies.learned.onnx_export import export_onnx
    why = re.sub(r"(: re-export with | \(write it with )`[^`]*`\)?", "", problem) if problem else "current; refreshed"
    print(f"ultrahit export-onnx: exporting {root} ({why}) to {export_dir(root)}")
    export_onnx(root)
    return 0


def _build_evaluate_offline(p: argparse.ArgumentParser) -> None:
    from .train import build_evaluate
    build_evaluate(p)


@command("evaluate-offline", "offline metrics of a trained run (Table II, T ablation, confusion matrices)")(
    _build_evaluate_offline)
def _run_evaluate_offline(args: argparse.Namespace) -> int:
    from .train import run_evaluate
    return run_evaluate(args)


def _build_probe(p: argparse.ArgumentParser) -> None:
    from .train import build_probe
    build_probe(p)


@command("probe", "how well a run's image encoder sees the expert's decision variables (R², error, sign "
                  "accuracy per variable on val subjects; the noise the decision ceiling takes)")(_build_probe)
def _run_probe(args: argparse.Namespace) -> int:
    from .train import run_probe
    return run_probe(args)


def _build_dagger(p: argparse.ArgumentParser) -> None:
    from .train import build_dagger
    build_dagger(p)


@command("dagger", "DAgger: roll the learned policy out, let the privileged expert label its states, retrain; "
                   "per-round closed-loop figures and learning curve (resumable)")(_build_dagger)
def _run_dagger(args: argparse.Namespace) -> int:
    from .train import run_dagger_cli
    return run_dagger_cli(args)


def _build_stop_refit(p: argparse.ArgumentParser) -> None:
    from .train import build_stop_refit
    build_stop_refit(p)


@command("stop-refit", "refit the stage-2 Stop Model on the policy's own scans against the success test; the "
                       "stop rule chosen by exact replay; writes a new run folder (resumable)")(_build_stop_refit)
def _run_stop_refit(args: argparse.Namespace) -> int:
    from .train import run_stop_refit_cli
    return run_stop_refit_cli(args)
