"""The learning curve: closed-loop val success of the learned hierarchy against the number of
training anatomies it was trained on (and the frames they hold).

For each number N of training anatomies (``--subjects 48,140,300``; ``all`` for every one), the
UltraHiT heads are trained by the decision-ceiling recipe on the frames of N of the dataset's
training anatomies only (``ultrahit train --preset state --set train_subjects=N``: a seeded,
nested draw, so the anatomies of a smaller N are among those of a larger one) and scanned
closed loop on the val check (the first ``--val-subjects`` val subjects, every start x motion
condition, one scan each: the DAgger round check's scans):

* ``exact state``: the heads on the simulator's exact state (``ultrahit-state``, privileged):
  what the decision layer learns from N anatomies;
* ``perception`` (with ``--perception DIR``): the same heads fed the state a fixed pre-trained
  perception estimates from the image (``ultrahit compose``; the ``ultrahit`` image policy).

Everything is resumable: a killed training continues (``--resume``), finished scans are kept.
Writes ``OUT/curve.json``, ``OUT/curve.png`` (Final-ICA with 95 % Wilson intervals against N, a
log axis) and ``OUT/README.md``.

    python scripts/learning_curve.py --data runs/scale --out runs/lcurve --subjects 48,140,all \\
        [--perception models/ultrahit-cpu/perception/pretrained_model] [--val-subjects 16] [--workers 1]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ultrahit.core.atomic import atomic_write_json  # noqa: E402

#: Training options of every point: the decision-ceiling recipe at the runtime's window with the
#: shipped heads' 8 epochs; one thread, since the curve runs beside other jobs (two threads
#: spin-wait for each other on a shared 2-core machine).
TRAIN = ["--preset", "state", "--lengths", "5", "--set", "heads.epochs=8", "--set", "threads=1"]


def _parse_subjects(text: str) -> list[int | None]:
    out: list[int | None] = []
    for part in text.split(","):
        part = part.strip()
        if part == "all":
            out.append(None)
        elif part.isdigit() and int(part) > 0:
            out.append(int(part))
        else:
            raise ValueError(f"--subjects: {part!r} is neither a positive number of anatomies nor 'all'")
    if not out:
        raise ValueError("--subjects is empty: give e.g. 48,140,all")
    return out


def _train_frames(data: Path, n: int | None) -> tuple[int, int]:
    """(training anatomies, training frames) that ``train_subjects=n`` trains on."""
    from ultrahit.training import FrameTable
    table = FrameTable.load(data, 8, inputs="expert_state")  # the state only: no image decoded
    if n is not None:
        table.keep_train_subjects(n)
    train = table.split == "train"
    return len(set(table.subject[train].tolist())), int(train.sum())


def _train(data: Path, run: Path, n: int | None, extra: list[str], log) -> None:
    from ultrahit.cli.main import main as cli
    done = all((run / f / "pretrained_model" / "model.safetensors").is_file()
               for f in ("stop", "gate_s1_T5", "gate_s2_T5", "corrector_s1_T5", "corrector_s2_T5"))
    if done:
        return
    sub = [] if n is None else ["--set", f"train_subjects={n}"]
    for model in ("stop", "gate", "corrector"):
        args = ["train", "--data", str(data), "--out", str(run), "--model", model, *TRAIN, *sub, *extra]
        if (run / "run.json").is_file():
            args.append("--resume")
        log(f"  train {model}: ultrahit {' '.join(args[1:])}")
        if cli(args) != 0:
            raise SystemExit(f"training {model} of {run} failed")


def _compose(heads: Path, perception: Path, out: Path, log) -> None:
    from ultrahit.cli.main import main as cli
    if (out / "perception" / "pretrained_model" / "config.json").is_file():
        return
    log(f"  compose {heads} + {perception}")
    if cli(["compose", "--heads", str(heads), "--perception", str(perception), "--out", str(out)]) != 0:
        raise SystemExit(f"composing {out} failed")


def _val(run: Path, policy: str, n_subjects: int, workers: int, cache: Path) -> dict[str, Any]:
    if cache.is_file():
        return json.loads(cache.read_text())
    from ultrahit.anatomy import Population
    from ultrahit.closed_loop.dagger.evaluate import val_scans
    pop = Population()
    subjects = [pop.subject(s) for s in pop.split("val")[:n_subjects]]
    t0 = time.time()
    res = val_scans(run, subjects, {}, workers=workers, progress=False, policy=policy)
    out = {"policy": policy, "run": str(run), "n": len(res), "final": sum(r.final_ica for r in res),
           "pass": sum(r.pass_ica for r in res), "wall_s": round(time.time() - t0, 1),
           "scans": [r.to_dict() for r in res]}
    atomic_write_json(cache, out)
    return out


def _plot(points: list[dict[str, Any]], path: Path) -> Path | None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    from ultrahit.evaluation.stats import wilson_interval
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for key, label, colour in (("exact", "heads on the exact state (privileged)", "tab:green"),
                               ("perception", "heads on the perception's estimates (image policy)", "tab:blue")):
        pts = [p for p in points if key in p]
        if not pts:
            continue
        x = [p["anatomies"] for p in pts]
        ci = [wilson_interval(p[key]["final"], p[key]["n"]) for p in pts]
        y = [100 * c.rate for c in ci]
        lo = [100 * (c.rate - c.lo) for c in ci]
        hi = [100 * (c.hi - c.rate) for c in ci]
        ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, color=colour, label=label)
    ax.axhline(80, color="grey", lw=0.8, ls="--", label="paper: UltraHiT 80 %")
    ax.set_xscale("log")
    ax.set_xlabel("training anatomies (log scale)")
    ax.set_ylabel("val Final-ICA (%)")
    ax.set_ylim(0, 100)
    ax.set_title("Closed-loop val success against training anatomies")
    ax.legend(fontsize=7, loc="lower left")
    for p in points:  # each point's training frames, under its lowest marker (clear of the legend)
        low = min(100 * p[k]["final"] / max(p[k]["n"], 1) for k in ("exact", "perception") if k in p)
        ax.annotate(f"{p['frames'] / 1000:.0f}k frames", (p["anatomies"], max(low - 14, 2)), fontsize=6,
                    ha="center")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _readme(points: list[dict[str, Any]], args: argparse.Namespace, out: Path) -> None:
    def cell(p: dict[str, Any], key: str) -> str:
        r = p.get(key)
        return "-" if r is None else f"{r['final']}/{r['n']} = {100 * r['final'] / max(r['n'], 1):.0f} %"

    L = ["# Learning curve", "", f"Data: `{args.data}`; val check: the first {args.val_subjects} val subjects, "
         "every start x motion condition, one scan each.", "",
         "| training anatomies | training frames | exact state (Final-ICA) | perception (Final-ICA) |",
         "|---|---|---|---|"]
    L += [f"| {p['anatomies']} | {p['frames']:,} | {cell(p, 'exact')} | {cell(p, 'perception')} |" for p in points]
    command = "python scripts/learning_curve.py " + " ".join(sys.argv[1:])
    L += ["", "![curve](curve.png)", "", f"Command: `{command}`", ""]
    (out / "README.md").write_text("\n".join(L))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="expert demonstrations with label.expert_state")
    ap.add_argument("--out", type=Path, required=True, help="folder of the runs, scans and the curve")
    ap.add_argument("--subjects", default="48,140,all", help="numbers of training anatomies, comma-separated "
                                                             "(all: every one; default 48,140,all)")
    ap.add_argument("--perception", type=Path, default=None,
                    help="a pre-trained perception (`ultrahit pretrain` folder or its pretrained_model) to compose "
                         "each point's heads with")
    ap.add_argument("--val-subjects", type=int, default=16, help="val subjects of the check (default 16: 64 scans)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="another training preset field for every point (e.g. heads.epochs=8)")
    args = ap.parse_args()
    try:
        counts = _parse_subjects(args.subjects)
    except ValueError as e:
        ap.error(str(e))
    if not (args.data / "meta" / "info.json").is_file():
        ap.error(f"--data {args.data} is not a dataset folder (no meta/info.json)")
    if args.perception is not None and not args.perception.exists():
        ap.error(f"--perception {args.perception} does not exist")
    from ultrahit.anatomy import Population
    n_val = len(Population().split("val"))
    if not 1 <= args.val_subjects <= n_val:
        ap.error(f"--val-subjects must be in 1..{n_val} (the default population's val split), got {args.val_subjects}")
    extra = [x for s in args.set for x in ("--set", s)]
    args.out.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)  # noqa: E731
    points: list[dict[str, Any]] = []
    for n in counts:
        name = "all" if n is None else f"n{n:04d}"
        anatomies, frames = _train_frames(args.data, n)
        log(f"learning curve: {anatomies} training anatomies, {frames:,} frames -> {args.out / name}")
        state_run = args.out / name / "state"
        _train(args.data, state_run, n, extra, log)
        point: dict[str, Any] = {"anatomies": anatomies, "frames": frames, "run": str(state_run)}
        point["exact"] = {k: v for k, v in _val(state_run, "ultrahit-state", args.val_subjects, args.workers,
                                                args.out / name / "val-exact.json").items() if k != "scans"}
        log(f"  exact state: {point['exact']['final']}/{point['exact']['n']}")
        if args.perception is not None:
            composed = args.out / name / "composed"
            _compose(state_run, args.perception, composed, log)
            point["perception"] = {k: v for k, v in _val(composed, "ultrahit", args.val_subjects, args.workers,
                                                         args.out / name / "val-perception.json").items()
                                   if k != "scans"}
            log(f"  perception: {point['perception']['final']}/{point['perception']['n']}")
        points.append(point)
        points.sort(key=lambda p: p["anatomies"])
        atomic_write_json(args.out / "curve.json", {"data": str(args.data), "val_subjects": args.val_subjects,
                                                     "perception": None if args.perception is None
                                                     else str(args.perception), "points": points})
        _plot(points, args.out / "curve.png")
        _readme(points, args, args.out)
    log(f"learning curve: {args.out / 'curve.json'}, {args.out / 'curve.png'}, {args.out / 'README.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
