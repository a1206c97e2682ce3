"""Probe poses on the simulated neck and rotation helpers, shared by the robot tests."""
from __future__ import annotations

import math

import numpy as np

from ultrahit.robot import default_T_world_patient

NECK = [((-0.02, 0.0, 0.0), (0.14, 0.0, 0.0), 0.06)]  # straight test neck along patient x
F_BAR = 10.0
FORCE_TOL = 1.0  # N, on top of f_bar in steady state


def skin_pose(x_p: float = 0.06, angle_deg: float = 45.0, lift_m: float = 0.0) -> np.ndarray:
    """Transverse probe pose (world) on the right anterolateral skin, ``lift_m`` above it."""
    a = math.radians(angle_deg)
    n = np.array([0.0, math.cos(a), math.sin(a)])  # outward skin normal in P
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[1.0, 0.0, 0.0], np.cross(-n, [1.0, 0.0, 0.0]), -n])
    T[:3, 3] = np.array([x_p, 0.0, 0.0]) + n * (0.06 + lift_m)
    return default_T_world_patient() @ T


def rot(axis: tuple[float, float, float], deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def along_beam(T: np.ndarray, d: float) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += T[:3, 2] * d
    return out
