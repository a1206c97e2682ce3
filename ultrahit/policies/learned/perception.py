"""Perception for a run whose heads were trained on the expert's state: the state estimated from
the image, so the hierarchy the decision-ceiling recipe trains can scan without the simulator.

A run folder may hold, beside heads trained with ``--preset state``, a ``perception/`` folder:
an image encoder pre-trained by ``ultrahit pretrain`` with its multi-task head (a
:class:`~ultrahit.models.pretrain.MultiTaskEncoder`), which estimates the expert's state features
(``state:*`` targets) from one frame. At every decision :class:`StatePerception` builds the
feature vector those heads were trained on (:data:`~ultrahit.data.schema.EXPERT_STATE_FEATURES`)
from what a real robot has:

* ``force``: the wrist F/T sensor's axial force (measured, not estimated), scaled as the rule
  scales it;
* ``stage_steps``: the policy's own count of decisions in the current stage;
* ``s2_focus_known``: whether the policy is in stage 2 (the expert's focus gains exist there only);
* every other feature: the encoder's estimate from the image (0/1 targets as probabilities).

The policy that runs it is the ordinary image policy (``ultrahit``): it reads the image, the
force and its own clock, never the simulator's state. ``ultrahit compose`` writes such a folder.

This module imports no torch: the estimator is any function from preprocessed frames to the
encoder's raw outputs, a torch module's (:func:`~.run.load_perception`) or an ONNX Runtime
session's (:mod:`.onnx_runtime`).
"""
from __future__ import annotations

from collections.abc import Callable, Collection, Sequence

import numpy as np

from ...data.schema import EXPERT_STATE_FEATURES
from ..expert_rule import RuleConfig
from .history import preprocess
from .run_folder import PERCEPTION_DIR

__all__ = ["MEASURED_FEATURES", "PERCEPTION_DIR", "StatePerception", "missing_state_targets"]

#: Features taken from the robot itself rather than estimated from the image.
MEASURED_FEATURES = ("force", "stage_steps", "s2_focus_known")


def missing_state_targets(target_names: tuple[str, ...] | list[str]) -> list[str]:
    """The ``state:*`` targets a perception encoder must estimate and ``target_names`` lacks."""
    return [f"state:{f}" for f in EXPERT_STATE_FEATURES
            if f not in MEASURED_FEATURES and f"state:{f}" not in target_names]


class StatePerception:
    """One frame (+ force, stage, step count) -> the ``EXPERT_STATE_FEATURES`` vector ``[22]``.

    Args:
        estimate: preprocessed frames ``float32 [N, 1, S, S]`` -> the encoder's raw outputs
            ``[N, n_targets]`` (logits for 0/1 targets).
        target_names: the encoder's targets, in its output order; they must include
            ``state:NAME`` for every estimated feature (all but :data:`MEASURED_FEATURES`).
        img_size: the encoder's input size ``S``.
        binary_targets: the targets that are 0/1 (their logits become probabilities).
        rule: the rule whose scaling the features use (force band, stage-2 step budget).
    """

    def __init__(self, estimate: Callable[[np.ndarray], np.ndarray], target_names: Sequence[str], img_size: int,
                 binary_targets: Collection[str], rule: RuleConfig = RuleConfig()) -> None:
        names = tuple(target_names)
        missing = missing_state_targets(names)
        if missing:
            raise ValueError(f"a perception encoder must estimate every state feature; this one lacks "
                             f"{', '.join(missing)}")
        self._estimate = estimate
        self.target_names = names
        self.img_size = int(img_size)
        self.rule = rule
        # Column of each feature in the encoder's output (-1: measured), and which are logits.
        self._cols = np.array([-1 if f in MEASURED_FEATURES else names.index(f"state:{f}")
                               for f in EXPERT_STATE_FEATURES])
        self._binary = np.array([f"state:{f}" in binary_targets for f in EXPERT_STATE_FEATURES])
        self._idx = {f: i for i, f in enumerate(EXPERT_STATE_FEATURES)}

    def estimates(self, image: np.ndarray) -> np.ndarray:
        """The encoder's raw outputs for one frame ``[n_targets]`` (logits for 0/1 targets)."""
        return np.asarray(self._estimate(preprocess(image, self.img_size)), dtype=np.float32)[0]

    def batch_features(self, images: np.ndarray, measured: np.ndarray) -> np.ndarray:
        """State features of a batch of frames ``images`` ``[N, 1, S, S]`` (preprocessed as
        :func:`~ultrahit.policies.learned.history.preprocess` does; an array or a CPU tensor):
        the estimated columns from the encoder, the measured ones (force, stage steps, stage)
        from ``measured`` ``[N, F]``, which holds what the robot knows at run time; for offline
        evaluation on a dataset."""
        raw = np.asarray(self._estimate(np.ascontiguousarray(np.asarray(images, dtype=np.float32))), dtype=np.float32)
        out = np.array(measured, dtype=np.float64, copy=True)
        self._put_estimates(raw, out)
        return out.astype(np.float32)

    def _put_estimates(self, raw: np.ndarray, out: np.ndarray) -> None:
        """Write the encoder's raw outputs ``[N, n_targets]`` into the estimated columns of the
        state features ``out`` ``[N, F]`` (probabilities where the target is 0/1)."""
        est = self._cols >= 0
        vals = raw[:, self._cols[est]].astype(np.float64)
        bin_ = self._binary[est]
        vals[:, bin_] = 1.0 / (1.0 + np.exp(-vals[:, bin_]))
        out[:, est] = vals

    def features(self, image: np.ndarray, force_n: float | None, stage: int, stage_steps: int) -> np.ndarray:
        """The state features of this frame (float32, ``EXPERT_STATE_FEATURES`` order).

        Args:
            image: the B-mode frame (``uint8`` ``H x W``).
            force_n: the axial contact force from the F/T sensor (``None``: the band's middle).
            stage: the policy's current stage (1 or 2).
            stage_steps: decisions taken in this stage, this one included.
        """
        rows = np.zeros((1, len(EXPERT_STATE_FEATURES)), dtype=np.float64)
        self._put_estimates(self.estimates(image)[None], rows)
        out = rows[0]
        lo, hi = self.rule.force_band_n
        f = (lo + hi) / 2 if force_n is None else float(force_n)
        out[self._idx["force"]] = (f - (lo + hi) / 2) / ((hi - lo) / 2)
        out[self._idx["stage_steps"]] = stage_steps / self.rule.max_stage2_steps
        out[self._idx["s2_focus_known"]] = float(stage == 2)
        return out.astype(np.float32)
