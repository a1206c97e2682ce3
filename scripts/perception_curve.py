"""The perception's learning curve: closed-loop val success of the image policy against the
number of training anatomies its perception was pre-trained on.

The decision layer learns from few anatomies (``scripts/learning_curve.py``: the heads on the
exact state are near their ceiling at 48); what limits the image policy is the perception's
estimate of that state. For each number N of training anatomies (``--subjects 48,140,500,all``)
a perception is pre-trained from fresh weights on the frames of N anatomies of the view
dataset and the demonstrations (``ultrahit pretrain --set train_subjects=N``: a seeded draw over
the datasets' union, nested, so the anatomies of a smaller N are among those of a larger one),
with the same number of optimisation steps for every N (``--steps``; more epochs over fewer
frames), then composed with one fixed set of heads (``--heads``: a ``--preset state`` run, e.g.
the shipped model's heads) and scanned closed loop on the val check (the first
``--val-subjects`` val subjects, every start x motion condition, one scan each).

Each point records the perception's val mean R² of the state features (overall and per ICA
variant) beside Final-ICA. Everything resumes: a killed pre-training continues from its last
epoch, finished scans are kept. Writes ``OUT/curve.json``, ``OUT/curve.png`` and ``OUT/README.md``.

    python scripts/perception_curve.py --data runs/views --data runs/scale --heads runs/ship-exact \\
        --out runs/pcurve --subjects 48,140,500,all [--steps 14000] [--threads 2]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from learning_curve import _compose, _parse_subjects, _val  # noqa: E402

from ultrahit.core.atomic import atomic_write_json  # noqa: E402

BATCH = 128  #: the pre-training batch of every point (the shipped perception's)
MAX_EPOCHS = 400  #: a bound on the epochs of the smallest points


def train_counts(data: list[Path], n: int | None, seed: int = 0) -> tuple[int, int]:
    """(training anatomies, training frames) that ``pretrain --set train_subjects=n`` trains on,
    from the episode tables alone (no frame decoded)."""
    from ultrahit.data.reader import DatasetReader
    from ultrahit.training.data import pick_train_subjects
    rows = [r for root in data for r in DatasetReader(root).all_episode_rows if r["split"] == "train"]
    kept = set(r["subject_id"] for r in rows) if n is None else set(
        pick_train_subjects([r["subject_id"] for r in rows], n, seed))
    return len(kept), sum(r["dataset_to_index"] - r["dataset_from_index"] for r in rows if r["subject_id"] in kept)


def epochs_for(steps: int, frames: int) -> int:
    """Epochs over ``frames`` training frames that give about ``steps`` batches (at least one)."""
    return max(1, min(MAX_EPOCHS, math.ceil(steps * BATCH / max(frames, 1))))


def _pretrain(data: list[Path], out: Path, n: int | None, epochs: int, args: argparse.Namespace,
              log) -> dict[str, Any]:
    from ultrahit.cli.main import main as cli
    record = out / "pretrain.json"
    if record.is_file() and "val" in json.loads(record.read_text()):
        return json.loads(record.read_text())
    args = ["pretrain", *[x for d in data for x in ("--data", str(d))], "--out", str(out),
            "--preset", args.preset, "--set", f"epochs={epochs}", "--set", f"batch_size={BATCH}",
            "--set", f"threads={args.threads}", *[x for v in args.set for x in ("--set", v)]]
    if n is not None:
        args += ["--set", f"train_subjects={n}"]
    if record.is_file():
        args.append("--resume")
    log(f"  pretrain: ultrahit {' '.join(args[1:])}")
    if cli(args) != 0:
        raise SystemExit(f"pre-training {out} failed")
    return json.loads(record.read_text())


def _plot(points: list[dict[str, Any]], path: Path) -> Path | None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    from ultrahit.evaluation.stats import wilson_interval
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.2), dpi=120)
    x = [p["anatomies"] for p in points]
    ci = [wilson_interval(p["closed_loop"]["final"], p["closed_loop"]["n"]) for p in points]
    a1.errorbar(x, [100 * c.rate for c in ci], yerr=[[100 * (c.rate - c.lo) for c in ci],
                                                     [100 * (c.hi - c.rate) for c in ci]],
                marker="o", capsize=3, color="tab:blue", label="image policy (fixed heads)")
    a1.axhline(80, color="grey", lw=0.8, ls="--", label="paper: UltraHiT 80 %")
    a1.set_ylim(0, 100)
    a1.set_ylabel("val Final-ICA (%)")
    a1.set_title("Closed loop")
    for p in points:
        a1.annotate(f"{p['frames'] / 1000:.0f}k frames", (p["anatomies"], 4), fontsize=6, ha="center")
    variants = sorted({k for p in points for k in p["r2_by_variant"]})
    a2.plot(x, [p["r2"] for p in points], marker="o", color="black", label="all val frames")
    for v in variants:
        a2.plot(x, [p["r2_by_variant"].get(v, math.nan) for p in points], marker=".", lw=0.8, label=v)
    a2.set_ylabel("val mean R² of the state features")
    a2.set_title("Perception")
    for ax in (a1, a2):
        ax.set_xscale("log")
        ax.set_xlabel("training anatomies of the perception (log scale)")
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("The perception's learning curve", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _readme(points: list[dict[str, Any]], args: argparse.Namespace, out: Path) -> None:
    L = ["# The perception's learning curve", "",
         f"Data: {', '.join(f'`{d}`' for d in args.data)}; heads: `{args.heads}`; {args.steps:,} pre-training steps "
         f"(batch {BATCH}) per point; val check: the first {args.val_subjects} val subjects, every start x motion "
         "condition, one scan each.", "",
         "| training anatomies | training frames | epochs | val R² (state) | closed-loop Final-ICA |",
         "|---|---|---|---|---|"]
    for p in points:
        c = p["closed_loop"]
        L.append(f"| {p['anatomies']} | {p['frames']:,} | {p['epochs']} | {p['r2']:.3f} | {c['final']}/{c['n']} = "
                 f"{100 * c['final'] / max(c['n'], 1):.0f} % |")
    L += ["", "![curve](curve.png)", "", "Command: `python scripts/perception_curve.py " + " ".join(sys.argv[1:]) + "`",
          ""]
    (out / "README.md").write_text("\n".join(L))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, action="append", required=True,
                    help="a dataset with label.expert_state (the view dataset, the demonstrations); repeat it")
    ap.add_argument("--heads", type=Path, required=True, help="heads trained on the exact state (--preset state)")
    ap.add_argument("--out", type=Path, required=True, help="folder of the points and the curve")
    ap.add_argument("--subjects", default="48,140,500,all", help="numbers of training anatomies, comma-separated")
    ap.add_argument("--steps", type=int, default=14_000, help="pre-training batches per point (default 14000)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the pre-training (1 beside other jobs)")
    ap.add_argument("--val-subjects", type=int, default=16, help="val subjects of the check (default 16: 64 scans)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--preset", default="cpu", help="the pre-training preset (default cpu: 48 px)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="another pre-training field for every point (e.g. img_size=64)")
    args = ap.parse_args()
    try:
        counts = _parse_subjects(args.subjects)
    except ValueError as e:
        ap.error(str(e))
    for d in args.data:
        if not (d / "meta" / "info.json").is_file():
            ap.error(f"--data {d} is not a dataset folder (no meta/info.json)")
    if not (args.heads / "run.json").is_file():
        ap.error(f"--heads {args.heads} is not a run folder (no run.json); give a `ultrahit train --preset state` run")
    if args.steps < 1 or args.threads < 1:
        ap.error("--steps and --threads must be positive")
    from ultrahit.anatomy import Population
    n_val = len(Population().split("val"))
    if not 1 <= args.val_subjects <= n_val:
        ap.error(f"--val-subjects must be in 1..{n_val} (the default population's val split), got {args.val_subjects}")
    args.out.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)  # noqa: E731
    points: list[dict[str, Any]] = []
    for n in counts:
        name = "all" if n is None else f"n{n:04d}"
        anatomies, frames = train_counts(args.data, n)
        epochs = epochs_for(args.steps, frames)
        log(f"perception curve: {anatomies} training anatomies, {frames:,} frames, {epochs} epoch(s) -> "
            f"{args.out / name}")
        rec = _pretrain(args.data, args.out / name / "perception", n, epochs, args, log)
        composed = args.out / name / "composed"
        _compose(args.heads, args.out / name / "perception", composed, log)
        val = _val(composed, "ultrahit", args.val_subjects, args.workers, args.out / name / "val.json")
        r2v = {k.split(".", 1)[1]: v for k, v in rec["val"].items() if k.startswith("state_r2.") and v is not None}
        points.append({"anatomies": anatomies, "frames": frames, "epochs": epochs, "r2": rec["val"]["state_r2"],
                       "r2_by_variant": r2v, "closed_loop": {k: v for k, v in val.items() if k != "scans"}})
        log(f"  val R² {rec['val']['state_r2']:.3f}; closed loop {val['final']}/{val['n']}")
        points.sort(key=lambda p: p["anatomies"])
        atomic_write_json(args.out / "curve.json", {"data": [str(d) for d in args.data], "heads": str(args.heads),
                                                     "steps": args.steps, "points": points})
        _plot(points, args.out / "curve.png")
        _readme(points, args, args.out)
    log(f"perception curve: {args.out / 'curve.json'}, {args.out / 'curve.png'}, {args.out / 'README.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
