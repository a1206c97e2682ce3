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

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ...models import CausalTransformerPolicy, CheckpointError, E2EModel, StopModel, load_pretrained
from ...models.encoders import BINARY_ESTIMATES
from ...models.families import family_of_folder, runtime_folders
from ...models.pretrain import MultiTaskEncoder
from .ensemble import is_ensemble, load_ensemble
from .perception import StatePerception
from .run_folder import (
    DEFAULT_RUN_ENV,
    PERCEPTION_DIR,
    PRETRAINED,
    RunFolderError,
    default_run_dir,
    encoder_owner,
    hierarchy_policy_for,
    present_models,
    read_run_json,
    read_runtime,
    read_source_size,
    resolve_run,
    run_runtime,
    window_length,
)

__all__ = ["DEFAULT_RUN_ENV", "PRECISIONS", "LoadedRun", "RunFolderError", "default_run_dir", "hierarchy_policy_for",
           "load_perception", "load_run", "pick_device", "resolve_run", "run_runtime"]

PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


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
    modules: dict[str, nn.Module] = field(default_factory=dict)  # folder name -> model
    perception_model: nn.Module | None = None

    backend = "torch"

    @property
    def encoder_sizes(self) -> dict[str, int]:
        """Encoder key -> its input size."""
        return {k: size for k, (_, size) in self.encoders.items()}

    def privileged(self, key: str) -> bool:
        """Whether the encoder ``key`` reads the expert's state rather than an image."""
        return bool(getattr(self.encoders[key][0], "privileged", False))

    def has(self, name: str) -> bool:
        """Whether the model ``name`` (a run sub-folder, e.g. ``stop_s2``) was loaded."""
        return name in self.modules

    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(self.device, self.dtype)

    @torch.inference_mode()
    def encode(self, key: str, images: np.ndarray) -> np.ndarray:
        """Frames ``[N, 1, S, S]`` -> features ``[N, F]`` of encoder ``key`` (float32)."""
        return self.encoders[key][0](self._tensor(images)).float().cpu().numpy()

    def _stage(self, stage: int) -> torch.Tensor:
        return torch.tensor([int(stage)], device=self.device)

    @torch.inference_mode()
    def stop_logits(self, name: str, features: np.ndarray, stage: int) -> np.ndarray:
        """The Stop Model ``name``'s logits ``[1, 2]`` for features ``[1, F]``."""
        return self.modules[name].forward_features(self._tensor(features), self._stage(stage)).float().cpu().numpy()

    @torch.inference_mode()
    def head_logits(self, name: str, features: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """A gate's or corrector's logits ``[1, C]`` for a window ``[1, T, F]`` and its past actions."""
        hist = torch.from_numpy(np.asarray(actions, dtype=np.int64)).to(self.device)
        return self.modules[name].forward_features(self._tensor(features), hist).float().cpu().numpy()

    @torch.inference_mode()
    def reencoded_head_logits(self, name: str, frames: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """As :meth:`head_logits`, encoding every frame of the window ``[1, T, 1, S, S]`` again
        (the reference path that benchmarks and tests compare the feature cache with)."""
        hist = torch.from_numpy(np.asarray(actions, dtype=np.int64)).to(self.device)
        return self.modules[name](self._tensor(frames), hist).float().cpu().numpy()

    @torch.inference_mode()
    def e2e_logits(self, features: np.ndarray, stage: int) -> np.ndarray:
        """The E2E baseline's logits ``[1, 13]`` for features ``[1, F]``."""
        logits, _ = self.modules["e2e"].forward_features(self._tensor(features), self._stage(stage))
        return logits.float().cpu().numpy()

    @property
    def n_parameters(self) -> int:
        """Distinct parameters of every loaded model (shared encoders counted once)."""
        seen: dict[int, int] = {}
        for m in [self.stop, self.e2e, *self.gates.values(), *self.correctors.values()]:
            if m is not None:
                for p in m.parameters():
                    seen[id(p)] = p.numel()
        return sum(seen.values())


def _load(root: Path, name: str, model_type: str) -> nn.Module:
    """One sub-model of the run, with errors that name the run and what to do."""
    folder = root / name / PRETRAINED
    if not (folder / "config.json").is_file():
        seq = re.search(r"_T(\d+)$", name)
        fam = family_of_folder(name, (int(seq.group(1)),) if seq else ())
        family = fam.name if fam else name.split("_")[0]
        lengths = f" --lengths {seq.group(1)}" if seq else ""
        raise RunFolderError(f"run folder {root} lacks the model {name}/{PRETRAINED} (it has: {present_models(root)}); "
                             f"train it with `ultrahit train --data DATASET --out {root} --model {family}{lengths}` "
                             f"(same --preset as the run)")
    try:
        return load_pretrained(folder, expected_type=model_type)
    except CheckpointError as e:
        raise RunFolderError(f"run folder {root}: {e}") from None


def _share_encoders(run: LoadedRun, models: dict[str, nn.Module]) -> None:
    """Give models that use the same frozen encoder one module; fill ``encoder_keys``."""
    owner_of: dict[str, str] = {}
    for name, m in models.items():
        owner = encoder_owner(run.root, name, getattr(m.config, "encoder_ref", None))
        if owner in owner_of:
            m.encoder = models[owner_of[owner]].encoder  # the same weights: load_pretrained copied them
        else:
            owner_of[owner] = name
            run.encoders[name] = (m.encoder, m.encoder.config.img_size)
        run.encoder_keys[name] = owner_of[owner]


def _finish(run: LoadedRun, models: dict[str, nn.Module]) -> LoadedRun:
    _share_encoders(run, models)
    run.modules = dict(models)
    for m in models.values():
        m.to(device=run.device, dtype=run.dtype).eval().requires_grad_(False)
    return run


def load_perception(root: Path, device: torch.device, dtype: torch.dtype) -> StatePerception | None:
    """The run folder's ``perception/pretrained_model`` as a :class:`StatePerception` on a torch
    module, or ``None`` when the run has none; a clear ``ValueError`` when it is not a usable
    state estimator."""
    folder = Path(root) / PERCEPTION_DIR / PRETRAINED
    if not (folder / "config.json").is_file():
        return None
    return load_perception_model(folder, device, dtype, f"run folder {root}: {PERCEPTION_DIR}/")


def load_perception_model(folder: Path, device: torch.device, dtype: torch.dtype,
                          what: str | None = None) -> StatePerception:
    """The ``ultrahit pretrain`` model folder ``folder`` as a :class:`StatePerception` on a torch
    module; a clear ``ValueError`` (naming ``what``, else the folder) when it is not one."""
    root = what or str(folder)
    folder = Path(folder)
    try:
        model = load_pretrained(folder, expected_type=MultiTaskEncoder.model_type)
    except CheckpointError as e:
        raise ValueError(f"{root}: {e}") from None
    model = model.to(device=device, dtype=dtype).eval().requires_grad_(False)

    @torch.inference_mode()
    def estimate(images: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(images, dtype=np.float32)).to(device, dtype)
        return model(x).float().cpu().numpy()

    try:
        perception = StatePerception(estimate, model.config.target_names, model.config.encoder.img_size,
                                     BINARY_ESTIMATES)
    except ValueError as e:
        raise ValueError(f"{root}: {e}") from None
    perception.model = model  # the module itself, for code that counts or exports it
    return perception


def load_run(run: str | os.PathLike[str] | None, kind: str = "hierarchy", seq_len: int | None = None,
             device: str = "auto", precision: str = "fp32", threads: int | None = None) -> LoadedRun:
    """Load the models a runtime policy needs from a run folder (``None``: the default).

    Args:
        run: the run folder, or ``None`` for :func:`default_run_dir`.
        kind: a runtime kind of the family table (:func:`ultrahit.models.families.runtime_kinds`):
            ``"hierarchy"`` (Stop Model + gate + corrector per stage) or ``"e2e"``.
        seq_len: the gate / corrector window ``T``; ``None``: the run's own (``run.json``
            preset ``seq_len``), else 5 (the paper's).
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        precision: ``fp32``, ``bf16`` or ``fp16`` (weights and activations; fp16 on CUDA only).
        threads: torch's CPU threads (process-wide ``torch.set_num_threads``; ``None``: as is).
    """
    runtime_folders(kind, 1)  # an unknown kind is refused before anything loads
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    dev = pick_device(device)
    if threads is not None:
        torch.set_num_threads(threads)
    # Weights decayed by training into float32 subnormals (and activations that reach them)
    # cost microcode on the CPU; flushing them to zero changes nothing a decision depends on.
    torch.set_flush_denormal(True)
    if precision == "fp16" and dev.type != "cuda":
        raise ValueError("precision fp16 needs a CUDA device (on a CPU use fp32 or bf16)")
    root = resolve_run(run)
    if is_ensemble(root):  # twin runs decided together: each member loaded as a run of its own
        return load_ensemble(root, lambda p: load_run(p, kind, seq_len, device, precision, None))  # type: ignore[return-value]
    if not any(root.glob(f"*/{PRETRAINED}/config.json")):
        raise RunFolderError(f"{root} is not a run folder: it holds no trained models (*/{PRETRAINED}/); "
                             f"write one with `ultrahit train --out {root}`")
    meta = read_run_json(root)
    T = window_length(kind, seq_len, meta)
    names = runtime_folders(kind, T)
    if "stop" in names and (root / "stop_s2" / PRETRAINED / "config.json").is_file():
        names["stop_s2"] = StopModel.model_type  # written by `ultrahit stop-refit --fine-tune-epochs`
    models = {n: _load(root, n, t) for n, t in names.items()}
    out = LoadedRun(root, T, read_source_size(root, list(names), meta), dev, PRECISIONS[precision],
                    runtime=read_runtime(root, meta))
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
