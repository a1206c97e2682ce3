"""``ultrahit compose``: one image-policy run folder from heads trained on the expert's state and
an encoder pre-trained to estimate that state from the image.

The decision-ceiling recipe (``ultrahit train --preset state``) trains the hierarchy's heads on
the simulator's exact state; ``ultrahit pretrain`` trains an image encoder to estimate the same
features. Neither alone can scan a patient: the heads need the state, the encoder decides
nothing. Composed, the heads decide on the encoder's estimates (and on the F/T force and the
policy's own step count, see ``ultrahit.policies.learned.perception``), and the ordinary
``ultrahit`` image policy runs the folder. The heads are copied unchanged, so the composed run
decides exactly as the ceiling run would on the same state; what it loses closed loop against
the ceiling is what perception costs.

The output is a fresh folder (an existing, non-empty one is refused: nothing saved is
overwritten) with ``run.json`` (the heads' preset, plus a ``composed`` entry naming both sources
and their fingerprints), the heads' ``pretrained_model`` folders, ``perception/pretrained_model``
and a model card.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from ..core.atomic import atomic_write_json
from ..core.paths import recorded_path, resolve_recorded
from ..models.encoders import STATE_KIND
from ..models.io import CONFIG_NAME, read_config, weights_fingerprint
from ..models.pretrain import MultiTaskConfig
from ..policies.learned.perception import MEASURED_FEATURES, PERCEPTION_DIR, missing_state_targets
from .perceived import perception_folder
from .run import git_commit

__all__ = ["compose_run"]

PRETRAINED = "pretrained_model"
_HEAD_PATTERNS = ("stop", "stop_s2", "gate_s*_T*", "corrector_s*_T*")


def _heads(root: Path) -> tuple[dict[str, Any], list[str]]:
    """The state run's ``run.json`` and the head folders to copy; a clear error otherwise."""
    meta_path = root / "run.json"
    if not meta_path.is_file():
        raise ValueError(f"--heads {root}: not a run folder (no run.json); write one with "
                         f"`ultrahit train --preset state --out {root}`")
    meta = json.loads(meta_path.read_text())
    stop = (meta.get("preset") or {}).get("stop") or {}
    if stop.get("encoder") != STATE_KIND:
        raise ValueError(f"--heads {root}: its models were trained on images (stop.encoder "
                         f"{stop.get('encoder')!r}); compose takes heads trained on the expert's state "
                         f"(`ultrahit train --preset state`)")
    names = sorted({p.parent.parent.name for pat in _HEAD_PATTERNS
                    for p in root.glob(f"{pat}/{PRETRAINED}/{CONFIG_NAME}")})
    if "stop" not in names or not any(n.startswith("gate_") for n in names) \
            or not any(n.startswith("corrector_") for n in names):
        raise ValueError(f"--heads {root}: a hierarchy needs stop, gate and corrector models; it has "
                         f"{', '.join(names) or 'none'}")
    return meta, names


def _perception(folder: Path) -> Path:
    """The ``pretrained_model`` folder of a pre-training that estimates every state feature."""
    folder = perception_folder(folder, "--perception")
    kind, cfg = read_config(folder)
    if not isinstance(cfg, MultiTaskConfig):
        raise ValueError(f"--perception {folder}: holds a {kind}, not an encoder pre-trained by `ultrahit pretrain`")
    missing = missing_state_targets(cfg.target_names)
    if missing:
        raise ValueError(f"--perception {folder}: it does not estimate {', '.join(missing)} (pre-train on a "
                         f"dataset with label.expert_state)")
    return folder


def _card(out: Path, heads: Path, perception: Path, meta: dict[str, Any], names: list[str],
          command: str | None) -> str:
    pre = resolve_recorded(perception).parent / "pretrain.json"
    val = json.loads(pre.read_text()).get("val", {}) if pre.is_file() else {}
    r2 = [(k[3:], v) for k, v in val.items() if k.startswith("r2.")]
    lines = [
        f"# UltraHiT run `{out.name}` (composed)",
        "",
        "The UltraHiT hierarchy trained on the privileged expert's state, fed that state as an image encoder "
        "estimates it: an image policy (image, F/T force, its own step count), run by `ultrahit`.",
        "",
        f"- command: `{command}`" if command else "- command: (library call)",
        f"- commit: `{git_commit()}`",
        f"- heads: `{heads}` (trained by `{meta.get('command', '?')}`; dataset `{meta.get('dataset', '?')}`)",
        f"- perception: `{perception}`",
        f"- models: {', '.join(names)} + {PERCEPTION_DIR}",
        f"- measured from the robot, not the image: {', '.join(MEASURED_FEATURES)}",
        "",
        "The heads are the source run's, unchanged: its card holds their offline metrics, and the "
        "pre-training's card the estimator's.",
    ]
    if r2:
        lines += ["", "## Perception: validation R² of the estimated features", "",
                  "| feature | R² |", "|---|---|"]
        # A feature constant over the val frames has no R² (recorded as null): say so, do not fail.
        lines += [f"| {k} | {'n/a' if v is None else f'{v:.3f}'} |" for k, v in r2 if k not in MEASURED_FEATURES]
    lines += ["", "## Closed loop", "",
              "Not measured by compose: run `scripts/val_closed_loop.py RUN` (validation subjects) or "
              "`ultrahit table1 --run RUN` (test scans) and record the figures here."]
    return "\n".join(lines) + "\n"


def compose_run(heads: Path, perception: Path, out: Path, command: str | None = None) -> Path:
    """Write the composed run folder ``out`` (see the module docstring); returns it.

    Args:
        heads: a run folder trained with ``--preset state`` (stop, gates, correctors).
        perception: an ``ultrahit pretrain`` folder (or its ``pretrained_model``) whose targets
            include every estimated state feature.
        out: the new run folder; refused if it exists and is not empty.
        command: the command line, for the model card.
    """
    heads, out = Path(heads), Path(out)
    meta, names = _heads(heads)
    src = _perception(Path(perception))
    trained_on = meta.get("perceived_by_fingerprint")
    if trained_on is not None and weights_fingerprint(src) != trained_on:
        # heads fitted to one perception's errors would be fed another's
        raise ValueError(f"--heads {heads} were trained on the estimates of the perception {meta.get('perceived_by')} "
                         f"(weights {trained_on}); --perception {src} is another (weights {weights_fingerprint(src)}): "
                         f"compose them with that perception")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out} already exists and is not empty; compose writes a new folder "
                         f"(choose another name, or remove it yourself)")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)  # an earlier compose that died half-way: only ever our own partial copy
    for n in names:
        shutil.copytree(heads / n / PRETRAINED, tmp / n / PRETRAINED)
    shutil.copytree(src, tmp / PERCEPTION_DIR / PRETRAINED)
    composed = {"heads": recorded_path(heads), "perception": recorded_path(src),
                "heads_fingerprints": {n: weights_fingerprint(heads / n / PRETRAINED) for n in names},
                "perception_fingerprint": weights_fingerprint(src), "commit": git_commit(), "command": command}
    keep = {k: meta[k] for k in ("preset", "dataset", "dataset_fingerprint", "source_size", "subjects", "runtime",
                                 "perceived_by", "perceived_by_fingerprint") if k in meta}
    atomic_write_json(tmp / "run.json", {**keep, "composed": composed})
    (tmp / "README.md").write_text(_card(out, Path(composed["heads"]), Path(composed["perception"]), meta, names,
                                         command))
    if out.exists():
        out.rmdir()  # empty, checked above
    tmp.rename(out)
    return out
