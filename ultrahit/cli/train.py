"""Argument builders and runners of ``ultrahit train`` and ``ultrahit evaluate-offline``
(registered in :mod:`.pipeline`), and of ``pretrain``, ``dagger`` and ``stop-refit``."""
from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from pathlib import Path

from ..models.families import ALL, families, model_choices
from ..training.presets import PRESETS
from .common import add_cluster, cluster_executor

#: The specific flags of ``ultrahit train``, each a name for one preset field (``--set``).
TRAIN_FLAGS = {"device": "device", "policy_epochs": "heads.epochs", "e2e_epochs": "e2e.epochs",
               "e2e_stop_weight": "e2e.stop_weight", "e2e_shared_encoder": "e2e.shared_encoder"}
_SET_HELP = ("set a field of the configuration, FIELD=VALUE (VALUE is JSON: numbers, true/false, null, "
             "lists; else the bare string); repeat for more")


def build_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=None, help="dataset folder (from `ultrahit generate`); default: the one "
                                                "OUT/run.json records, when OUT is a run folder already")
    p.add_argument("--preset", default=None, choices=list(PRESETS),
                   help="recipe: paper (GPU), cpu, tiny (tests); default: the one OUT/run.json records, else cpu")
    p.add_argument("--out", required=True, help="run folder, e.g. runs/NAME")
    p.add_argument("--model", default=ALL, choices=list(model_choices()),
                   help="train one model family (default: all, in this order): "
                        + "; ".join(f"{f.name}: {f.description}" for f in families().values())
                        + " (gate / corrector need the run's Stop Model under the cpu preset)")
    p.add_argument("--resume", action="store_true", help="continue a killed run from its last checkpoints")
    p.add_argument("--device", default=None, help="override the preset's device (auto, cpu, cuda)")
    p.add_argument("--lengths", default=None,
                   help="window lengths T to train, comma-separated (default: the preset's, 1,3,5,7 for the ablation)")
    p.add_argument("--epochs-scale", type=float, default=1.0, help="multiply every epoch count of the preset "
                                                                   "(>= 1 epoch)")
    p.add_argument("--policy-epochs", type=int, default=None, metavar="N",
                   help="epochs of the gates and correctors, --set heads.epochs=N (default: the preset's; e.g. "
                        "fewer on a large DAgger aggregate)")
    p.add_argument("--e2e-epochs", type=int, default=None, metavar="N",
                   help="epochs of the E2E baseline, --set e2e.epochs=N (default: the preset's)")
    p.add_argument("--e2e-stop-weight", type=float, default=None, metavar="W",
                   help="cross-entropy weight of the E2E baseline's stop class, --set e2e.stop_weight=W (default: "
                        "the preset's; 1 is UltraBot's plain CE)")
    p.add_argument("--e2e-shared-encoder", action=argparse.BooleanOptionalAction, default=None,
                   help="train the E2E baseline's classifier on the run's frozen Stop Model encoder, --set "
                        "e2e.shared_encoder=true (default: the preset's)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help=f"{_SET_HELP}; dotted into the preset: heads.epochs=3, optimiser.lr=1e-3, "
                        "architecture.dropout=0.2, stop.imbalance=dense. Every preset option is part of the run: "
                        "an existing run folder continues with the preset its run.json records, and a value "
                        "that contradicts it is refused")


def run_train(args: argparse.Namespace) -> int:
    from ..core.settings import override, parse_overrides
    from ..models.io import CheckpointError
    from ..training.presets import get_preset
    from ..training.run import recorded_preset, recorded_run, train_run
    out = Path(args.out)
    prev = recorded_run(out)
    # An existing run folder continues with the preset and dataset it records (as LeRobot
    # resumes from train_config.json); options given on top must agree with them (train_run checks).
    if args.preset is not None:
        base = get_preset(args.preset)
    else:
        base = recorded_preset(prev, out) if prev else get_preset("cpu")
    data = args.data or (prev or {}).get("dataset")
    if not data:
        raise ValueError(f"--data is required: {out} is no run folder yet (no run.json names its dataset)")
    if args.device:
        from ..training.loop import pick_device
        pick_device(args.device)  # an unknown or absent device is refused before the data loads
    if not (math.isfinite(args.epochs_scale) and args.epochs_scale > 0):
        raise ValueError(f"--epochs-scale must be a positive number, got {args.epochs_scale}")
    changes: dict[str, object] = {}
    if args.epochs_scale != 1.0:
        changes.update({f"{g}.epochs": max(1, round(getattr(base, g).epochs * args.epochs_scale))
                        for g in ("stop", "heads", "e2e")})
    if args.lengths:
        try:
            changes["lengths"] = [int(t) for t in args.lengths.split(",")]
        except ValueError:
            raise ValueError(f"--lengths must be comma-separated integers like 1,5; got {args.lengths!r}") from None
    changes.update({path: getattr(args, flag) for flag, path in TRAIN_FLAGS.items() if getattr(args, flag) is not None})
    changes.update(parse_overrides(args.set))
    preset = override(base, changes, fixed=("name",))
    cmd = ("ultrahit " + " ".join(shlex.quote(a) for a in sys.argv[1:])
           if sys.argv[0].endswith(("ultrahit", "__main__.py")) else None)
    try:
        train_run(Path(data), preset, out, args.model, args.resume, command=cmd)
    except CheckpointError as e:
        raise ValueError(str(e)) from None
    return 0


def build_evaluate(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run folder written by `ultrahit train`")
    p.add_argument("--split", default="val", choices=["train", "val"],
                   help="subjects to evaluate on (test subjects are kept for closed-loop trials)")
    p.add_argument("--data", default=None, help="dataset folder (default: the one the run was trained on)")


def run_evaluate(args: argparse.Namespace) -> int:
    from ..evaluation.offline import evaluate_offline
    from ..models.io import CheckpointError
    try:
        res = evaluate_offline(Path(args.run), args.split, Path(args.data) if args.data else None)
    except CheckpointError as e:
        raise ValueError(str(e)) from None
    print(res["markdown"])
    return 0


def build_probe(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run folder written by `ultrahit train` (its shared encoder is probed)")
    p.add_argument("--data", required=True, help="dataset with label.expert_state (from `ultrahit generate`)")
    p.add_argument("--probe", default="ridge", choices=["ridge", "mlp"],
                   help="linear read-out (ridge) or a small MLP (what the features hold)")
    p.add_argument("--out", default=None, help="output folder (default: RUN/probe)")


def run_probe(args: argparse.Namespace) -> int:
    from ..evaluation.probe import probe_run
    res = probe_run(Path(args.run), Path(args.data), Path(args.out) if args.out else None, args.probe)
    print(res["markdown"])
    return 0


def build_pretrain(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", action="append", default=None, metavar="DATASET",
                   help="dataset with label.expert_state (`ultrahit views`, `ultrahit generate`); repeat for more; "
                        "default: the ones OUT/pretrain.json records")
    # (no argparse choices: listing them would import the training module, and torch with it, at
    # parser build; get_pretrain_preset refuses an unknown name listing them)
    p.add_argument("--preset", default=None, help="cpu (this machine) or tiny (tests); default: the settings "
                                                  "OUT/pretrain.json records, else cpu")
    p.add_argument("--out", required=True, help="output folder, e.g. runs/enc (pretrained_model/, card, curves)")
    p.add_argument("--resume", action="store_true", help="continue a killed pre-training from its checkpoint")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help=f"{_SET_HELP}; a field of PretrainConfig: epochs=20, img_size=64, encoder=resnet_small, "
                        "state_weight=2, augment=false")


def run_pretrain_cli(args: argparse.Namespace) -> int:
    from ..core.paths import resolve_recorded
    from ..core.settings import from_saved, override, parse_overrides
    from ..models.io import CheckpointError
    from ..training.pretrain import RECORD, PretrainConfig, get_pretrain_preset, pretrain
    out = Path(args.out)
    prev = json.loads((out / RECORD).read_text()) if (out / RECORD).is_file() else None
    # An existing folder continues with the settings and datasets it records, as `train` does.
    if args.preset is not None or not prev:
        base = get_pretrain_preset(args.preset or "cpu")
    else:
        base = from_saved(PretrainConfig, prev["config"], f"{out / RECORD} config")
    data = args.data or [resolve_recorded(r["path"]) for r in (prev or {}).get("datasets", [])]
    if not data:
        raise ValueError(f"--data is required: {out} holds no pre-training yet (no {RECORD} names its datasets)")
    cfg = override(base, parse_overrides(args.set), fixed=("name",))
    cmd = "ultrahit " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        pretrain([Path(d) for d in data], cfg, out, args.resume, command=cmd)
    except CheckpointError as e:
        raise ValueError(str(e)) from None
    return 0


def build_compose(p: argparse.ArgumentParser) -> None:
    p.add_argument("--heads", required=True, help="run folder trained with `ultrahit train --preset state`")
    p.add_argument("--perception", required=True, help="`ultrahit pretrain` folder whose head estimates the state")
    p.add_argument("--out", required=True, help="new run folder (refused if it exists and is not empty)")


def run_compose(args: argparse.Namespace) -> int:
    from ..training.compose import compose_run
    cmd = " ".join(["ultrahit compose", *(f"--{k} {shlex.quote(str(getattr(args, k)))}"
                                          for k in ("heads", "perception", "out"))])
    out = compose_run(Path(args.heads), Path(args.perception), Path(args.out), command=cmd)
    print(f"wrote {out}: run it with `ultrahit scan --policy ultrahit --run {out}` "
          f"or `scripts/val_closed_loop.py {out}`")
    return 0


def build_dagger(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="behaviour-cloned run folder to start from (`ultrahit train --out`)")
    p.add_argument("--out", default=None, help="DAgger folder (default: RUN-dagger); continued when it exists")
    p.add_argument("--rounds", type=int, default=None, help="DAgger rounds (default: the preset's)")
    # (no argparse choices: listing them would import the DAgger module, and torch with it, at
    # parser build; get_dagger_preset refuses an unknown name listing the three)
    p.add_argument("--preset", default="cpu", help="cpu (this machine, the default), paper (GPU-sized), tiny (tests)")
    p.add_argument("--data", default=None, help="the run's expert dataset (default: the one named in its run.json)")
    p.add_argument("--train-subjects", type=int, default=None, help="train subjects rolled out per round")
    p.add_argument("--val-subjects", type=int, default=None, help="val subjects of the closed-loop check per round")
    p.add_argument("--beta0", type=float, default=None, help="mixture schedule beta_k = beta0**k (default 0.5)")
    p.add_argument("--workers", type=int, default=None, help="rollout / evaluation processes")
    p.add_argument("--loop-escape-steps", type=int, default=None, metavar="N",
                   help="the policy's motion-loop escape in rollouts and the val check: decisions a dithering "
                        "axis is overruled (default: the policy's, 6; 0: off, as runs made before it existed)")
    p.add_argument("--stop-threshold-s2", type=float, default=None, metavar="P",
                   help="the policy's stage-2 Stop Model threshold in rollouts and the val check (default: the "
                        "policy's, 0.3; 0: stage 1's 0.5, as runs made before it existed)")
    p.add_argument("--stages", default=None, metavar="S[,S]",
                   help="stages whose gate and corrector are fine-tuned each round, e.g. 2 (default: 1,2); "
                        "the others are carried over unchanged; none: no head is fine-tuned (a composed run's "
                        "perception rounds only, with --set perception_epochs=N)")
    p.add_argument("--no-stop-refit", action="store_true",
                   help="keep the Stop Model as it is (default: refit its final layer on the aggregate each round)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help=f"{_SET_HELP}; a field of the DAgger configuration (DaggerConfig): epochs=2, "
                        "history_dropout=0.1, force_band_n=[2.5,6.0]; the flags above are names for some of them")
    add_cluster(p)


def run_dagger_cli(args: argparse.Namespace) -> int:
    from ..closed_loop.dagger.loop import get_dagger_preset, run_dagger
    from ..core.settings import override, parse_overrides
    changes: dict[str, object] = {k: getattr(args, k) for k in ("rounds", "train_subjects", "val_subjects", "beta0",
                                                               "workers") if getattr(args, k) is not None}
    if args.loop_escape_steps is not None:
        if args.loop_escape_steps < 0:
            raise ValueError("--loop-escape-steps must be 0 (off) or a number of decisions, "
                             f"got {args.loop_escape_steps}")
        changes["loop_escape_steps"] = args.loop_escape_steps or None
    if args.stop_threshold_s2 is not None:
        if not 0.0 <= args.stop_threshold_s2 <= 1.0:
            raise ValueError("--stop-threshold-s2 must be 0 (stage 1's) or a probability in (0, 1], "
                             f"got {args.stop_threshold_s2}")
        changes["stop_threshold_s2"] = args.stop_threshold_s2 or None
    if args.stages is not None:
        try:
            changes["stages"] = [] if args.stages.strip().lower() == "none" else [
                int(x) for x in args.stages.split(",")]
        except ValueError:
            raise ValueError(f"--stages must be 1, 2, 1,2 or none; got {args.stages!r}") from None
    if args.no_stop_refit:
        changes["refit_stop"] = False
    changes.update(parse_overrides(args.set))
    cfg = override(get_dagger_preset(args.preset), changes, fixed=("name",))
    run = Path(args.run)
    out = Path(args.out) if args.out else run.with_name(run.name + "-dagger")
    cmd = "ultrahit " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    with cluster_executor(args, cfg.workers) as ex:
        state = run_dagger(run, out, cfg, args.data, command=cmd, executor=ex)
    from ..closed_loop.dagger.report import round_table
    print(round_table(state))
    print(f"\nlearning curve: {out / 'learning_curve.png'}")
    return 0


def build_stop_refit(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", default=None, help="run folder whose policy is rolled out (default: the shipped model)")
    p.add_argument("--out", required=True, help="the new run folder (must not exist; its traces go to OUT.traces/, "
                                                "kept so that a killed refit continues)")
    p.add_argument("--train-subjects", type=int, default=None, help="train subjects rolled out (default: all)")
    # (the defaults are StopRefitConfig's: a flag left out leaves its field as the config has it)
    p.add_argument("--scans-per-subject", type=int, default=None, help="rollouts per train subject (default 2)")
    p.add_argument("--val-subjects", type=int, default=None,
                   help="val subjects of the replay report and the closed-loop check (default 8: the DAgger check's)")
    p.add_argument("--consecutive", default=None,
                   help="decisions in a row the stop rule may require, comma-separated (default 1,2,3)")
    p.add_argument("--workers", type=int, default=None, help="rollout processes (default 2)")
    p.add_argument("--fine-tune-epochs", type=int, default=None, metavar="N",
                   help="0 (default): refit the Stop Model's stage-2 logits on its frozen features; N: also train "
                        "a stage-2 Stop Model of its own (stop_s2/) on the traces' frames for N epochs")
    p.add_argument("--fine-tune-img-size", type=int, default=None, metavar="PX",
                   help="input side of that stage-2 Stop Model (default: the Stop Model's own, 48 in the cpu preset)")
    p.add_argument("--fine-tune-lr", type=float, default=None, metavar="LR",
                   help="its learning rate (Adam, cosine schedule; default 3e-4)")
    p.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop val check of the new run")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help=f"{_SET_HELP}; a field of the refit's configuration (StopRefitConfig): weight_decay=1e-2, "
                        "epochs=200, seed=1; the flags above are names for some of them")
    add_cluster(p)


def run_stop_refit_cli(args: argparse.Namespace) -> int:
    from ..closed_loop.stop_refit import StopRefitConfig, run_stop_refit
    from ..core.settings import override, parse_overrides
    changes: dict[str, object] = {k: getattr(args, k) for k in (
        "train_subjects", "scans_per_subject", "val_subjects", "workers", "fine_tune_epochs", "fine_tune_img_size",
        "fine_tune_lr") if getattr(args, k) is not None}
    if args.consecutive is not None:
        try:
            changes["consecutive"] = [int(k) for k in args.consecutive.split(",") if k.strip()]
        except ValueError:
            raise ValueError("--consecutive must be integers separated by commas, like 1,2,3; "
                             f"got {args.consecutive!r}") from None
    if args.no_closed_loop:
        changes["closed_loop"] = False
    changes.update(parse_overrides(args.set))
    cfg = override(StopRefitConfig(), changes)
    with cluster_executor(args, cfg.workers) as ex:
        state = run_stop_refit(args.run, args.out, cfg, executor=ex)
    rt = state["runtime"]
    print(f"\n{args.out}: runtime stop_threshold_s2 = {rt['stop_threshold_s2']}, "
          f"stop_consecutive_s2 = {rt['stop_consecutive_s2']}")
    if "closed_loop_val" in state:
        cl = state["closed_loop_val"]
        print(f"closed-loop val check: Final-ICA {cl['final_ica']}/{cl['n']}, Pass-ICA {cl['pass_ica']}/{cl['n']}")
    return 0
