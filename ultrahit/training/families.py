"""How each built-in model family trains within a run: the train functions the family table
(:mod:`ultrahit.models.families`) names, and the :class:`RunContext` they share.

A train function takes the run's context, trains the family's folders into ``context.out`` and
records each one (:meth:`RunContext.record`) as it finishes, so that a killed run keeps what it
finished. A family of another package writes a function of the same shape and registers it
with :func:`ultrahit.models.families.register_family`.
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..models import EncoderConfig, load_pretrained
from .data import FrameTable
from .loop import peak_rss_mb
from .presets import TrainPreset
from .recipes import STAGES, encode_all, train_policy
from .recipes import train_e2e as _fit_e2e
from .recipes import train_stop as _fit_stop


@dataclass(eq=False)
class RunContext:
    """What every family's train function of one ``train_run`` call shares.

    Attributes:
        table: the dataset's frames and labels.
        preset: the run's preset.
        out: the run folder.
        device: where to train.
        resume: continue killed models from their last checkpoints.
        train_config: the ``train_config.json`` entries every model of the run records.
        log / on_step: progress callbacks (``on_step(epoch, step)``).
        on_record: called with the run summary's entry of each model the moment it is recorded.
    """

    table: FrameTable
    preset: TrainPreset
    out: Path
    device: torch.device
    resume: bool
    train_config: dict[str, Any]
    log: Callable[[str], None] = print
    on_step: Callable[[int, int], None] | None = None
    on_record: Callable[[str, dict[str, Any], dict[str, Any]], None] = lambda name, entry, timing: None
    _features: torch.Tensor | None = field(default=None, repr=False)

    def record(self, name: str, result: dict[str, Any], started: float, extra: dict[str, Any] | None = None) -> None:
        """Record the finished model ``name`` (its ``best`` metrics, ``extra``, wall time and
        samples/s from its ``metrics.jsonl``) in the run summary."""
        path = self.out / name / "metrics.jsonl"
        rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.is_file() else []
        sps = [r["samples_per_s"] for r in rows if "samples_per_s" in r]
        timing = {"wall_s": round(time.time() - started, 1),
                  "samples_per_s": round(sum(sps) / len(sps), 1) if sps else None,
                  "peak_rss_mb": round(peak_rss_mb(), 1)}
        self.on_record(name, {"best": result["best"], **(extra or {})}, timing)

    def shared_features(self, kind: str) -> torch.Tensor:
        """The run's Stop Model encoder features of every frame, encoded once for every model on it."""
        if self._features is None:
            stop_dir = self.out / "stop" / "pretrained_model"
            if not (stop_dir / "config.json").is_file():
                raise ValueError(f"e2e.shared_encoder needs the run's Stop Model ({stop_dir} is missing): train it "
                                 f"first (--model stop) or use a preset without the shared encoder"
                                 if kind == "e2e" else
                                 f"{self.out} has no trained Stop Model, whose encoder the {kind} uses: "
                                 f"train it first (--model stop) or train all models")
            enc = load_pretrained(stop_dir).encoder
            want = EncoderConfig(self.preset.stop.encoder, self.preset.img_size)
            if enc.config != want:
                raise ValueError(f"the Stop Model in {self.out} has encoder {enc.config}, the preset needs {want}")
            self._features = encode_all(enc, self.table, self.device)
        return self._features


def train_stop(run: RunContext) -> None:
    """The Stop Model (and the run's shared encoder), then its imbalance study."""
    t = time.time()
    res = _fit_stop(run.table, run.preset, run.out, run.device, run.resume, run.train_config, run.log, run.on_step)
    run.record("stop", res, t, {"imbalance": res["imbalance"]})


def _train_heads(run: RunContext, task: str) -> None:
    shared = run.shared_features(task) if run.preset.heads.shared_encoder else None
    for s in STAGES:
        for T in run.preset.lengths:
            t = time.time()
            res = train_policy(run.table, run.preset, task, s, T, run.out, run.device, run.resume, run.train_config,
                               shared, run.log, run.on_step)
            run.record(f"{task}_s{s}_T{T}", res, t)


def train_gate(run: RunContext) -> None:
    """The Corrective Gate of each stage and window length."""
    _train_heads(run, "gate")


def train_corrector(run: RunContext) -> None:
    """The Adaptive Corrector of each stage and window length."""
    _train_heads(run, "corrector")


def train_e2e(run: RunContext) -> None:
    """The E2E single-frame baseline (on the run's frozen Stop Model encoder when the preset says so)."""
    t = time.time()
    res = _fit_e2e(run.table, run.preset, run.out, run.device, run.resume, run.train_config, run.log, run.on_step,
                   run.shared_features("e2e") if run.preset.e2e.shared_encoder else None)
    run.record("e2e", res, t)
