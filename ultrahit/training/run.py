"""``ultrahit train``: every model of the hierarchy (or one) into a run folder, with a model card.

Run folder::

    runs/NAME/
      README.md            model card (command, commit, dataset fingerprint, preset, wall time, metrics)
      run.json             preset, dataset, per-model results (machine-readable card)
      curves.png           training curves of every model
      stop/  e2e/  gate_s1_T5/  corrector_s2_T1/ ...
        pretrained_model/{config.json, model.safetensors, train_config.json}
        training_state/    (for --resume)
        metrics.jsonl
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import torch

from ..data.atomic import atomic_write_json
from ..models import EncoderConfig, load_pretrained
from .data import FrameTable
from .loop import dist_info, peak_rss_mb, pick_device
from .presets import LEGACY_RECIPE, TrainPreset
from .recipes import encode_all, model_dirs, train_e2e, train_policy, train_stop
from .report import write_card, write_curves
from .state import setting_changes

MODEL_CHOICES = ("all", "stop", "gate", "corrector", "e2e")


def git_commit() -> str:
    """The checkout's commit (with ``-dirty`` if it has uncommitted changes), or ``unknown``."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def train_run(data: Path, preset: TrainPreset, out: Path, model: str = "all", resume: bool = False,
              command: str | None = None, log: Callable[[str], None] = print,
              on_step: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Train ``model`` (or all) of ``preset`` on ``data`` into ``out``; returns the run summary."""
    if model not in MODEL_CHOICES:
        raise ValueError(f"unknown model {model!r}; choose one of {', '.join(MODEL_CHOICES)}")
    torch.set_num_threads(preset.threads)
    rank, world = dist_info()
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = pick_device(preset.device)
    out = Path(out)
    run_json = out / "run.json"
    prev = json.loads(run_json.read_text()) if run_json.is_file() else None
    if prev:
        saved = {**LEGACY_RECIPE, **{k: v for k, v in prev["preset"].items() if k not in ("device", "threads")}}
        now = {**preset.recipe(), "lengths": list(preset.lengths)}
        diff = setting_changes(saved, now)
        if diff:
            raise ValueError(f"{out} was trained with another preset ({prev['preset']['name']}): {', '.join(diff)}; "
                             f"give the same options (--lengths, --epochs-scale, --policy-epochs, --e2e-epochs, --e2e-stop-weight, "
                             f"--[no-]e2e-shared-encoder) or use another --out")
    t0 = time.time()
    table = FrameTable.load(data, preset.img_size,
                            expected_source_size=tuple(prev["source_size"]) if prev else None)
    if prev and prev.get("dataset_fingerprint") not in (None, table.fingerprint):
        # One run's card names one dataset: a model trained on other data beside the others
        # would be described as trained on this one.
        raise ValueError(f"{out} was trained on {prev.get('dataset')} (fingerprint {prev['dataset_fingerprint']}); "
                         f"{data} is another dataset (fingerprint {table.fingerprint}): use another --out")
    out.mkdir(parents=True, exist_ok=True)  # only once the data loads: a bad --data leaves no empty run folder
    log(f"dataset {data}: {len(table.frames)} frames, fingerprint {table.fingerprint}, "
        f"train subjects {len(table.subjects_by_split().get('train', ()))}, val {len(table.subjects_by_split().get('val', ()))}"
        f" | device {device} | peak RSS {peak_rss_mb():.0f} MiB")
    summary: dict[str, Any] = prev or {"models": {}}
    summary.update({"preset": preset.to_dict(), "dataset": str(Path(data).resolve()),
                    "dataset_fingerprint": table.fingerprint, "source_size": list(table.source_size),
                    "commit": git_commit(), "command": command or " ".join(sys.argv),
                    "subjects": {k: sorted(v) for k, v in table.subjects_by_split().items()}})
    base_cfg = {"preset": preset.name, "dataset": str(Path(data).resolve()), "dataset_fingerprint": table.fingerprint,
                "source_size": list(table.source_size), "img_size": preset.img_size}
    todo = ("stop", "gate", "corrector", "e2e") if model == "all" else (model,)
    timings = summary.setdefault("timings", {})

    def record(name: str, res: dict[str, Any], t: float, extra: dict[str, Any] | None = None) -> None:
        rows = [json.loads(x) for x in (out / name / "metrics.jsonl").read_text().splitlines()] \
            if (out / name / "metrics.jsonl").is_file() else []
        sps = [r["samples_per_s"] for r in rows]
        summary["models"][name] = {"best": res["best"], **(extra or {})}
        timings[name] = {"wall_s": round(time.time() - t, 1),
                         "samples_per_s": round(sum(sps) / len(sps), 1) if sps else None,
                         "peak_rss_mb": round(peak_rss_mb(), 1)}
        if rank == 0:
            atomic_write_json(run_json, summary)

    feats: torch.Tensor | None = None

    def shared_features(kind: str) -> torch.Tensor:
        """The run's Stop Model encoder features of every frame, encoded once for every model on it."""
        nonlocal feats
        if feats is None:
            stop_dir = out / "stop" / "pretrained_model"
            if not (stop_dir / "config.json").is_file():
                raise ValueError(f"e2e_shared_encoder needs the run's Stop Model ({stop_dir} is missing): train it "
                                 f"first (--model stop) or use a preset without the shared encoder" if kind == "e2e" else
                                 f"{out} has no trained Stop Model, whose encoder the {kind} uses: "
                                 f"train it first (--model stop) or train all models")
            enc = load_pretrained(stop_dir).encoder
            want = EncoderConfig(preset.stop_encoder, preset.img_size)
            if enc.config != want:
                raise ValueError(f"the Stop Model in {out} has encoder {enc.config}, the preset needs {want}")
            feats = encode_all(enc, table, device)
        return feats

    for kind in todo:
        if kind == "stop":
            t = time.time()
            res = train_stop(table, preset, out, device, resume, base_cfg, log, on_step)
            record("stop", res, t, {"imbalance": res["imbalance"]})
        elif kind in ("gate", "corrector"):
            shared = shared_features(kind) if preset.frozen_shared_encoder else None
            for s in (1, 2):
                for T in preset.lengths:
                    t = time.time()
                    res = train_policy(table, preset, kind, s, T, out, device, resume, base_cfg, shared, log, on_step)
                    record(f"{kind}_s{s}_T{T}", res, t)
        else:
            t = time.time()
            res = train_e2e(table, preset, out, device, resume, base_cfg, log, on_step,
                            shared_features("e2e") if preset.e2e_shared_encoder else None)
            record("e2e", res, t)
    summary["wall_s_last_call"] = round(time.time() - t0, 1)
    summary["peak_rss_mb"] = round(peak_rss_mb(), 1)
    if rank == 0:
        atomic_write_json(run_json, summary)
        write_curves(out, [m for k in todo for m in model_dirs(preset)[k]])
        write_card(out, summary)
    log(f"run {out}: {summary['wall_s_last_call']:.0f} s, peak RSS {summary['peak_rss_mb']:.0f} MiB")
    return summary
