"""An ensemble of twin runs: heads trained by one recipe on the expert's state, decided together.

Behaviour-cloned heads fed a perception's estimates reach closed-loop figures that differ by
several scans in a hundred between twin runs (another training seed, a few more
demonstrations): each run fits the estimates' errors its own way. An ensemble folder names such
runs (``ensemble.json``); at run time every member's Stop Model, gates and correctors see the
same features, and the policy decides on the mean of their probabilities. The members must read
the same features the same way: heads trained on the expert's state (``--preset state``), one
perception (the same weights, by fingerprint) or none, the same ``stage_features`` masking and
window length. The folder's ``run.json`` is the first member's, with an ``ensemble`` entry, so
everything that reads a run's preset (the stage masking, the window) reads it unchanged.

    ultrahit ensemble --member runs/seed0/composed --member runs/seed1/composed --out runs/ens
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ...core.atomic import atomic_write_json
from ...core.paths import recorded_path
from ...models.encoders import STATE_KIND
from ...models.io import weights_fingerprint
from .run_folder import PERCEPTION_DIR, RunFolderError, read_run_json

__all__ = ["ENSEMBLE_FILE", "EnsembleRun", "is_ensemble", "load_ensemble", "write_ensemble"]

ENSEMBLE_FILE = "ensemble.json"
#: What every member must share, from its ``run.json``: the preset fields that decide how the
#: heads read their features (that they read the expert's state is checked per member).
_SHARED_PRESET = ("seq_len", "stage_features")


def is_ensemble(root: str | os.PathLike[str]) -> bool:
    """Whether ``root`` is an ensemble folder (holds ``ensemble.json``)."""
    return (Path(root) / ENSEMBLE_FILE).is_file()


def _member_meta(path: Path) -> dict[str, Any]:
    if is_ensemble(path):
        raise ValueError(f"--member {path} is itself an ensemble; name its members instead")
    meta = read_run_json(path) if path.is_dir() else {}
    stop = ((meta.get("preset") or {}).get("stop") or {})
    if not meta or not (path / "stop" / "pretrained_model" / "config.json").is_file():
        raise ValueError(f"--member {path} is not a trained run folder (no run.json with a stop/ model)")
    if stop.get("encoder") != STATE_KIND:
        raise ValueError(f"--member {path}: its heads were trained on images (stop.encoder {stop.get('encoder')!r}); "
                         f"an ensemble takes heads trained on the expert's state (`ultrahit train --preset state`, "
                         f"or a composed run)")
    return meta


def _perception_fingerprint(run: Path) -> str | None:
    """The digest of the run's own perception weights (``None``: heads fed the exact state)."""
    folder = run / PERCEPTION_DIR / "pretrained_model"
    return weights_fingerprint(folder) if (folder / "model.safetensors").is_file() else None


def write_ensemble(members: list[str | os.PathLike[str]], out: str | os.PathLike[str]) -> Path:
    """Write the ensemble folder ``out`` naming ``members`` (at least two run folders that read
    the same features); returns it. Refuses an ``out`` that exists and is not empty."""
    paths = [Path(m) for m in members]
    if len(paths) < 2:
        raise ValueError(f"an ensemble needs at least two --member runs, got {len(paths)}")
    if len({p.resolve() for p in paths}) != len(paths):
        raise ValueError("an ensemble's members must be distinct run folders (one was named twice)")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out} already exists and is not empty; choose another folder")
    metas = [_member_meta(p) for p in paths]
    first = metas[0]
    for p, meta in zip(paths[1:], metas[1:]):
        for key in _SHARED_PRESET:
            a, b = (first.get("preset") or {}).get(key), (meta.get("preset") or {}).get(key)
            if a != b:
                raise ValueError(f"--member {p}: preset {key} {b!r} differs from {paths[0]}'s {a!r}; the members "
                                 f"of an ensemble must read the same features")
        fa, fb = _perception_fingerprint(paths[0]), _perception_fingerprint(p)
        if fa != fb:
            raise ValueError(f"--member {p}: its perception (fingerprint {fb}) is not {paths[0]}'s ({fa}); the "
                             f"members of an ensemble must be fed one perception's estimates")
    out.mkdir(parents=True, exist_ok=True)
    # Members are recorded relative to the ensemble folder, so the pair moves together.
    rel = [os.path.relpath(p.resolve(), out.resolve()) for p in paths]
    entry = {"members": rel, "sources": [recorded_path(p) for p in paths],
             "perception_fingerprint": _perception_fingerprint(paths[0])}
    atomic_write_json(out / "run.json", {**first, "ensemble": entry})
    atomic_write_json(out / ENSEMBLE_FILE, entry)
    return out


def _mean_probability_logits(logits: list[np.ndarray]) -> np.ndarray:
    """The log of the members' mean softmax: softmax of the result is their mean probability."""
    z = np.stack([np.asarray(x, dtype=np.float64) for x in logits])
    z = z - z.max(axis=-1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(axis=-1, keepdims=True)
    return np.log(p.mean(axis=0) + 1e-12).astype(np.float32)


class EnsembleRun:
    """The runtime models of an ensemble: the first member's for everything the policy reads
    (window, perception, source size, encoders), the members' mean for every decision."""

    backend = "torch"

    def __init__(self, root: Path, members: list[Any]) -> None:
        self.root = root
        self.members = members

    def __getattr__(self, name: str) -> Any:  # only for what is not defined here
        if name == "members":  # not set yet (a copy being built): no member to ask
            raise AttributeError(name)
        return getattr(self.members[0], name)

    def stop_logits(self, name: str, features: np.ndarray, stage: int) -> np.ndarray:
        """The members' mean stop probability, as logits ``[1, 2]``."""
        return _mean_probability_logits([m.stop_logits(name, features, stage) for m in self.members])

    def head_logits(self, name: str, features: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The members' mean gate or corrector probabilities, as logits ``[1, C]``."""
        return _mean_probability_logits([m.head_logits(name, features, actions) for m in self.members])

    def reencoded_head_logits(self, name: str, frames: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """As :meth:`head_logits`, on the reference path that encodes the window again."""
        return _mean_probability_logits([m.reencoded_head_logits(name, frames, actions) for m in self.members])

    def has(self, name: str) -> bool:
        """Whether every member has the model ``name``."""
        return all(m.has(name) for m in self.members)

    @property
    def n_parameters(self) -> int:
        """Parameters of all the members together."""
        return sum(m.n_parameters for m in self.members)


def load_ensemble(root: Path, load_member: Any) -> EnsembleRun:
    """Load the ensemble folder ``root``, each member by ``load_member(path)`` (the torch
    loader); refuses members that are missing or that read other features than the first."""
    try:
        entry = json.loads((root / ENSEMBLE_FILE).read_text())
        paths = [(root / m).resolve() for m in entry["members"]]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise RunFolderError(f"{root / ENSEMBLE_FILE} is not a valid ensemble file ({e})") from None
    missing = [str(p) for p in paths if not p.is_dir()]
    if missing:
        raise RunFolderError(f"ensemble {root}: member run folder(s) {', '.join(missing)} are missing (the members "
                             f"are recorded relative to the ensemble folder)")
    members = [load_member(p) for p in paths]
    first = members[0]
    for p, m in zip(paths[1:], members[1:]):
        if (m.seq_len, m.encoder_sizes, m.encoder_keys) != (first.seq_len, first.encoder_sizes, first.encoder_keys):
            raise RunFolderError(f"ensemble {root}: member {p} reads other features or windows than {paths[0]}")
    if any(not all(m.privileged(k) for k in m.encoder_sizes) for m in members):
        raise RunFolderError(f"ensemble {root}: its members must be heads trained on the expert's state")
    return EnsembleRun(root, members)
