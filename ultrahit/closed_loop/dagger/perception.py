"""DAgger on a composed run (``ultrahit compose``): state heads fed the image's estimate of the state.

A composed run's heads were trained on the privileged expert's state features and keep training
on them exactly as a ``--preset state`` run's do (the aggregate records ``label.expert_state``
with every rollout frame). What fails closed loop is the perception: it was pre-trained on the
expert's frames only, so the frames the policy itself reaches (probe off the vessel, tilted,
past the target) are estimated by a network that never saw them. Learning by cheating (Chen et
al. 2019) with DAgger's aggregate: the privileged labels of exactly those frames are the
perception's targets, so a perception round (``DaggerConfig.perception_epochs > 0``) fine-tunes
the previous round's perception on the aggregate with :func:`~ultrahit.training.pretrain.pretrain`.

Every round folder carries ``perception/pretrained_model`` (fine-tuned, or the previous round's)
and a ``composed`` entry in its ``run.json``, so it is itself a composed run that the image
policy ``ultrahit`` runs; the rollouts of the next round use that policy, never the privileged
``ultrahit-state``. A round's fine-tuning lives in ``round-KK/perception-train/`` (a pretrain
folder: resumable, its ``pretrain.json`` the recipe a later round starts from).
"""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Protocol

from ...core.paths import recorded_path, resolve_recorded
from ...core.settings import from_saved
from ...models.io import CONFIG_NAME, read_config, weights_fingerprint
from ...models.pretrain import MultiTaskConfig
from ...policies.learned.perception import PERCEPTION_DIR
from ...policies.learned.run import hierarchy_policy_for
from ...training.pretrain import PRESETS, RECORD, PretrainConfig, pretrain


class PerceptionSettings(Protocol):
    """What this module reads of a :class:`~.loop.DaggerConfig` (named here, not imported: the
    loop imports this module)."""

    perception_epochs: int
    perception_lr: float | None
    perception_data: tuple[str, ...]
    perception_shares: tuple[float, ...]
    perception_epoch_frames: int | None
    threads: int

__all__ = ["PERCEPTION_TRAIN", "composed_entry", "heads_record", "is_composed", "perception_recipe",
           "perception_round", "require_image_policy"]

PRETRAINED = "pretrained_model"
PERCEPTION_TRAIN = "perception-train"  #: a round's fine-tuning of the perception (a pretrain folder)


def is_composed(run_json: dict[str, Any], run: Path | None = None, cfg: PerceptionSettings | None = None) -> bool:
    """Whether a ``run.json`` is a composed run's (heads on the state, ``perception/`` beside them);
    a ``ValueError`` when ``cfg`` asks for perception rounds on the run ``run`` that is not."""
    composed = isinstance(run_json.get("composed"), dict)
    if cfg is not None and cfg.perception_epochs and not composed:
        raise ValueError(f"perception rounds (perception_epochs) fine-tune a composed run's perception; {run} has "
                         f"none (write one with `ultrahit compose`)")
    return composed


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except json.JSONDecodeError:
        return {}


def heads_record(base_run: Path, base_json: dict[str, Any]) -> dict[str, Any]:
    """The ``run.json`` that records how the run's heads were trained (``models``, ``command``).

    A trained run or a DAgger round records it itself; ``compose`` keeps only the preset and
    dataset, so for a freshly composed run it is the heads' source run's (``{}`` when that folder
    is gone: the callers then take their defaults)."""
    if "models" in base_json or not is_composed(base_json):
        return base_json
    heads = base_json["composed"].get("heads")
    return _read_json(resolve_recorded(heads) / "run.json") if heads else {}


def require_image_policy(run_dir: Path) -> str:
    """``ultrahit`` for a composed run folder; a ``ValueError`` when it would roll out through the
    privileged ``ultrahit-state`` (a round folder written without its ``perception/``)."""
    name = hierarchy_policy_for(run_dir)
    if name != "ultrahit":
        raise ValueError(f"{run_dir} comes from a composed run but has no {PERCEPTION_DIR}/{PRETRAINED}: its "
                         f"rollouts would read the simulator's state ({name}); continue the DAgger run in a new --out")
    return name


def _perception_source(run_dir: Path) -> str | None:
    """The recorded pretrain ``pretrained_model`` folder the run's perception came from."""
    comp = _read_json(run_dir / "run.json").get("composed") or {}
    return comp.get("perception")


def perception_recipe(run_dir: Path, cfg: PerceptionSettings) -> PretrainConfig:
    """The pre-training recipe of a round's perception fine-tuning: the recipe the perception of
    ``run_dir`` was trained with (its pretrain folder's ``pretrain.json``), else the ``cpu`` preset
    with that model's encoder, size and head; started from that perception's weights, for
    ``cfg.perception_epochs`` epochs (at ``cfg.perception_lr`` where set)."""
    model = run_dir / PERCEPTION_DIR / PRETRAINED
    src = _perception_source(run_dir)
    record = _read_json(resolve_recorded(src).parent / RECORD) if src else {}
    if "config" in record:
        base = from_saved(PretrainConfig, record["config"], f"{resolve_recorded(src).parent / RECORD} config")
    else:
        _, mc = read_config(model)
        if not isinstance(mc, MultiTaskConfig):
            raise ValueError(f"{model}: not an encoder pre-trained by `ultrahit pretrain`")
        base = replace(PRESETS["cpu"], encoder=mc.encoder.kind, img_size=mc.encoder.img_size, hidden=mc.hidden,
                       dropout=mc.dropout)
    # init must read the same on a resume (pretrain compares it), hence the resolved path
    return replace(base, epochs=cfg.perception_epochs, lr=cfg.perception_lr or base.lr, init=str(model.resolve()),
                   device="auto", threads=cfg.threads, train_subjects=None,
                   dataset_shares=cfg.perception_shares, epoch_frames=cfg.perception_epoch_frames)


def _copy_tree(src: Path, dst: Path) -> None:
    """Copy a model folder so that ``dst`` appears complete or not at all (a kill leaves no half copy)."""
    if (dst / CONFIG_NAME).is_file():
        return
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src, tmp)
    tmp.rename(dst)


def perception_round(prev_dir: Path, round_dir: Path, aggregate: Path, cfg: PerceptionSettings,
                     log: Callable[[str], None] = print) -> dict[str, Any]:
    """Give the round folder its ``perception/pretrained_model``: fine-tuned from ``prev_dir``'s
    on the ``aggregate`` and ``cfg.perception_data`` when ``cfg.perception_epochs > 0``,
    else ``prev_dir``'s unchanged. Resumable: a finished copy is kept, a killed fine-tuning
    continues from its checkpoint. Returns the round's perception record."""
    dst = round_dir / PERCEPTION_DIR / PRETRAINED
    if not cfg.perception_epochs:
        _copy_tree(prev_dir / PERCEPTION_DIR / PRETRAINED, dst)
        return {"perception": "carried over", "source": _perception_source(prev_dir)}
    train = round_dir / PERCEPTION_TRAIN
    data = [Path(aggregate), *map(Path, cfg.perception_data)]
    if not (dst / CONFIG_NAME).is_file():
        if not (train / "training_state" / "latest.json").is_file():
            # (only ever this round's own folder: without a checkpoint nothing in it can be resumed,
            # and a model saved just before a kill would make pretrain refuse to start)
            shutil.rmtree(train, ignore_errors=True)
        pcfg = perception_recipe(prev_dir, cfg)
        log(f"[perception] fine-tuning {prev_dir.name}'s perception for {pcfg.epochs} epochs on "
            f"{', '.join(str(d) for d in data)}")
        pretrain(data, pcfg, train, resume=(train / "training_state" / "latest.json").is_file(),
                 command=f"ultrahit dagger (perception round {round_dir.name})", log=log)
        _copy_tree(train / PRETRAINED, dst)
    summary = _read_json(train / RECORD)
    val = summary.get("val") or {}
    log(f"[perception] val mean R² of the state features {val.get('state_r2')} (epoch {summary.get('best_epoch')})")
    return {"perception": "fine-tuned", "source": recorded_path(train / PRETRAINED),
            "epochs": cfg.perception_epochs, "best_epoch": summary.get("best_epoch"),
            "val_state_r2": val.get("state_r2"), "datasets": summary.get("datasets", [])}


def composed_entry(prev_dir: Path, round_dir: Path, record: dict[str, Any] | None) -> dict[str, Any]:
    """``{"composed": ...}`` for the round's ``run.json`` (``{}`` when ``record`` is ``None``: not a
    composed run): the previous round's entry with the perception's source and this round's
    weights' fingerprints (``heads`` stays where the heads started)."""
    if record is None:
        return {}
    comp = dict(_read_json(prev_dir / "run.json").get("composed") or {})
    names = sorted(p.parent.parent.name for p in round_dir.glob(f"*/{PRETRAINED}/{CONFIG_NAME}")
                   if p.parent.parent.name not in (PERCEPTION_DIR, PERCEPTION_TRAIN))
    comp.update({"perception": record.get("source"),
                 "perception_fingerprint": weights_fingerprint(round_dir / PERCEPTION_DIR / PRETRAINED),
                 "heads_fingerprints": {n: weights_fingerprint(round_dir / n / PRETRAINED) for n in names},
                 "dagger_round": round_dir.name, "perception_round": record.get("perception")})
    return {"composed": comp}
