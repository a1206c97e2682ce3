"""Copy a trained run folder into the shipped-model layout (``models/ultrahit-cpu/``).

Only what the runtime policies read travels: each chosen model's ``pretrained_model/`` (config,
weights, train config), plus the run's ``run.json``, model card and curves. Weights can be
stored as fp16 (``--fp16``) to meet the 50 MB budget (``--max-mb``; a copy above it is refused);
they are cast back to the model's fp32 parameters when loaded (``load_state_dict`` copies with a
cast), so only the rounding differs. ``--int8-lengths 1`` stores the gates and correctors of
those window lengths as int8 instead: the large weight matrices with one fp32 scale per row (a
quarter of fp32), the rest fp16; ``ultrahit.models.io`` dequantizes them on load. Training state
(optimiser moments) is never shipped. The folder is committed, so ``SHIPPED.json`` names the
source run, and the copied JSON files their datasets and base runs, by paths relative to the
repository, never absolute ones of the machine it was shipped on. Before the copy takes its
place it is loaded as the runtime loads it (every window length, and the E2E baseline), so a
folder that does not load is never shipped.

    python scripts/ship_model.py runs/cpu --out models/ultrahit-cpu --lengths 5 --fp16

A composed run (``ultrahit compose``: heads trained on the expert's state plus
``perception/``, the image encoder that estimates that state) ships with its ``perception/``
(fp16 with ``--fp16``), and ``SHIPPED.json`` holds a ``composed`` entry (heads and perception
sources, the perception's fingerprint). Its eight heads are ~6.5 MB each at fp16, over the
budget together, so the ``T = 1`` heads (only the ``ultrahit-single`` ablation reads them) go
int8::

    python scripts/ship_model.py runs/comp48b --out models/ultrahit-comp --lengths 1,5 --fp16 \
        --int8-lengths 1 --e2e-from models/ultrahit-cpu

A composed run has no image E2E baseline (its Stop Model reads the state, it has no image
encoder to put a classifier on), so ``--e2e-from SHIPPED`` carries the one of an earlier shipped
folder, *with the image encoder it reads*: that folder's ``e2e/pretrained_model`` becomes
``e2e/pretrained_model`` here and the model its ``encoder_ref`` names (its own Stop Model)
becomes ``e2e/encoder/pretrained_model``, the reference rewritten to
``../encoder/pretrained_model``. Nesting the encoder inside ``e2e/`` keeps the baseline one
self-contained folder that the loader already reads as it is (``load_pretrained`` resolves
``encoder_ref`` relative to the model folder; ``load_run(kind="e2e")`` reads ``e2e/`` only), so
``e2e-single`` (console, ``ultrahit scan``, ``ultrahit table1``'s E2E row) runs it with no change
to the loader, and nothing that lists a run's models (``*/pretrained_model``) mistakes the
image Stop Model for a second stop of the hierarchy. ``SHIPPED.json``'s ``e2e_from`` names the
folder and the baseline's own provenance there. Without ``--e2e-from`` a composed run must say
``--no-e2e``.

``--add`` puts the gates and correctors of ``--lengths`` from ``run`` into an existing shipped
folder instead (e.g. the ``T = 1`` heads that ``ultrahit-single`` needs, trained on the shipped
Stop Model's frozen encoder); the models already there are never touched or replaced. With
``--int8`` the added heads are stored as int8, as ``--int8-lengths`` stores them.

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
#: record them relative to the repository (``ultrahit.core.paths``), as new runs do already
#: (``heads`` / ``perception``: a composed run's sources, ``run.json`` ``composed``).
PATH_KEYS = ("dataset", "base_run", "source_run", "heads", "perception")
PERCEPTION = "perception"  #: a composed run's state estimator (``ultrahit.policies.learned.perception``)
#: Where ``--e2e-from`` puts the image encoder the carried E2E baseline reads, inside ``e2e/``.
E2E_ENCODER = "encoder"
MAX_MB = 50.0  #: the shipped folder's size budget (it is committed)


def _portable_command(command: str) -> str:
    """A recorded command line with its absolute paths (``--out /abs/run``, ``--set init=/abs``)
    written relative to the repository, so that the committed copy names no machine's folder."""
    def word(w: str) -> str:
        key, eq, value = w.partition("=") if "=" in w else ("", "", w)
        return key + eq + recorded_path(value) if value.startswith("/") else w
    return " ".join(word(w) for w in command.split(" "))


def _copy_json(src: Path, dst: Path) -> None:
    """Copy a run's JSON file with its folder paths relative to the repository (runs made before
    recorded them absolute); a file with nothing to change is copied byte for byte."""
    data = json.loads(src.read_text())

    def portable(obj):
        if isinstance(obj, dict):
            return {k: recorded_path(v) if k in PATH_KEYS and isinstance(v, str) and Path(v).is_absolute()
                    else _portable_command(v) if k == "command" and isinstance(v, str)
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
    if (src / "train_config.json").is_file():  # a pre-training's encoder may come without one
        _copy_json(src / "train_config.json", dst / "train_config.json")
    state = load_file(str(src / "model.safetensors"))
    if int8:
        state = quantize_int8(state)
    if fp16 or int8:  # int8: the tensors left unquantized are fp16
        state = {k: (v.half() if v.is_floating_point() and not k.endswith(INT8_SCALE) else v) for k, v in state.items()}
    save_file(state, str(dst / "model.safetensors"), metadata={"shipped_dtype": _stored_dtype(state)})


def _stored_dtype(state: dict[str, torch.Tensor]) -> str:
    """What the weights are stored as (a copy of an already shipped model keeps its fp16 or int8)."""
    dtypes = {v.dtype for v in state.values()}
    return "int8" if torch.int8 in dtypes else "fp16" if torch.float16 in dtypes else "fp32"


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


def _composed(run: Path) -> dict | None:
    """``SHIPPED.json``'s ``composed`` entry for a composed run (``None`` for any other run): its
    sources, as ``ultrahit compose`` recorded them in ``run.json``."""
    recorded = json.loads((run / "run.json").read_text()).get("composed")
    if not (run / PERCEPTION / "pretrained_model" / "config.json").is_file():
        if recorded is not None:
            raise SystemExit(f"ship_model: {run}'s run.json says it is composed, but {PERCEPTION}/pretrained_model "
                             f"is missing (compose it again with `ultrahit compose`)")
        return None
    comp = recorded or {}
    return {"perception": comp.get("perception"), "perception_fingerprint": comp.get("perception_fingerprint"),
            "heads": comp.get("heads"), "model": PERCEPTION}


def _e2e_source(run: Path, e2e: bool, e2e_from: Path | None, composed: bool) -> Path | None:
    """The ``pretrained_model`` folder of the E2E baseline to ship (``None``: none); clear errors
    for a combination that cannot be what was meant."""
    if e2e_from is None:
        src = run / "e2e" / "pretrained_model"
        if e2e and not (src / "config.json").is_file():
            if composed:
                raise SystemExit(f"ship_model: {run} is a composed run: it has no image E2E baseline (its Stop Model "
                                 f"reads the expert's state); carry a shipped one with --e2e-from "
                                 f"models/ultrahit-cpu, or leave it out with --no-e2e")
            raise SystemExit(f"ship_model: {src} is missing (train it with `ultrahit train --model e2e`, "
                             f"or leave it out with --no-e2e)")
        return src if e2e else None
    if not e2e:
        raise SystemExit("ship_model: --e2e-from and --no-e2e contradict each other; give one")
    if (run / "e2e" / "pretrained_model" / "config.json").is_file():
        raise SystemExit(f"ship_model: {run} has an E2E baseline of its own; ship it (leave out --e2e-from) "
                         f"or put another in place later with --replace-e2e")
    src = e2e_from / "e2e" / "pretrained_model"
    if not (src / "config.json").is_file():
        raise SystemExit(f"ship_model: --e2e-from {e2e_from} holds no E2E baseline ({src} is missing); "
                         f"name a shipped folder that has one, e.g. models/ultrahit-cpu")
    ref = json.loads((src / "config.json").read_text()).get("encoder_ref")
    if ref is not None and not ((src / ref) / "config.json").is_file():
        raise SystemExit(f"ship_model: --e2e-from {e2e_from}: the encoder its E2E baseline reads ({ref!r}) is missing")
    want, have = json.loads((run / "run.json").read_text()).get("source_size"), _source_size(src)
    if want is not None and have is not None and [int(v) for v in want] != have:
        raise SystemExit(f"ship_model: --e2e-from {e2e_from}: its E2E baseline was trained on {have[0]}x{have[1]} "
                         f"images, {run} on {want[0]}x{want[1]}; one policy folder reads one image size")
    return src


def _source_size(folder: Path) -> list[int] | None:
    tc = folder / "train_config.json"
    size = json.loads(tc.read_text()).get("source_size") if tc.is_file() else None
    return None if size is None else [int(v) for v in size]


def _carry_e2e(src: Path, dst: Path, fp16: bool) -> dict:
    """Copy the E2E baseline ``src`` of another folder to ``dst`` (``.../e2e``) with the image
    encoder it reads nested as ``e2e/encoder`` (see the module docstring); returns what
    ``SHIPPED.json`` records of where it came from."""
    _copy_model(src, dst / "pretrained_model", fp16)
    cfg_path = dst / "pretrained_model" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    ref = cfg.get("encoder_ref")
    if ref is not None:
        _copy_model((src / ref).resolve(), dst / E2E_ENCODER / "pretrained_model", fp16)
        cfg["encoder_ref"] = f"../{E2E_ENCODER}/pretrained_model"  # relative to e2e/pretrained_model
        cfg_path.write_text(json.dumps(cfg, indent=4))
    folder = src.parent.parent
    entry: dict = {"folder": recorded_path(folder), "encoder": f"e2e/{E2E_ENCODER}" if ref is not None else None}
    meta_path = folder / "SHIPPED.json"
    if meta_path.is_file():  # the baseline's own provenance there: its source run and, if replaced, why
        meta = json.loads(meta_path.read_text())
        replaced = [r for r in meta.get("replaced", []) if r.get("model") == "e2e"]
        carried = (meta.get("e2e_from") or {}).get("provenance")
        # a baseline carried once already keeps where it was trained, not the folder it passed through
        entry["provenance"] = replaced[-1] if replaced else carried or {"source_run": meta.get("source_run")}
    return entry


def _check_loads(folder: Path, lengths: list[int], e2e: bool) -> None:
    """Load ``folder`` as the runtime does (each hierarchy length, the E2E baseline): a shipped
    copy that cannot run is refused here, not found out by its first user."""
    from ultrahit.policies.learned.run import load_run
    kinds = [("hierarchy", T) for T in lengths] + ([("e2e", None)] if e2e else [])
    for kind, T in kinds:
        try:
            load_run(folder, kind, seq_len=T, device="cpu")
        except ValueError as e:  # RunFolderError, CheckpointError
            raise SystemExit(f"ship_model: the shipped copy does not load ({kind}"
                             f"{f', T = {T}' if T else ''}): {e}") from None


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def ship(run: Path, out: Path, lengths: list[int], fp16: bool, e2e: bool = True, held_back: str | None = None,
         int8_lengths: list[int] | tuple[int, ...] = (), e2e_from: Path | None = None,
         max_mb: float | None = MAX_MB) -> int:
    """Write the shipped layout to ``out`` (must not exist); returns its size in bytes.

    Args:
        run: the trained (or composed) run folder.
        lengths: window lengths T of the gates and correctors to ship.
        fp16: store the weights as fp16.
        e2e: ship an E2E baseline (the run's own, or ``e2e_from``'s).
        held_back: the reason the console should not make it its default, if any.
        int8_lengths: lengths (of ``lengths``) whose gates and correctors are stored as int8.
        e2e_from: a shipped folder whose E2E baseline, with its encoder, travels instead.
        max_mb: refuse a copy larger than this many MB (``None``: no limit).
    """
    if not (run / "run.json").is_file():
        raise SystemExit(f"ship_model: {run} is not a run folder (no run.json); train one with `ultrahit train`")
    if out.exists():
        raise SystemExit(f"ship_model: {out} already exists; remove it first (the old model stays in git history)")
    stray = sorted(set(int8_lengths) - set(lengths))
    if stray:
        raise SystemExit(f"ship_model: --int8-lengths {','.join(map(str, stray))} names a window length that is not "
                         f"shipped (--lengths {','.join(map(str, lengths))})")
    composed = _composed(run)
    e2e_src = _e2e_source(run, e2e, e2e_from, composed is not None)
    stops = ["stop"] + (["stop_s2"] if (run / "stop_s2" / "pretrained_model").is_dir() else [])
    heads = {f"{task}_s{s}_T{T}": T for T in lengths for s in (1, 2) for task in ("gate", "corrector")}
    for name in [*stops, *heads]:
        if not (run / name / "pretrained_model" / "config.json").is_file():
            raise SystemExit(f"ship_model: {run / name / 'pretrained_model'} is missing (was T={lengths} trained?)")
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)  # an earlier ship that died half-way: only ever our own copy
    try:
        meta = _write(run, tmp, stops, heads, fp16, int8_lengths, e2e_src, e2e_from is not None, composed)
        meta["console_default"] = held_back is None
        if held_back:
            meta["console_default_reason"] = held_back
        (tmp / "SHIPPED.json").write_text(json.dumps(meta, indent=2) + "\n")
        _check_loads(tmp, lengths, e2e_src is not None)
        size = _size(tmp)
        if max_mb is not None and size > max_mb * 1e6:
            raise SystemExit(f"ship_model: the shipped copy would be {size / 1e6:.1f} MB, over the {max_mb:g} "
                             f"MB budget; store some heads as int8 (--int8-lengths 1), ship fewer --lengths, "
                             f"or use --fp16")
    except BaseException:  # a refused or broken copy never stays behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    tmp.rename(out)
    return size


def _write(run: Path, tmp: Path, stops: list[str], heads: dict[str, int], fp16: bool,
           int8_lengths: list[int] | tuple[int, ...],
           e2e_src: Path | None, carry: bool, composed: dict | None) -> dict:
    """Copy the models and files to ``tmp``; returns ``SHIPPED.json`` without the console entries."""
    for name in stops:
        _copy_model(run / name / "pretrained_model", tmp / name / "pretrained_model", fp16)
    carried = None
    if e2e_src is not None and not carry:
        _copy_model(e2e_src, tmp / "e2e" / "pretrained_model", fp16)
    elif e2e_src is not None:
        carried = _carry_e2e(e2e_src, tmp / "e2e", fp16)
    for name, T in heads.items():
        _copy_model(run / name / "pretrained_model", tmp / name / "pretrained_model", fp16, int8=T in int8_lengths)
    if composed is not None:
        _copy_model(run / PERCEPTION / "pretrained_model", tmp / PERCEPTION / "pretrained_model", fp16)
    for f in KEEP_FILES:
        if (run / f).is_file():
            (_copy_json if f.endswith(".json") else shutil.copy2)(run / f, tmp / f)
    if (run / "offline").is_dir():
        shutil.copytree(run / "offline", tmp / "offline", ignore=shutil.ignore_patterns("*.json"))
    names = [*stops, *(["e2e"] if e2e_src is not None else []), *heads, *([PERCEPTION] if composed else [])]
    meta: dict = {"source_run": recorded_path(run), "models": names, "fp16": fp16}
    if int8_lengths:
        meta["int8"] = [n for n, T in heads.items() if T in int8_lengths]
    if composed is not None:
        meta["composed"] = composed
    if carried is not None:
        meta["e2e_from"] = carried
    return meta


def _lengths(text: str, flag: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise SystemExit(f"ship_model: {flag} must be integers separated by commas, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="trained run folder (`ultrahit train --out`, or `ultrahit compose --out`)")
    ap.add_argument("--out", type=Path, default=Path("models/ultrahit-cpu"))
    ap.add_argument("--lengths", default="5", help="window lengths T of gate/corrector to ship, comma-separated")
    ap.add_argument("--fp16", action="store_true", help="store weights as fp16 (half the size)")
    ap.add_argument("--int8-lengths", default="", metavar="T[,T]",
                    help="store the gates and correctors of these of --lengths as int8 (one scale per row, the rest "
                         "fp16), e.g. 1: the T = 1 heads only ultrahit-single reads")
    ap.add_argument("--no-e2e", action="store_true", help="leave out the E2E baseline")
    ap.add_argument("--e2e-from", type=Path, default=None, metavar="SHIPPED",
                    help="carry the E2E baseline of this shipped folder, with the image encoder it reads, into --out "
                         "(for a composed run, which has none)")
    ap.add_argument("--max-mb", type=float, default=MAX_MB, help=f"refuse a shipped copy above this size "
                                                                  f"(default {MAX_MB:g} MB)")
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
    lengths, int8_lengths = _lengths(a.lengths, "--lengths"), _lengths(a.int8_lengths, "--int8-lengths")
    if a.int8 and not a.add:
        raise SystemExit("ship_model: --int8 is for --add (the heads added to a shipped folder); "
                         "a new folder takes --int8-lengths")
    if (int8_lengths or a.e2e_from) and (a.add or a.replace_e2e is not None):
        raise SystemExit("ship_model: --int8-lengths and --e2e-from are for a new shipped folder "
                         "(with --add: --int8)")
    if a.replace_e2e is not None:
        replace_e2e(a.run, a.out, a.replace_e2e)
        print(f"{a.out}: e2e replaced by {a.run}'s")
        return 0
    if a.add:
        print(f"{a.out}: added {', '.join(add(a.run, a.out, lengths, a.fp16, a.int8))}")
        return 0
    size = ship(a.run, a.out, lengths, a.fp16, e2e=not a.no_e2e, held_back=a.not_console_default,
                int8_lengths=int8_lengths, e2e_from=a.e2e_from, max_mb=a.max_mb)
    print(f"{a.out}: {size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
