"""Finding and reading a run folder without torch: where the default model lives, ``run.json``
and its runtime recommendations, and the one error every bad folder raises.

Both runtime backends of the learned policies read a run folder through this module: the torch
loader (:mod:`.run`) and the ONNX Runtime loader (:mod:`.onnx_runtime`), which must not import
torch at all. :class:`RuntimeModels` is what a policy needs of the models it loaded, whichever
backend loaded them: NumPy in, NumPy out.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Protocol

import numpy as np

__all__ = ["BACKENDS", "DEFAULT_RUN_ENV", "PERCEPTION_DIR", "PRETRAINED", "RunFolderError", "RuntimeModels",
           "default_run_dir", "encoder_owner", "hierarchy_policy_for", "present_models", "read_run_json",
           "read_runtime", "read_source_size", "resolve_run", "run_runtime", "stage_masked", "window_length"]

DEFAULT_RUN_ENV = "ULTRAHIT_MODEL"  #: environment variable naming the default run folder
PRETRAINED = "pretrained_model"
PERCEPTION_DIR = "perception"  #: the sub-folder of a run folder that holds the state estimator
#: How a learned policy runs its networks: ``torch`` (the run's checkpoints), ``onnx`` (the
#: run's ONNX export on ONNX Runtime, without importing torch), ``auto`` (``onnx`` where the run
#: has a current export, the device is the CPU and the precision fp32; else ``torch``).
BACKENDS = ("torch", "onnx", "auto")
_TRAIN_HINT = ("`ultrahit generate --preset cpu --out datasets/expert` then "
               "`ultrahit train --data datasets/expert --preset cpu --out runs/cpu`")


class RunFolderError(ValueError):
    """A run folder is missing, incomplete or does not fit the policy (one-line message)."""


class RuntimeModels(Protocol):
    """The loaded models of one run as a runtime policy uses them (either backend).

    ``encoder_keys`` maps a model's folder name (``stop``, ``gate_s1_T5``, ``e2e``...) to the key
    of the encoder it reads; models with one key share one encoder, so each frame is encoded
    once for all of them. Features are float32 NumPy arrays; action histories int64.
    """

    backend: str
    root: Path
    seq_len: int
    source_size: tuple[int, int] | None
    encoder_keys: dict[str, str]
    runtime: dict[str, Any]
    perception: Any  # a StatePerception, or None

    @property
    def encoder_sizes(self) -> dict[str, int]:
        """Encoder key -> the square input size its frames are resized to."""

    def privileged(self, key: str) -> bool:
        """Whether the encoder ``key`` reads the expert's state rather than an image."""

    def has(self, name: str) -> bool:
        """Whether the model ``name`` (e.g. ``stop_s2``) was loaded."""

    def encode(self, key: str, images: np.ndarray) -> np.ndarray:
        """Frames ``[N, 1, S, S]`` in [0, 1] -> features ``[N, F]`` of encoder ``key``."""

    def stop_logits(self, name: str, features: np.ndarray, stage: int) -> np.ndarray:
        """The Stop Model ``name``'s logits ``[1, 2]`` for features ``[1, F]`` in ``stage``."""

    def head_logits(self, name: str, features: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """A gate's or corrector's logits ``[1, C]`` for a window ``[1, T, F]`` and its past
        actions ``[1, T - 1]``."""

    def e2e_logits(self, features: np.ndarray, stage: int) -> np.ndarray:
        """The E2E baseline's logits ``[1, 13]`` (12 motions, stop) for features ``[1, F]``."""


def default_run_dir() -> Path:
    """The shipped default model: ``$ULTRAHIT_MODEL`` if set, else ``models/ultrahit-cpu/``
    at the repository root (beside the ``ultrahit`` package), wherever the command runs from."""
    env = os.environ.get(DEFAULT_RUN_ENV)
    if env:
        return Path(env).expanduser()
    return Path(__file__).resolve().parents[3] / "models" / "ultrahit-cpu"


def resolve_run(run: str | os.PathLike[str] | None) -> Path:
    """The run folder to load: ``run``, or the default when ``None``; a clear error if absent."""
    if run is None:
        path = default_run_dir()
        if not path.is_dir():
            raise RunFolderError(f"no trained model at {path} (the default): train one with {_TRAIN_HINT} and "
                                 f"pass --run runs/cpu, or put a run folder at {path} (or set ${DEFAULT_RUN_ENV})")
        return path
    path = Path(run).expanduser()
    if not path.is_dir():
        what = "is a file, not a run folder" if path.exists() else "does not exist"
        raise RunFolderError(f"run folder {path} {what} (a folder written by `ultrahit train --out`)")
    return path


def read_run_json(root: Path) -> dict[str, Any]:
    """The run folder's ``run.json`` (``{}`` when it has none)."""
    path = root / "run.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RunFolderError(f"{path} is not valid JSON: {e}") from None


RUNTIME_KEYS = {"stop_consecutive_s2": (1, 10)}  # run.json "runtime" entries a policy honours, and their range


def read_runtime(root: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """The checked ``runtime`` recommendations of ``run.json`` (``meta``)."""
    rt = meta.get("runtime") or {}
    if not isinstance(rt, dict):
        raise RunFolderError(f"{root / 'run.json'}: 'runtime' must be an object, got {rt!r}")
    out = {}
    for k, (lo, hi) in RUNTIME_KEYS.items():
        if k in rt:
            v = rt[k]
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise RunFolderError(f"{root / 'run.json'}: runtime {k} must be an integer in {lo}..{hi}, got {v!r}")
            out[k] = v
    return out


def hierarchy_policy_for(run: str | os.PathLike[str] | None) -> str:
    """The hierarchy policy that runs a run folder: ``ultrahit-state`` for a run trained on the
    expert's state (``--preset state``, privileged) that has no perception of its own, else
    ``ultrahit`` (an image run, or state heads fed the state estimated from the image)."""
    root = resolve_run(run)
    stop = (read_run_json(root).get("preset") or {}).get("stop") or {}
    state = isinstance(stop, dict) and stop.get("encoder") == "expert_state"
    perceived = (root / PERCEPTION_DIR / PRETRAINED / "config.json").is_file()
    return "ultrahit-state" if state and not perceived else "ultrahit"


def run_runtime(run: str | os.PathLike[str] | None) -> dict[str, Any]:
    """The runtime recommendations of a run folder (``None``: the default one), checked."""
    root = resolve_run(run)
    return read_runtime(root, read_run_json(root))


def stage_masked(meta: dict[str, Any]) -> bool:
    """Whether the run's heads were trained with the other stage's state features set to 0
    (``run.json`` preset ``stage_features``), so the policy must feed them that way too."""
    v = (meta.get("preset") or {}).get("stage_features", False)
    if not isinstance(v, bool):
        raise RunFolderError(f"run.json preset stage_features must be true or false, got {v!r}")
    return v


def window_length(kind: str, seq_len: int | None, meta: dict[str, Any]) -> int:
    """The gate / corrector window ``T`` a runtime kind loads: 1 for ``e2e``, else ``seq_len``,
    else the run's own (``run.json`` preset ``seq_len``), else 5 (the paper's)."""
    if kind == "e2e":
        return 1
    T = int(seq_len if seq_len is not None else meta.get("preset", {}).get("seq_len", 5))
    if T < 1:
        raise ValueError(f"seq_len must be at least 1, got {T}")
    return T


def present_models(root: Path) -> str:
    """The trained model folders a run holds, for error messages."""
    have = sorted(p.parent.parent.name for p in root.glob(f"*/{PRETRAINED}/config.json"))
    return ", ".join(have) if have else "no trained models"


def read_source_size(root: Path, names: list[str], run: dict[str, Any]) -> tuple[int, int] | None:
    """The dataset image size every model was trained on (all must agree)."""
    sizes: dict[str, tuple[int, int]] = {}
    for n in names:
        tc = root / n / PRETRAINED / "train_config.json"
        try:
            s = json.loads(tc.read_text()).get("source_size") if tc.is_file() else None
        except json.JSONDecodeError as e:
            raise RunFolderError(f"{tc} is not valid JSON: {e}") from None
        if s:
            sizes[n] = (int(s[0]), int(s[1]))
    if run.get("source_size"):
        sizes["run.json"] = tuple(int(v) for v in run["source_size"])  # type: ignore[assignment]
    if len(set(sizes.values())) > 1:
        listing = ", ".join(f"{k} {v[0]}x{v[1]}" for k, v in sizes.items())
        raise RunFolderError(f"run folder {root} mixes models trained on different image sizes ({listing})")
    return next(iter(sizes.values()), None)


def encoder_owner(root: Path, name: str, encoder_ref: str | None) -> str:
    """The folder whose encoder the model ``name`` reads: its own ``pretrained_model``, or the
    one its ``encoder_ref`` names (a frozen encoder shared with another model), as a path
    relative to the run folder. Models with the same owner share one encoder at run time."""
    base = (Path(root) / name / PRETRAINED).resolve()
    folder = (base / encoder_ref).resolve() if encoder_ref else base
    try:
        return folder.relative_to(Path(root).resolve()).as_posix()
    except ValueError:
        return str(folder)  # outside the run folder (a training-time reference): its absolute path
