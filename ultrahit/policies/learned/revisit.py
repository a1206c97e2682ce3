"""Revisit: late in a stage-2 search, go back to the best view seen and stop there.

A sonographer who has not settled on the ICA view after a while returns to the best view they
passed and takes that one. The learned policy can do the same from what a real robot has: its
own probe pose (``obs["pose"]``, the arm's kinematics) and its own Stop Model's probability.
While stage 2 runs, :class:`Revisit` remembers the pose at which P(stop) was highest; once the
scan clock (``obs["time"]``) passes ``after_s`` without a stop, the policy steps back towards
that pose with its discrete probe motions, largest error first, and stops when it is there.

Why: replayed over 420 stage-2 traces of the shipped model on train subjects (``ultrahit
stop-refit``), 126 scans run to the timeout without the stage-2 stop firing; stopping at the
pose of their highest P(stop) instead passes the success test in 24 of them (13 with the
patient still, where the pose alone gives back the view), and no scan that the stop rule ends
earlier changes. The depth is left to the contact-force guard (the policy presses and eases to
keep the force band), so only the in-plane translations and the three rotations are steered.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from ...core.actions import ActionConfig

# Motions that move each steered component of the pose error (probe frame), as (positive, negative).
_STEER = (("forward", "back"), ("right", "left"), ("roll+", "roll-"), ("pitch+", "pitch-"), ("yaw+", "yaw-"))
ARRIVED_STEPS = 0.6  # every component within this fraction of one motion's step: the probe is back


def vec_to_pose(v: np.ndarray) -> np.ndarray:
    """(7,) position (m) + unit quaternion (w, x, y, z) -> 4x4 pose (the observation's ``pose``)."""
    v = np.asarray(v, dtype=float)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(v[[4, 5, 6, 3]]).as_matrix()  # scipy's order is (x, y, z, w)
    T[:3, 3] = v[:3]
    return T


def steps_to(current: np.ndarray, target: np.ndarray, steps: ActionConfig | None = None) -> np.ndarray:
    """The pose error from ``current`` to ``target`` (4x4, same frame) in the probe frame, in
    motion steps: (forward, right, roll, pitch, yaw)."""
    cfg = steps or ActionConfig()
    rel = np.linalg.inv(current) @ target
    rv = Rotation.from_matrix(rel[:3, :3]).as_rotvec()
    step_rad = math.radians(cfg.rotation_step_deg)
    return np.array([rel[0, 3] / cfg.translation_step_m, rel[1, 3] / cfg.translation_step_m,
                     rv[0] / step_rad, rv[1] / step_rad, rv[2] / step_rad])


class Revisit:
    """The best stage-2 view so far (pose and P(stop)) and the way back to it.

    Args:
        after_s: scan time (s, ``obs["time"]``) after which a stage 2 without a stop returns to
            the best view.
        max_steps: motions the return may take; then the policy stops where it is.
    """

    def __init__(self, after_s: float, max_steps: int = 80) -> None:
        self.after_s, self.max_steps = float(after_s), int(max_steps)
        self.reset()

    def reset(self) -> None:
        self.best_prob, self.best_pose = -1.0, None
        self.returning, self.taken = False, 0

    def note(self, prob: float, pose: np.ndarray | None) -> None:
        """A stage-2 decision's P(stop) at ``pose`` (ignored while returning, or without a pose)."""
        if pose is not None and not self.returning and prob > self.best_prob:
            self.best_prob, self.best_pose = prob, vec_to_pose(pose)

    def due(self, t: float | None) -> bool:
        """True once the return has begun, or the scan clock has passed ``after_s``."""
        if not self.returning and self.best_pose is not None and t is not None and t >= self.after_s:
            self.returning = True
        return self.returning

    def next_motion(self, pose: np.ndarray) -> str | None:
        """The motion that reduces the largest remaining error, or ``None`` when back (or out of steps)."""
        err = steps_to(vec_to_pose(pose), self.best_pose)
        i = int(np.argmax(np.abs(err)))
        if abs(err[i]) < ARRIVED_STEPS or self.taken >= self.max_steps:
            return None
        self.taken += 1
        return _STEER[i][0 if err[i] > 0 else 1]
