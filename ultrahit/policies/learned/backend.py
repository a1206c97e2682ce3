"""Which runtime runs a learned policy's networks: torch on the run's checkpoints, or ONNX Runtime
on the run's ONNX export (``LearnedPolicyConfig.backend``).

Both loaders return the same :class:`~.run_folder.RuntimeModels`, so a policy decides alike on
either. ``auto`` takes ONNX Runtime where it can (a current export, onnxruntime installed, fp32,
a device that is not ``cuda``) and says nothing when it cannot, unless the export exists but is
stale: that is worth a warning, since the operator expected the smaller process.
"""
from __future__ import annotations

import logging
import os

from .run_folder import BACKENDS, RunFolderError, RuntimeModels, resolve_run

__all__ = ["choose_backend", "load_models"]

log = logging.getLogger(__name__)


def choose_backend(run: str | os.PathLike[str] | None, device: str = "auto",
                   precision: str = "fp32") -> tuple[str, str]:
    """What ``backend="auto"`` picks for this run, device and precision, and why."""
    from .onnx_runtime import export_dir, export_problem, onnxruntime_available

    if device not in ("auto", "cpu"):
        return "torch", f"device {device} (ONNX Runtime runs on the CPU here)"
    if precision != "fp32":
        return "torch", f"precision {precision} (the ONNX export is fp32)"
    if not onnxruntime_available():
        return "torch", "onnxruntime is not installed"
    root = resolve_run(run)
    problem = export_problem(root)
    if problem is not None:
        if export_dir(root).exists():
            log.warning("learned policy on torch: %s", problem)
        return "torch", problem
    return "onnx", f"the ONNX export of {root}"


def load_models(run: str | os.PathLike[str] | None, kind: str = "hierarchy", seq_len: int | None = None, *,
                device: str = "auto", precision: str = "fp32", threads: int | None = None,
                backend: str = "torch") -> RuntimeModels:
    """Load the models a runtime policy needs on ``backend`` (``torch``, ``onnx`` or ``auto``).

    ``onnx`` runs float32 on the CPU: asking for it with ``device="cuda"`` or another precision
    is an error (use ``torch`` there).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    auto = backend == "auto"
    if auto:
        backend, _ = choose_backend(run, device, precision)
    if backend == "onnx":
        if device not in ("auto", "cpu") or precision != "fp32":
            raise ValueError(f"backend onnx runs fp32 on the CPU; device {device!r} with precision {precision!r} "
                             f"needs backend torch")
        from .onnx_runtime import load_onnx_run
        try:
            return load_onnx_run(run, kind, seq_len, threads)
        except RunFolderError as e:
            if not auto:
                raise
            log.warning("learned policy on torch: %s", e)  # e.g. an export without this window length
    from .run import load_run
    return load_run(run, kind, seq_len, device, precision, threads)
