"""Copy a trained run folder into the shipped-model layout (``models/ultrahit-cpu/``).

Only what the runtime policies read travels: each chosen model's ``pretrained_model/`` (config,
weights, train config), plus the run's ``run.json``, model card and curves. Weights can be
stored as fp16 (``--fp16``) to meet the 50 MB budget; they are cast back to the model's fp32
parameters when loaded (``load_state_dict`` copies with a cast), so only the rounding differs.
Training state (optimiser moments) is never shipped.

    python scripts/ship_model.py runs/cpu --out models/ultrahit-cpu --lengths 5 --fp16
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from safetensors.torch import load_file, save_file

KEEP_FILES = ("run.json", "README.md", "curves.png", "stop_refit.json", "stop_refit.png", "STOP_REFIT.md")


def ship(run: Path, out: Path, lengths: list[int], fp16: bool, e2e: bool = True,
         held_back: str | None = None) -> int:
    """Write the shipped layout to ``out`` (must not exist); returns its size in bytes."""
    if not (run / "run.json").is_file():
        raise SystemExit(f"ship_model: {run} is not a run folder (no run.json); train one with `ultrahit train`")
    if out.exists():
        raise SystemExit(f"ship_model: {out} already exists; remove it first (the old model stays in git history)")
    names = ["stop"] + (["stop_s2"] if (run / "stop_s2" / "pretrained_model").is_dir() else []) + (["e2e"] if e2e else [])
    names += [f"{task}_s{s}_T{T}" for T in lengths for s in (1, 2) for task in ("gate", "corrector")]
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    for name in names:
        src = run / name / "pretrained_model"
        if not (src / "config.json").is_file():
            raise SystemExit(f"ship_model: {src} is missing (was T={lengths} trained?)")
        dst = tmp / name / "pretrained_model"
        dst.mkdir(parents=True)
        shutil.copy2(src / "config.json", dst / "config.json")
        shutil.copy2(src / "train_config.json", dst / "train_config.json")
        state = load_file(str(src / "model.safetensors"))
        if fp16:
            state = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
        save_file(state, str(dst / "model.safetensors"), metadata={"shipped_dtype": "fp16" if fp16 else "fp32"})
    for f in KEEP_FILES:
        if (run / f).is_file():
            shutil.copy2(run / f, tmp / f)
    if (run / "offline").is_dir():
        shutil.copytree(run / "offline", tmp / "offline", ignore=shutil.ignore_patterns("*.json"))
    meta = {"source_run": str(run), "models": names, "fp16": fp16, "console_default": held_back is None}
    if held_back:
        meta["console_default_reason"] = held_back
    (tmp / "SHIPPED.json").write_text(json.dumps(meta, indent=2) + "\n")
    tmp.rename(out)
    return sum(p.stat().st_size for p in out.rglob("*") if p.is_file())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="trained run folder (`ultrahit train --out`)")
    ap.add_argument("--out", type=Path, default=Path("models/ultrahit-cpu"))
    ap.add_argument("--lengths", default="5", help="window lengths T of gate/corrector to ship, comma-separated")
    ap.add_argument("--fp16", action="store_true", help="store weights as fp16 (half the size)")
    ap.add_argument("--no-e2e", action="store_true", help="leave out the E2E baseline")
    ap.add_argument("--not-console-default", metavar="REASON", default=None,
                    help="ship it selectable, but keep the console's default policy (the expert), "
                         "saying why (e.g. its closed-loop Final-ICA)")
    a = ap.parse_args(argv)
    try:
        lengths = [int(t) for t in a.lengths.split(",") if t]
    except ValueError:
        raise SystemExit(f"ship_model: --lengths must be integers separated by commas, got {a.lengths!r}") from None
    size = ship(a.run, a.out, lengths, a.fp16, e2e=not a.no_e2e, held_back=a.not_console_default)
    print(f"{a.out}: {size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
