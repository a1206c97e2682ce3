"""Argument builders and runners of ``ultrahit train`` and ``ultrahit evaluate-offline``
(registered in :mod:`ultrahit.cli`)."""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from .presets import PRESETS


def build_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder (from `ultrahit generate`)")
    p.add_argument("--preset", default="cpu", choices=list(PRESETS), help="recipe: paper (GPU), cpu, tiny (tests)")
    p.add_argument("--out", required=True, help="run folder, e.g. runs/NAME")
    p.add_argument("--model", default="all", choices=["all", "stop", "gate", "corrector", "e2e"],
                   help="train one model family (gate / corrector need the run's Stop Model under the cpu preset)")
    p.add_argument("--resume", action="store_true", help="continue a killed run from its last checkpoints")
    p.add_argument("--device", default=None, help="override the preset's device (auto, cpu, cuda)")
    p.add_argument("--lengths", default=None,
                   help="window lengths T to train, comma-separated (default: the preset's, 1,3,5,7 for the ablation)")
    p.add_argument("--epochs-scale", type=float, default=1.0, help="multiply every epoch count (>= 1 epoch)")


def run_train(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from ..models.io import CheckpointError
    from .presets import get_preset
    from .run import train_run
    preset = get_preset(args.preset)
    if args.device:
        preset = replace(preset, device=args.device)
    if args.lengths:
        try:
            lengths = tuple(int(t) for t in args.lengths.split(","))
        except ValueError:
            raise ValueError(f"--lengths must be comma-separated integers like 1,5; got {args.lengths!r}") from None
        preset = replace(preset, lengths=lengths)
    if args.epochs_scale != 1.0:
        sc = lambda n: max(1, round(n * args.epochs_scale))  # noqa: E731
        preset = replace(preset, policy_epochs=sc(preset.policy_epochs), cnn_epochs=sc(preset.cnn_epochs),
                         e2e_epochs=sc(preset.e2e_epochs))
    cmd = "ultrahit " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[0].endswith(("ultrahit", "__main__.py")) \
        else None
    try:
        train_run(Path(args.data), preset, Path(args.out), args.model, args.resume, command=cmd)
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
