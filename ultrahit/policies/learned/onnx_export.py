"""Exporting a run folder's runtime networks to ONNX, for a policy that runs them on ONNX Runtime.

``ultrahit export-onnx [RUN]`` writes the run's export into the cache (:func:`~.onnx_runtime.export_dir`:
``.cache/onnx/NAME-HASH/`` at the repository root, or under ``$ULTRAHIT_CACHE``; the run folder
itself is never changed): one ``.onnx`` graph per runtime model (the
Stop Model(s), every gate and corrector, the E2E baseline), one per image encoder they read
(shared encoders once) and one for the perception, plus ``manifest.json``, which says what each
graph is, which encoder each model reads, and the SHA-256 of every checkpoint file it was made
from. :mod:`.onnx_runtime` loads the folder without torch and refuses an export whose
checkpoints have changed since (re-export), so what ONNX Runtime runs is always the run's own
weights.

Each graph is the module's own ``forward_features`` (or encoder / perception ``forward``) traced
by torch's TorchScript-based exporter, in float32 with a dynamic batch axis, on the CPU; the
fused inference path of ``nn.TransformerEncoderLayer`` has no ONNX form, so it is switched off
while tracing (the layers compute the same function either way). Every graph is checked against
its module on random inputs before the folder is replaced; the largest difference is recorded.
The export is derived data: ``make setup`` writes it for the shipped model, and it is not
committed.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ...models.encoders import BINARY_ESTIMATES
from .onnx_runtime import FORMAT, MANIFEST, export_dir, file_digests, model_folders, new_session
from .run import load_run
from .run_folder import PERCEPTION_DIR, PRETRAINED, RunFolderError, encoder_owner, resolve_run

__all__ = ["export_onnx"]

TOLERANCE = 1e-3  #: largest |ONNX Runtime - torch| on an output that the export accepts


class _StopNet(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, features: torch.Tensor, stage: torch.Tensor) -> torch.Tensor:
        return self.model.forward_features(features, stage)


class _E2ENet(_StopNet):
    def forward(self, features: torch.Tensor, stage: torch.Tensor) -> torch.Tensor:
        return self.model.forward_features(features, stage)[0]


class _HeadNet(_StopNet):
    def forward(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.model.forward_features(features, actions)


class _SingleHeadNet(_StopNet):
    """A ``T = 1`` head: its action history is empty, so the graph takes the features alone."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        empty = torch.zeros((features.shape[0], 0), dtype=torch.long, device=features.device)
        return self.model.forward_features(features, empty)


@contextlib.contextmanager
def _traceable() -> Iterator[None]:
    """No fused transformer kernels (they have no ONNX form) and no tracer chatter."""
    mha = torch.backends.mha
    was = mha.get_fastpath_enabled()
    mha.set_fastpath_enabled(False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        mha.set_fastpath_enabled(was)


def _export(net: nn.Module, inputs: dict[str, torch.Tensor], path: Path) -> float:
    """Trace ``net`` to ``path`` (dynamic batch) and return its largest difference with torch."""
    net = net.eval()
    names = list(inputs)
    args = tuple(inputs.values())
    with _traceable(), torch.inference_mode(False), torch.no_grad():
        torch.onnx.export(net, args, str(path), input_names=names, output_names=["output"], dynamo=False,
                          dynamic_axes={**{n: {0: "batch"} for n in names}, "output": {0: "batch"}})
        ref = net(*args).float().numpy()
    out = new_session(path, threads=1).run(None, {n: v.numpy() for n, v in inputs.items()})[0]
    diff = float(np.max(np.abs(out - ref))) if ref.size else 0.0
    if not diff <= TOLERANCE:
        raise RuntimeError(f"the ONNX graph {path.name} differs from its torch module by {diff:.3g} "
                           f"(more than {TOLERANCE}): not exported")
    return diff


def _runtime_kinds(root: Path, log: Callable[[str], None]) -> list[tuple[str, int]]:
    """Every (runtime kind, window length) the run folder holds all the models of."""
    kinds = []
    lengths = sorted({int(m.group(1)) for p in root.glob(f"gate_s1_T*/{PRETRAINED}/config.json")
                      if (m := re.fullmatch(r"gate_s1_T(\d+)", p.parent.parent.name))})
    has_stop = (root / "stop" / PRETRAINED / "config.json").is_file()
    for T in lengths:
        need = [f"{t}_s{s}_T{T}" for t in ("gate", "corrector") for s in (1, 2)]
        lacking = [n for n in need if not (root / n / PRETRAINED / "config.json").is_file()]
        if lacking or not has_stop:
            log(f"  T = {T} skipped: the run lacks {', '.join(lacking + ([] if has_stop else ['stop']))}")
        else:
            kinds.append(("hierarchy", T))
    if (root / "e2e" / PRETRAINED / "config.json").is_file():
        kinds.append(("e2e", 1))
    return kinds


def export_onnx(run: str | os.PathLike[str] | None = None, log: Callable[[str], None] = print) -> Path:
    """Export the run folder's runtime networks to its export folder (:func:`~.onnx_runtime.export_dir`)
    and return that folder.

    Args:
        run: the run folder (``None``: the shipped default model).
        log: where progress lines go.
    """
    root = resolve_run(run)
    from .ensemble import is_ensemble
    if is_ensemble(root):
        raise RunFolderError(f"{root} is an ensemble of runs: it runs on torch (the members' ONNX exports are not "
                             f"combined); export a member instead")
    kinds = _runtime_kinds(root, log)
    if not kinds:
        raise RunFolderError(f"{root} holds no runtime models to export (a gate_s1_T*/ or e2e/ "
                             f"{PRETRAINED}): write a run with `ultrahit train --out {root}`")
    t0 = time.perf_counter()
    # The checkpoints as they are before loading: a training that rewrites one meanwhile must
    # not leave an export that calls itself current.
    before = file_digests(root, model_folders(root))
    models: dict[str, nn.Module] = {}
    perception = None
    for kind, T in kinds:
        loaded = load_run(root, kind, T, device="cpu")
        models.update(loaded.modules)
        perception = perception or loaded.perception
    rng = torch.Generator().manual_seed(0)
    out = export_dir(root)
    tmp = out.with_name(out.name + ".tmp")
    tmp.parent.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    manifest: dict[str, Any] = {"format": FORMAT, "run": str(root.resolve()),
                                "exporter": f"torch {torch.__version__} (TorchScript-based)",
                                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "models": {}, "encoders": {},
                                "perception": None}
    folders: list[str] = []
    for name, m in sorted(models.items()):
        owner = encoder_owner(root, name, getattr(m.config, "encoder_ref", None))
        enc = m.encoder
        if owner not in manifest["encoders"]:
            entry = {"file": None, "img_size": int(enc.config.img_size), "privileged": bool(enc.privileged),
                     "feature_dim": int(enc.out_dim)}
            if not enc.privileged:  # a state "encoder" is never run: the policy hands it the features
                file = "encoder_" + owner.replace("/", "_").removesuffix(f"_{PRETRAINED}") + ".onnx"
                s = entry["img_size"]
                entry["file"] = file
                entry["max_abs_diff"] = _export(enc, {"frames": torch.rand(2, 1, s, s, generator=rng)}, tmp / file)
            manifest["encoders"][owner] = entry
            folders.append(owner)
        f = torch.randn(2, int(enc.out_dim), generator=rng)
        stage = torch.tensor([1, 2])
        if m.model_type == "causal_transformer_policy":
            T = int(m.config.seq_len)
            f = torch.randn(2, T, int(enc.out_dim), generator=rng)
            if T == 1:
                net, inputs = _SingleHeadNet(m), {"features": f}
            else:
                acts = torch.randint(0, 13, (2, T - 1), generator=rng)
                net, inputs = _HeadNet(m), {"features": f, "actions": acts}
        elif m.model_type == "e2e_single_frame":
            net, inputs = _E2ENet(m), {"features": f, "stage": stage}
        else:
            net, inputs = _StopNet(m), {"features": f, "stage": stage}
        diff = _export(net, inputs, tmp / f"{name}.onnx")
        manifest["models"][name] = {"file": f"{name}.onnx", "type": m.model_type, "encoder": owner,
                                    "inputs": list(inputs), "max_abs_diff": diff}
        folders.append(f"{name}/{PRETRAINED}")
        log(f"  {name}: {diff:.1e}")
    if perception is not None:
        pm = perception.model
        s = perception.img_size
        diff = _export(pm, {"frames": torch.rand(2, 1, s, s, generator=rng)}, tmp / "perception.onnx")
        manifest["perception"] = {"file": "perception.onnx", "img_size": s,
                                  "target_names": list(perception.target_names),
                                  "binary_targets": [t for t in perception.target_names if t in BINARY_ESTIMATES],
                                  "max_abs_diff": diff}
        folders.append(f"{PERCEPTION_DIR}/{PRETRAINED}")
        log(f"  {PERCEPTION_DIR}: {diff:.1e}")
    if file_digests(root, model_folders(root)) != before:
        shutil.rmtree(tmp, ignore_errors=True)
        raise RunFolderError(f"the checkpoints of {root} changed while they were exported: export again once "
                             f"nothing writes to the run")
    manifest["sources"] = file_digests(root, sorted(set(folders)))
    manifest["folders"] = model_folders(root)
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    old = out.with_name(out.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if out.exists():
        out.rename(old)
    tmp.rename(out)
    shutil.rmtree(old, ignore_errors=True)
    size = sum(p.stat().st_size for p in out.iterdir()) / 2**20
    log(f"exported {len(manifest['models'])} models, {sum(bool(e['file']) for e in manifest['encoders'].values())} "
        f"encoders{' and the perception' if perception is not None else ''} to {out} "
        f"({size:.0f} MB, {time.perf_counter() - t0:.1f} s)")
    return out
