"""Copy a trained run folder into the shipped-model layout (``models/ultrahit-cpu/``).

Only what the runtime policies read travels: each chosen model's ``pretrained_model/`` (config,
weights, train config), plus the run's ``run.json``, model card and curves. Weights can be
stored as fp16 (``--fp16``) to meet the 50 MB budget; they are cast back to the model's fp32
parameters when loaded (``load_state_dict`` copies with a cast), so only the rounding differs.
Training state (optimiser moments) is never shipped. The folder is committed, so ``SHIPPED.json``
names the source run, and the copied JSON files their datasets and base runs, by paths relative
to the repository, never absolute ones of the machine it was shipped on.

    python scripts/ship_model.py runs/cpu --out models/ultrahit-cpu --lengths 5 --fp16

``--add`` puts the gates and correctors of ``--lengths`` from ``run`` into an existing shipped
folder instead (e.g. the ``T = 1`` heads that ``ultrahit-single`` needs, trained on the shipped
Stop Model's frozen encoder); the models already there are never touched or replaced. With
``--int8`` the added heads' large weight matrices are stored as int8 with one fp32 scale per
row (a quarter of fp32; ``ultrahit.models.io`` dequantizes them on load).

``--replace-e2e REASON`` swaps the shipped folder's E2E baseline for ``run``'s, once a better one
is measured (the reason, with its figures, goes into ``SHIPPED.json``; the old weights stay in
the git history). Nothing else in the folder changes; an E2E classifier on a frozen shared
encoder must have been trained on the folder's own Stop Model.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from ultrahit.core.atomic import atomic_write_json
from ultrahit.core.paths import recorded_path
from ultrahit.models.io import INT8_SCALE, quantize_int8

KEEP_FILES = ("run.json", "README.md", "curves.png", "stop_refit.json", "stop_refit.png", "STOP_REFIT.md")
#: Keys of a run's JSON files that name a folder. A shipped folder is committed, so its copies
#: record them relative to the repository (``ultrahit.core.paths``), as new runs do already.
PATH_KEYS = ("dataset", "base_run", "source_run")


def _copy_json(src: Path, dst: Path) -> None:
    """Copy a run's JSON file with its folder paths relative to the repository (runs made before
    recorded them absolute); a file with nothing to change is copied byte for byte."""
    data = json.loads(src.read_text())

    def portable(obj):
        if isinstance(obj, dict):
            return {k: recorded_path(v) if k in PATH_KEYS and isinstance(v, str) and Path(v).is_absolute()
                    else portable(v) for k, v in obj.items()}
        return [portable(v) for v in obj] if isinstance(obj, list) else obj

    new = portable(data)
    if new == data:
        shutil.copy2(src, dst)
    else:
        dst.write_text(json.dumps(new, indent=4) + "\n")


def _copy_model(src: Path, dst: Path, fp16: bool, int8: bool = False) -> None:
    dst.mkdir(parents=True)
    shutil.copy2(src / "config.json", dst / "config.json")
    _copy_json(src / "train_config.json", dst / "train_config.json")
    state = load_file(str(src / "model.safetensors"))
    if int8:
        state = quantize_int8(state)
    if fp16 or int8:  # int8: the tensors left unquantized are fp16
        state = {k: (v.half() if v.is_floating_point() and not k.endswith(INT8_SCALE) else v) for k, v in state.items()}
    dtype = "int8" if int8 else "fp16" if fp16 else "fp32"
    save_file(state, str(dst / "model.safetensors"), metadata={"shipped_dtype": dtype})


def _same_weights(a: Path, b: Path) -> bool:
    """The same weights, up to the fp16 rounding of a shipped copy."""
    if not (a.is_file() and b.is_file()):
        return False
    sa, sb = load_file(str(a)), load_file(str(b))
    return sa.keys() == sb.keys() and all(
        sa[k].shape == sb[k].shape and torch.equal(sa[k].half() if sa[k].is_floating_point() else sa[k],
                                                   sb[k].half() if sb[k].is_floating_point() else sb[k]) for k in sa)


def _on_shipped_encoder(src: Path, out: Path) -> bool:
    """Whether the model in ``src`` (a ``pretrained_model`` folder) reads ``out``'s own Stop Model encoder."""
    ref = json.loads((src / "config.json").read_text()).get("encoder_ref")
    return ref is not None and _same_weights(src / ref / "model.safetensors",
                                             out / "stop" / "pretrained_model" / "model.safetensors")


def add(run: Path, out: Path, lengths: list[int], fp16: bool, int8: bool = False) -> list[str]:
    """Add ``run``'s gates and correctors of ``lengths`` to the shipped folder ``out``; returns
    their names. Refuses a model ``out`` already has, and heads whose encoder is not ``out``'s
    own Stop Model (they would read other features than they were trained on)."""
    meta_path = out / "SHIPPED.json"
    if not meta_path.is_file():
        raise SystemExit(f"ship_model --add: {out} is not a shipped model folder (no SHIPPED.json)")
    names = [f"{task}_s{s}_T{T}" for T in lengths for s in (1, 2) for task in ("gate", "corrector")]
    for name in names:
        src = run / name / "pretrained_model"
        if not (src / "config.json").is_file():
            raise SystemExit(f"ship_model --add: {src} is missing (was T={lengths} trained?)")
        if (out / name).exists():
            raise SystemExit(f"ship_model --add: {out / name} already exists; the shipped models are never replaced")
        if not _on_shipped_encoder(src, out):
            ref = json.loads((src / "config.json").read_text()).get("encoder_ref")
            raise SystemExit(f"ship_model --add: {name} was not trained on {out}'s own Stop Model encoder "
                             f"(its encoder_ref {ref!r}); train it on a copy of {out / 'stop'}")
    for name in names:
        tmp = out / f"{name}.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        _copy_model(run / name / "pretrained_model", tmp / "pretrained_model", fp16, int8)
        tmp.rename(out / name)
    meta = json.loads(meta_path.read_text())
    meta["models"] = list(meta.get("models", [])) + names
    meta.setdefault("added", []).append({"source_run": recorded_path(run), "models": names,
                                         "dtype": "int8" if int8 else "fp16" if fp16 else "fp32"})
    atomic_write_json(meta_path, meta)
    return names


def replace_e2e(run: Path, out: Path, reason: str, fp16: bool = True) -> None:
    """Put ``run``'s E2E baseline in place of ``out``'s, recording why in ``SHIPPED.json``."""
    meta_path = out / "SHIPPED.json"
    if not meta_path.is_file():
        raise SystemExit(f"ship_model --replace-e2e: {out} is not a shipped model folder (no SHIPPED.json)")
    if not reason.strip():
        raise SystemExit("ship_model --replace-e2e: give the reason (the measured figures) it replaces the old one")
    src = run / "e2e" / "pretrained_model"
    if not (src / "config.json").is_file():
        raise SystemExit(f"ship_model --replace-e2e: {src} is missing (train it with `ultrahit train --model e2e`)")
    ref = json.loads((src / "config.json").read_text()).get("encoder_ref")
    if ref is not None and not _on_shipped_encoder(src, out):
        raise SystemExit(f"ship_model --replace-e2e: {run}'s E2E classifier was not trained on {out}'s own Stop "
                         f"Model encoder (its encoder_ref {ref!r}); train it on a copy of {out / 'stop'}")
    tmp, old = out / "e2e.partial", out / "e2e.old"
    shutil.rmtree(tmp, ignore_errors=True)
    _copy_model(src, tmp / "pretrained_model", fp16)
    if (out / "e2e").exists():
        shutil.rmtree(old, ignore_errors=True)
        (out / "e2e").rename(old)
    tmp.rename(out / "e2e")
    shutil.rmtree(old, ignore_errors=True)
    meta = json.loads(meta_path.read_text())
    if "e2e" not in meta.get("models", []):
        meta["models"] = list(meta.get("models", [])) + ["e2e"]
    meta.setdefault("replaced", []).append({"model": "e2e", "source_run": recorded_path(run), "reason": reason,
                                            "dtype": "fp16" if fp16 else "fp32"})
    atomic_write_json(meta_path, meta)


def ship(run: Path, out: Path, lengths: list[int], fp16: bool, e2e: bool = True,
         held_back: str | None = None) -> int:
    """Write the shipped layout to ``out`` (must not exist); returns its size in bytes."""
    if not (run / "run.json").is_file():
        raise SystemExit(f"ship_model: {run} is not a run folder (no run.json); train one with `ultrahit train`")
    if out.exists():
        raise SystemExit(f"ship_model: {out} already exists; remove it first (the old model stays in git history)")
    names = (["stop"] + (["stop_s2"] if (run / "stop_s2" / "pretrained_model").is_dir() else [])
             + (["e2e"] if e2e else []))
    names += [f"{task}_s{s}_T{T}" for T in lengths for s in (1, 2) for task in ("gate", "corrector")]
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    for name in names:
        src = run / name / "pretrained_model"
        if not (src / "config.json").is_file():
            raise SystemExit(f"ship_model: {src} is missing (was T={lengths} trained?)")
        dst = tmp / name / "pretrained_model"
        _copy_model(src, dst, fp16)
    for f in KEEP_FILES:
        if (run / f).is_file():
            (_copy_json if f.endswith(".json") else shutil.copy2)(run / f, tmp / f)
    if (run / "offline").is_dir():
        shutil.copytree(run / "offline", tmp / "offline", ignore=shutil.ignore_patterns("*.json"))
    meta = {"source_run": recorded_path(run), "models": names, "fp16": fp16, "console_default": held_back is None}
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
    ap.add_argument("--int8", action="store_true",
                    help="with --add: store the large weight matrices as int8 (one scale per row), the rest fp16")
    ap.add_argument("--add", action="store_true",
                    help="add the gates and correctors of --lengths to the existing shipped folder --out")
    ap.add_argument("--replace-e2e", metavar="REASON", default=None,
                    help="put the run's E2E baseline in place of the shipped one (fp16), saying why")
    a = ap.parse_args(argv)
    try:
        lengths = [int(t) for t in a.lengths.split(",") if t]
    except ValueError:
        raise SystemExit(f"ship_model: --lengths must be integers separated by commas, got {a.lengths!r}") from None
    if a.int8 and not a.add:
        raise SystemExit("ship_model: --int8 is for --add (the heads added to a shipped folder)")
    if a.replace_e2e is not None:
        replace_e2e(a.run, a.out, a.replace_e2e)
        print(f"{a.out}: e2e replaced by {a.run}'s")
        return 0
    if a.add:
        print(f"{a.out}: added {', '.join(add(a.run, a.out, lengths, a.fp16, a.int8))}")
        return 0
    size = ship(a.run, a.out, lengths, a.fp16, e2e=not a.no_e2e, held_back=a.not_console_default)
    print(f"{a.out}: {size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
