"""Loading a trained run folder for the learned runtime policies.

A run folder is what ``ultrahit train`` writes (``ultrahit/training/run.py``)::

    runs/NAME/run.json                         preset (seq_len), source image size
    runs/NAME/stop/pretrained_model/           Stop Model (stage-conditioned)
    runs/NAME/gate_s{1,2}_T{T}/pretrained_model/        Corrective Gate per stage
    runs/NAME/corrector_s{1,2}_T{T}/pretrained_model/   Adaptive Corrector per stage
    runs/NAME/e2e/pretrained_model/            E2E single-frame baseline
    runs/NAME/e2e/encoder/pretrained_model/    optional: the image model whose encoder it reads
                                               (``encoder_ref``) where the run's own Stop Model has
                                               none (a shipped composed run, ``scripts/ship_model.py``)
    runs/NAME/perception/pretrained_model/     optional: the state estimated from the image, for
                                               heads trained on the expert's state (``perception.py``)

Only the ``pretrained_model`` folders (and, if present, ``run.json``) are read, so a shipped
model may leave out the training state. Every way a folder can be wrong (missing, incomplete,
another model type, another window length, models trained on different image sizes) is a
:class:`RunFolderError`: a ``ValueError`` with a one-line message, which the CLI turns into
exit status 2 and the API into a 4xx.

Encoders are shared where the run shares them: a gate or corrector trained on the Stop Model's
frozen encoder (``encoder_ref``) gets the very same module as the Stop Model, so the runtime
encodes each frame once for all of them (:attr:`LoadedRun.encoder_keys`).
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ...models import CausalTransformerPolicy, CheckpointError, E2EModel, StopModel, load_pretrained
from ...models.families import family_of_folder, runtime_folders
from .perception import PERCEPTION_DIR, StatePerception, load_perception

__all__ = ["DEFAULT_RUN_ENV", "PRECISIONS", "LoadedRun", "RunFolderError", "default_run_dir", "hierarchy_policy_for",
           "load_run", "pick_device", "resolve_run"]

DEFAULT_RUN_ENV = "ULTRAHIT_MODEL"  #: environment variable naming the default run folder
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
PRETRAINED = "pretrained_model"
_TRAIN_HINT = ("`ultrahit generate --preset cpu --out datasets/expert` then "
               "`ultrahit train --data datasets/expert --preset cpu --out runs/cpu`")


class RunFolderError(ValueError):
    """A run folder is missing, incomplete or does not fit the policy (one-line message)."""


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


def pick_device(name: str = "auto") -> torch.device:
    """``auto``: CUDA when present, else CPU; otherwise the named device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"unknown device {name!r} (use auto, cpu or cuda): {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' asked for, but no CUDA device is available (use auto or cpu)")
    return dev


@dataclass
class LoadedRun:
    """The models of one run that a runtime policy needs, in eval mode on one device.

    Attributes:
        root: the run folder.
        seq_len: the window length ``T`` of the gate and corrector (1 for E2E).
        source_size: ``(H, W)`` of the dataset images the run was trained on (what the
            observation images must be); ``None`` if the run does not record it.
        stop / gates / correctors: the hierarchy (``gates[stage]``), or ``e2e`` alone.
        stop_s2: an optional stage-2 Stop Model with its own encoder (``stop_s2/``, written by
            ``ultrahit stop-refit --fine-tune-epochs``): where present it decides the stage-2
            stop instead of ``stop``, whose encoder the gates and correctors keep sharing.
        encoder_keys: model name -> key of the encoder it uses; models with the same key
            share one encoder module (encode once for all of them).
        encoders: key -> (encoder module, input size).
        runtime: the run's own runtime recommendations (``run.json`` ``runtime``, written by
            ``ultrahit stop-refit``): ``stop_consecutive_s2``, used where the policy's config
            leaves it ``None``.
        perception: for heads trained on the expert's state, its estimate from the image
            (``perception/``, written by ``ultrahit compose``); ``None`` otherwise.
    """

    root: Path
    seq_len: int
    source_size: tuple[int, int] | None
    device: torch.device
    dtype: torch.dtype
    stop: StopModel | None = None
    stop_s2: StopModel | None = None
    gates: dict[int, CausalTransformerPolicy] = field(default_factory=dict)
    correctors: dict[int, CausalTransformerPolicy] = field(default_factory=dict)
    e2e: E2EModel | None = None
    encoder_keys: dict[str, str] = field(default_factory=dict)
    encoders: dict[str, tuple[nn.Module, int]] = field(default_factory=dict)
    runtime: dict[str, Any] = field(default_factory=dict)
    perception: StatePerception | None = None

    @property
    def n_parameters(self) -> int:
        """Distinct parameters of every loaded model (shared encoders counted once)."""
        seen: dict[int, int] = {}
        for m in [self.stop, self.e2e, *self.gates.values(), *self.correctors.values()]:
            if m is not None:
                for p in m.parameters():
                    seen[id(p)] = p.numel()
        return sum(seen.values())


def _run_json(root: Path) -> dict[str, Any]:
    path = root / "run.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RunFolderError(f"{path} is not valid JSON: {e}") from None


RUNTIME_KEYS = {"stop_consecutive_s2": (1, 10)}  # run.json "runtime" entries a policy honours, and their range


def _runtime(root: Path, meta: dict[str, Any]) -> dict[str, Any]:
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
    stop = (_run_json(root).get("preset") or {}).get("stop") or {}
    state = isinstance(stop, dict) and stop.get("encoder") == "expert_state"
    perceived = (root / PERCEPTION_DIR / PRETRAINED / "config.json").is_file()
    return "ultrahit-state" if state and not perceived else "ultrahit"


def run_runtime(run: str | os.PathLike[str] | None) -> dict[str, Any]:
    """The runtime recommendations of a run folder (``None``: the default one), checked."""
    root = resolve_run(run)
    return _runtime(root, _run_json(root))


def _present(root: Path) -> str:
    have = sorted(p.parent.parent.name for p in root.glob(f"*/{PRETRAINED}/config.json"))
    return ", ".join(have) if have else "no trained models"


def _load(root: Path, name: str, model_type: str) -> nn.Module:
    """One sub-model of the run, with errors that name the run and what to do."""
    folder = root / name / PRETRAINED
    if not (folder / "config.json").is_file():
        seq = re.search(r"_T(\d+)$", name)
        fam = family_of_folder(name, (int(seq.group(1)),) if seq else ())
        family = fam.name if fam else name.split("_")[0]
        lengths = f" --lengths {seq.group(1)}" if seq else ""
        raise RunFolderError(f"run folder {root} lacks the model {name}/{PRETRAINED} (it has: {_present(root)}); "
                             f"train it with `ultrahit train --data DATASET --out {root} --model {family}{lengths}` "
                             f"(same --preset as the run)")
    try:
        return load_pretrained(folder, expected_type=model_type)
    except CheckpointError as e:
        raise RunFolderError(f"run folder {root}: {e}") from None


def _source_size(root: Path, names: list[str], run: dict[str, Any]) -> tuple[int, int] | None:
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


def _share_encoders(run: LoadedRun, models: dict[str, nn.Module]) -> None:
    """Give models that use the same frozen encoder one module; fill ``encoder_keys``."""
    owner_of: dict[str, str] = {}
    for name, m in models.items():
        ref = getattr(m.config, "encoder_ref", None)
        folder = (run.root / name / PRETRAINED).resolve()
        owner = str((folder / ref).resolve()) if ref else str(folder)
        if owner in owner_of:
            m.encoder = models[owner_of[owner]].encoder  # the same weights: load_pretrained copied them
        else:
            owner_of[owner] = name
            run.encoders[name] = (m.encoder, m.encoder.config.img_size)
        run.encoder_keys[name] = owner_of[owner]


def _finish(run: LoadedRun, models: dict[str, nn.Module]) -> LoadedRun:
    _share_encoders(run, models)
    for m in models.values():
        m.to(device=run.device, dtype=run.dtype).eval().requires_grad_(False)
    return run


def load_run(run: str | os.PathLike[str] | None, kind: str = "hierarchy", seq_len: int | None = None,
             device: str = "auto", precision: str = "fp32") -> LoadedRun:
    """Load the models a runtime policy needs from a run folder (``None``: the default).

    Args:
        run: the run folder, or ``None`` for :func:`default_run_dir`.
        kind: a runtime kind of the family table (:func:`ultrahit.models.families.runtime_kinds`):
            ``"hierarchy"`` (Stop Model + gate + corrector per stage) or ``"e2e"``.
        seq_len: the gate / corrector window ``T``; ``None``: the run's own (``run.json``
            preset ``seq_len``), else 5 (the paper's).
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        precision: ``fp32``, ``bf16`` or ``fp16`` (weights and activations; fp16 on CUDA only).
    """
    runtime_folders(kind, 1)  # an unknown kind is refused before anything loads
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    dev = pick_device(device)
    # Weights decayed by training into float32 subnormals (and activations that reach them)
    # cost microcode on the CPU; flushing them to zero changes nothing a decision depends on.
    torch.set_flush_denormal(True)
    if precision == "fp16" and dev.type != "cuda":
        raise ValueError("precision fp16 needs a CUDA device (on a CPU use fp32 or bf16)")
    root = resolve_run(run)
    if not any(root.glob(f"*/{PRETRAINED}/config.json")):
        raise RunFolderError(f"{root} is not a run folder: it holds no trained models (*/{PRETRAINED}/); "
                             f"write one with `ultrahit train --out {root}`")
    meta = _run_json(root)
    if kind == "e2e":
        T = 1
    else:
        T = int(seq_len if seq_len is not None else meta.get("preset", {}).get("seq_len", 5))
        if T < 1:
            raise ValueError(f"seq_len must be at least 1, got {T}")
    names = runtime_folders(kind, T)
    if "stop" in names and (root / "stop_s2" / PRETRAINED / "config.json").is_file():
        names["stop_s2"] = StopModel.model_type  # written by `ultrahit stop-refit --fine-tune-epochs`
    models = {n: _load(root, n, t) for n, t in names.items()}
    out = LoadedRun(root, T, _source_size(root, list(names), meta), dev, PRECISIONS[precision],
                    runtime=_runtime(root, meta))
    if kind == "e2e":
        out.e2e = models["e2e"]  # type: ignore[assignment]
        return _finish(out, models)
    out.stop = models["stop"]  # type: ignore[assignment]
    out.stop_s2 = models.get("stop_s2")  # type: ignore[assignment]
    try:
        out.perception = load_perception(root, dev, PRECISIONS[precision])
    except ValueError as e:
        raise RunFolderError(str(e)) from None
    if out.perception is not None and not all(getattr(m.encoder, "privileged", False)
                                              for n, m in models.items()):
        raise RunFolderError(f"run folder {root} has a {PERCEPTION_DIR}/ folder but its models were trained on "
                             f"images: perception feeds only heads trained on the expert's state (--preset state)")
    for s in (1, 2):
        for task, table in (("gate", out.gates), ("corrector", out.correctors)):
            name = f"{task}_s{s}_T{T}"
            cfg = models[name].config
            if (cfg.task, cfg.stage, cfg.seq_len) != (task, s, T):
                raise RunFolderError(f"run folder {root}: {name} holds a {cfg.task} for stage {cfg.stage} with "
                                     f"T = {cfg.seq_len}, not a {task} for stage {s} with T = {T}")
            table[s] = models[name]  # type: ignore[assignment]
    return _finish(out, models)
