"""How a learned policy is loaded and decides: :class:`LearnedPolicyConfig` and the tuned
defaults of its runtime guards (force band, loop escape, stage-2 stop threshold, revisit).

The configuration is plain data with its own range checks and imports no torch, so code that
only validates or records the options (``ultrahit table1 --option``, a report folder's
settings) need not load the model stack; the policies that use it are in :mod:`.learned`,
which re-exports every name defined here.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from .run_folder import BACKENDS

FORCE_BAND_N = (2.0, 6.5)  # the expert's comfortable contact-force band (N), kept by the force guard
FORCE_STEP_N = 0.7  # contact force change of one 1 mm press or ease on the simulated neck (~0.65 N)
LOOP_WINDOW = 6  # motions inspected by the loop escape (the evaluation's motion loop is 3 reversals)
STOP_THRESHOLD_S2 = 0.3  # the stage-2 Stop Model threshold (chosen on val closed loop)
LOOP_ESCAPE_STEPS = 6  # decisions the dithering axis stays suppressed
REVISIT_AFTER_S = 120.0  # scan time after which a stage 2 without a stop returns to its best view
REVISIT_MAX_STEPS = 80  # motions the return may take


@dataclass(frozen=True)
class LearnedPolicyConfig:
    """How a learned policy is loaded and decides. What each guard's default was chosen on, with
    its closed-loop figures, is docs/experiments/runtime-guards.md.

    Attributes:
        run: run folder written by ``ultrahit train`` (``None``: the shipped default,
            ``models/ultrahit-cpu/`` or ``$ULTRAHIT_MODEL``).
        seq_len: window ``T`` of the gate and corrector (``None``: the run's, else 5).
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        threads: CPU threads for inference (torch: process-wide ``torch.set_num_threads``,
            ``None`` leaves it as it is; ONNX Runtime: each session's, ``None`` its default). 1
            by default: the console runs inference beside the 1 kHz simulation thread, and one
            decision is cheap on one core.
        precision: ``fp32``, ``bf16`` or ``fp16`` (CUDA only).
        backend: what runs the networks: ``torch`` (the run's checkpoints), ``onnx`` (the run's
            ONNX export, ``ultrahit export-onnx``, on ONNX Runtime's CPU provider, without
            importing torch: ~600 MB less resident memory) or ``auto`` (``onnx`` where the run
            has a current export, onnxruntime is installed, the precision is fp32 and the device
            is not ``cuda``; else ``torch``). Both decide alike: on the shipped model their
            logits agree to ~1e-5 (the export refuses a graph off by more than 1e-3;
            ``tests/policies/test_learned_onnx.py``). The console uses ``auto``.
        stop_threshold: stop when the Stop Model's probability reaches it (0.5 = its argmax).
        stop_threshold_s2: the same in stage 2 (``None``: ``stop_threshold``). The stage-2 stop
            decides Final-ICA, and a Stop Model trained on expert scans is under-confident on
            the good views a policy reaches its own way; the default is chosen on val subjects
            closed loop (docs/experiments/runtime-guards.md).
        stop_consecutive_s2: in stage 2, stop only once the Stop Model's probability has reached
            its threshold on this many decisions in a row (force-guard decisions, where the Stop
            Model is not asked, neither count nor break the run). 1: the paper's single-frame stop.
            ``None`` (default): the run's own (``run.json`` ``runtime``, where ``ultrahit
            stop-refit`` records the value it chose with its head), else 1.
        gate_threshold: corrective when the gate's probability reaches it (0.5 = its argmax).
        top_k: corrector actions reported for display.
        evaluate_all: run every head at every decision (the gate and corrector even when the
            Stop Model stops, the corrector even on routine steps) so the console can always
            show them; the decision is the same, only slower.
        force_band_n: contact-force guard. When the probe's axial force read by the wrist F/T
            sensor (``-obs["force_torque"][2]``, a sensor the real robot has) leaves this band,
            the policy presses (``down``) or eases (``up``) one step before anything else,
            which is what the expert's demonstrations do. The B-mode image barely shows the
            force, so a model that must infer it from the image answers such states at random
            (up/down oscillations until the timeout). Within the band, a learned
            press (ease) less than one step below the top (above the bottom) is vetoed in favour
            of the model's next choice. ``None``: the paper's image-only policy.
        reversal_margin: direction-reversal hysteresis of the Adaptive Corrector: a motion that
            undoes the previous one is taken only when the corrector prefers it to repeating
            that motion by at least this probability margin. ``None`` (default): the paper's
            plain argmax (on val subjects the hysteresis only widened the loops).
        loop_escape_steps: motion-loop escape. When the stage's last ``LOOP_WINDOW`` motions
            all lie on one axis and reverse at least twice (Pitch+/Pitch-/Pitch+...: the
            corrector cannot tell the sign of an error the image shows symmetrically, such as
            a tilt in the transverse view or an off-plane offset in the longitudinal one), the
            corrector's choices on that axis are replaced by the routine action for this many
            decisions (routing to the corrector's best off-axis action instead did worse).
            ``None``: off (the paper).
        revisit_after_s: return to the best view (:mod:`.revisit`). Once this many
            seconds of scan time (``obs["time"]``, counted from the policy's first observation
            of the scan) have passed in stage 2 without a stop, the ``ultrahit`` policies steer
            the probe back to the pose (``obs["pose"]``, the arm's own kinematics) at which the
            stage-2 Stop Model's probability was highest and stop there, about 60 s before the
            environment's 180 s timeout. ``None``: off (the paper).
        revisit_max_steps: motions the return may take; then the policy stops where it is.
        settle_max_steps: when the stage-2 stop rule fires, first search the neighbouring
            views for a higher P(stop) with at most this many probe motions
            (:mod:`.settle`). ``None`` (default): off, since closed loop it loses more good views
            than it gains near misses.
        settle_margin: the rise of P(stop) a settle motion must bring to be kept.
    """

    run: str | os.PathLike[str] | None = None
    seq_len: int | None = None
    device: str = "auto"
    threads: int | None = 1
    precision: str = "fp32"
    backend: str = "torch"
    stop_threshold: float = 0.5
    stop_threshold_s2: float | None = STOP_THRESHOLD_S2
    stop_consecutive_s2: int | None = None
    gate_threshold: float = 0.5
    top_k: int = 3
    evaluate_all: bool = False
    force_band_n: tuple[float, float] | None = FORCE_BAND_N
    reversal_margin: float | None = None
    loop_escape_steps: int | None = LOOP_ESCAPE_STEPS
    revisit_after_s: float | None = REVISIT_AFTER_S
    revisit_max_steps: int = REVISIT_MAX_STEPS
    settle_max_steps: int | None = None
    settle_margin: float = 0.0

    def __post_init__(self) -> None:
        if self.force_band_n is not None:
            lo, hi = self.force_band_n
            if not 0.0 <= lo < hi <= 12.0:
                raise ValueError("force_band_n must be (low, high) N with 0 <= low < high <= 12, "
                                 f"got {self.force_band_n!r}")
        for name in ("stop_threshold", "stop_threshold_s2", "gate_threshold"):
            v = getattr(self, name)
            if v is None and name == "stop_threshold_s2":
                continue
            if not 0.0 < v <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {v!r}")
        if self.reversal_margin is not None and not 0.0 <= self.reversal_margin < 1.0:
            raise ValueError(f"reversal_margin must be in [0, 1) (or None), got {self.reversal_margin!r}")
        if self.loop_escape_steps is not None and not 1 <= self.loop_escape_steps <= 50:
            raise ValueError(f"loop_escape_steps must be in 1..50 (or None), got {self.loop_escape_steps!r}")
        r = self.revisit_after_s
        if r is not None and not (isinstance(r, (int, float)) and not isinstance(r, bool) and 0.0 < r <= 3600.0):
            raise ValueError(f"revisit_after_s must be seconds in (0, 3600] (or None: off), got {r!r}")
        m = self.revisit_max_steps
        if not isinstance(m, int) or isinstance(m, bool) or not 1 <= m <= 500:
            raise ValueError(f"revisit_max_steps must be an integer in 1..500, got {m!r}")
        n = self.settle_max_steps
        if n is not None and (not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= 100):
            raise ValueError(f"settle_max_steps must be an integer in 1..100 (or None: off), got {n!r}")
        if not 0.0 <= self.settle_margin < 1.0:
            raise ValueError(f"settle_margin must be in [0, 1), got {self.settle_margin!r}")
        k = self.stop_consecutive_s2
        if k is not None and (not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= 10):
            raise ValueError(f"stop_consecutive_s2 must be an integer in 1..10 (or None: the run's), got {k!r}")
        if not 1 <= self.top_k <= 12:
            raise ValueError(f"top_k must be in 1..12, got {self.top_k!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be at least 1 (or None), got {self.threads!r}")

    def decision_options(self) -> dict[str, Any]:
        """The fields that change what the policy decides (not where or how fast it runs): a
        Table-I folder records them, so scans of differently configured policies never mix."""
        settle = {} if self.settle_max_steps is None else {  # only when on: older folders stay resumable
            "settle_max_steps": self.settle_max_steps, "settle_margin": self.settle_margin}
        # The backend only where it is not torch: older folders (all torch) stay resumable.
        backend = {} if self.backend == "torch" else {"backend": self.backend}
        return {**settle, **backend, "seq_len": self.seq_len, "precision": self.precision,
                "stop_threshold": self.stop_threshold,
                "stop_threshold_s2": self.stop_threshold_s2, "stop_consecutive_s2": self.stop_consecutive_s2,
                "gate_threshold": self.gate_threshold,
                "force_band_n": None if self.force_band_n is None else list(self.force_band_n),
                "reversal_margin": self.reversal_margin, "loop_escape_steps": self.loop_escape_steps,
                "revisit_after_s": self.revisit_after_s, "revisit_max_steps": self.revisit_max_steps}
