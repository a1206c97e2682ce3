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
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import torch

from ..core.atomic import atomic_write_json
from ..core.paths import recorded_path
from ..core.settings import setting_changes
from ..models.encoders import EncoderConfig
from ..models.families import ALL, families, get_family
from .data import FrameTable
from .families import RunContext
from .loop import dist_info, peak_rss_mb, pick_device
from .presets import TrainPreset, read_preset
from .recipes import encoder_source, model_dirs
from .report import write_card, write_curves


def git_commit() -> str:
    """The checkout's commit (with ``-dirty`` if it has uncommitted changes), or ``unknown``."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def recorded_run(out: Path) -> dict[str, Any] | None:
    """The ``run.json`` of the run folder ``out`` (``None`` when it has none yet)."""
    path = Path(out) / "run.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None


def recorded_preset(run: dict[str, Any], out: Path) -> TrainPreset:
    """The preset a run's ``run.json`` (``run``, of the folder ``out``) records, in either layout."""
    try:
        return read_preset(run["preset"])
    except (KeyError, ValueError) as e:
        raise ValueError(f"{Path(out) / 'run.json'} records no readable preset ({e})") from None


def train_run(data: Path, preset: TrainPreset, out: Path, model: str = ALL, resume: bool = False,
              command: str | None = None, log: Callable[[str], None] = print,
              on_step: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Train the family ``model`` (or ``all``, in table order) of ``preset`` on ``data`` into
    ``out``; returns the run summary. A run folder that exists keeps its preset: another one is
    refused, naming every field that differs."""
    todo = list(families()) if model == ALL else [get_family(model).name]
    torch.set_num_threads(preset.threads)
    rank, world = dist_info()
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = pick_device(preset.device)
    out = Path(out)
    run_json = out / "run.json"
    prev = recorded_run(out)
    if prev:
        diff = setting_changes(recorded_preset(prev, out).recipe(), preset.recipe())
        if diff:
            raise ValueError(f"{out} was trained with another preset ({prev['preset']['name']}): {', '.join(diff)}; "
                             f"leave the preset options out (the run continues with the preset its run.json records), "
                             f"give the same ones, or use another --out")
    if preset.stop.init_encoder and "stop" in todo:  # a wrong folder is refused before the data loads
        encoder_source(Path(preset.stop.init_encoder), EncoderConfig(preset.stop.encoder, preset.img_size))
    t0 = time.time()
    table = FrameTable.load(data, preset.img_size,
                            expected_source_size=tuple(prev["source_size"]) if prev else None,
                            inputs=preset.inputs, stage_masked=preset.stage_features)
    if prev and prev.get("dataset_fingerprint") not in (None, table.fingerprint):
        # One run's card names one dataset: a model trained on other data beside the others
        # would be described as trained on this one.
        raise ValueError(f"{out} was trained on {prev.get('dataset')} (fingerprint {prev['dataset_fingerprint']}); "
                         f"{data} is another dataset (fingerprint {table.fingerprint}): use another --out")
    perceived: dict[str, str] = {}
    if preset.perceived_by is not None:
        from .perceived import PERCEIVED_CACHE, perceived_table
        table, perceived = perceived_table(table, preset.perceived_by, device, preset.stage_features, log=log,
                                           cache=out / PERCEIVED_CACHE)
    if preset.train_subjects is not None:
        kept = table.keep_train_subjects(preset.train_subjects)
        log(f"train_subjects {preset.train_subjects}: training on {len(kept)} of the dataset's training anatomies, "
            f"{int((table.split == 'train').sum())} frames")
    out.mkdir(parents=True, exist_ok=True)  # only once the data loads: a bad --data leaves no empty run folder
    by_split = table.subjects_by_split()
    log(f"dataset {data}: {len(table.frames)} frames, fingerprint {table.fingerprint}, "
        f"train subjects {len(by_split.get('train', ()))}, val {len(by_split.get('val', ()))}"
        f" | device {device} | peak RSS {peak_rss_mb():.0f} MiB")
    summary: dict[str, Any] = prev or {"models": {}}
    # The dataset by its path relative to the repository and its fingerprint: run.json and the
    # train_config.json files travel (a shipped model is committed), an absolute path would not.
    summary.update({"preset": preset.to_dict(), "dataset": recorded_path(data),
                    "dataset_fingerprint": table.fingerprint, "source_size": list(table.source_size),
                    "commit": git_commit(), "command": command or " ".join(sys.argv),
                    "subjects": {k: sorted(v) for k, v in table.subjects_by_split().items()}, **perceived})
    base_cfg = {"preset": preset.name, "dataset": recorded_path(data), "dataset_fingerprint": table.fingerprint,
                "source_size": list(table.source_size), "img_size": preset.img_size}
    timings = summary.setdefault("timings", {})

    def record(name: str, entry: dict[str, Any], timing: dict[str, Any]) -> None:
        summary["models"][name] = entry
        timings[name] = timing
        if rank == 0:
            atomic_write_json(run_json, summary)

    ctx = RunContext(table, preset, out, device, resume, base_cfg, log, on_step, record)
    for name in todo:
        families()[name].train_function()(ctx)
    summary["wall_s_last_call"] = round(time.time() - t0, 1)
    summary["peak_rss_mb"] = round(peak_rss_mb(), 1)
    if rank == 0:
        atomic_write_json(run_json, summary)
        dirs = model_dirs(preset)
        write_curves(out, [m for k in todo for m in dirs[k]])
        write_card(out, summary)
    log(f"run {out}: {summary['wall_s_last_call']:.0f} s, peak RSS {summary['peak_rss_mb']:.0f} MiB")
    return summary
