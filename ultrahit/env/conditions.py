"""Start conditions and patient-motion schedules of a scan (the paper's robustness conditions).

- *good* start: probe roughly perpendicular to the skin, transverse, CCA near the image centre
  (the paper's controlled start for the comparison with baselines);
- *poor* start: CCA faint and near the image edge (probe shifted sideways and tilted);
- an explicit ``T_patient_probe``.

*Patient moved*: one moderate neck shift in each stage, at a random decision step.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..anatomy import Anatomy, transverse_view

MM = 1e-3
START_KINDS = ("good", "poor")


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def perturb_in_probe_frame(T: np.ndarray, shift_m: np.ndarray, rpy_rad: np.ndarray) -> np.ndarray:
    """Move a probe pose by a translation and roll/pitch/yaw expressed in its own frame."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + T[:3, :3] @ np.asarray(shift_m, dtype=float)
    R = (_rot(np.array([1.0, 0, 0]), rpy_rad[0]) @ _rot(np.array([0, 1.0, 0]), rpy_rad[1])
         @ _rot(np.array([0, 0, 1.0]), rpy_rad[2]))
    out[:3, :3] = T[:3, :3] @ R
    return out


@dataclass(frozen=True)
class StartConfig:
    """Where an operator roughly places the probe (mm / degrees)."""

    below_bifurcation_mm: tuple[float, float] = (25.0, 45.0)  # start this far caudal to the bifurcation
    min_x_mm: float = 8.0  # never start below this height (clavicle)
    good_lateral_sd_mm: float = 1.5
    good_tilt_sd_deg: float = 3.0
    good_yaw_sd_deg: float = 4.0
    poor_lateral_mm: tuple[float, float] = (10.0, 14.0)  # |shift| that puts the CCA near the edge
    poor_tilt_deg: tuple[float, float] = (8.0, 14.0)  # tilt that makes the CCA faint


def start_pose(anat: Anatomy, kind: str, rng: np.random.Generator, cfg: StartConfig = StartConfig()) -> np.ndarray:
    """``T_patient_probe`` of a start condition (probe face on the skin, before pressing)."""
    if kind not in START_KINDS:
        raise ValueError(f"unknown start condition {kind!r}; choose one of {list(START_KINDS)} or give a 4x4 pose")
    cca = anat.vessels["CCA"]
    x_b = anat.bifurcation[0]
    x_s = max(x_b - rng.uniform(*cfg.below_bifurcation_mm) * MM, cfg.min_x_mm * MM)
    s = float(np.interp(x_s, cca.centerline[:, 0], cca.s))
    T = transverse_view(anat, cca.point_at(s))
    if kind == "good":
        shift = np.array([0.0, rng.normal(0, cfg.good_lateral_sd_mm) * MM, 0.0])
        rpy = np.radians([rng.normal(0, cfg.good_tilt_sd_deg), rng.normal(0, cfg.good_tilt_sd_deg),
                          rng.normal(0, cfg.good_yaw_sd_deg)])
    else:
        side = rng.choice([-1.0, 1.0])
        shift = np.array([0.0, side * rng.uniform(*cfg.poor_lateral_mm) * MM, 0.0])
        tilt = rng.uniform(*cfg.poor_tilt_deg) * rng.choice([-1.0, 1.0])
        rpy = np.radians([rng.normal(0, 3.0), tilt, rng.normal(0, 6.0)])
    T = perturb_in_probe_frame(T, shift, rpy)
    return _onto_skin(anat, T)


def _onto_skin(anat: Anatomy, T: np.ndarray) -> np.ndarray:
    """Slide a pose along its beam axis so the face centre touches the skin."""
    out = T.copy()
    for _ in range(4):  # the beam may be tilted against the normal: iterate to the surface
        d = float(anat.skin_signed_distance(out[:3, 3])[0])
        out[:3, 3] = out[:3, 3] + out[:3, 2] * d
    return out


@dataclass
class MotionEvent:
    """A rigid neck motion in the patient frame, applied over ``duration_s``.

    Triggered ``after_steps`` decisions into ``stage``. Rotation is about the patient axes
    through the neck point ``pivot_m`` (roughly the head turning and the neck sliding).
    """

    stage: int
    after_steps: int
    shift_mm: tuple[float, float, float]
    rotate_deg: tuple[float, float, float]
    pivot_m: tuple[float, float, float] = (0.06, 0.0, 0.0)
    duration_s: float = 1.0

    def transform(self, fraction: float = 1.0) -> np.ndarray:
        """Patient-frame displacement (4x4) after ``fraction`` of the motion."""
        f = float(np.clip(fraction, 0.0, 1.0))
        r = np.radians(self.rotate_deg) * f
        R = _rot(np.array([1.0, 0, 0]), r[0]) @ _rot(np.array([0, 1.0, 0]), r[1]) @ _rot(np.array([0, 0, 1.0]), r[2])
        c = np.asarray(self.pivot_m)
        D = np.eye(4)
        D[:3, :3] = R
        D[:3, 3] = c - R @ c + np.asarray(self.shift_mm) * MM * f
        return D


@dataclass
class MotionSchedule:
    """Patient motions of one scan (empty = patient still)."""

    events: list[MotionEvent] = field(default_factory=list)

    @classmethod
    def still(cls) -> "MotionSchedule":
        return cls([])

    @classmethod
    def moderate(cls, rng: np.random.Generator) -> "MotionSchedule":
        """One moderate neck shift in each stage (paper: 'patient moved')."""
        evs = []
        for stage, steps in ((1, (6, 18)), (2, (4, 14))):
            d = rng.normal(size=3) * np.array([0.6, 1.0, 0.5])
            d = d / np.linalg.norm(d) * rng.uniform(4.0, 8.0)
            rot = (rng.uniform(-6, 6), rng.uniform(-2, 2), rng.uniform(-4, 4))
            evs.append(MotionEvent(stage, int(rng.integers(*steps)), tuple(np.round(d, 3)),
                                   tuple(np.round(rot, 3))))
        return cls(evs)

    def to_json(self) -> str:
        return json.dumps([asdict(e) for e in self.events])

    @classmethod
    def from_json(cls, text: str) -> "MotionSchedule":
        try:
            items = json.loads(text)
            return cls([MotionEvent(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in e.items()})
                        for e in items])
        except (json.JSONDecodeError, TypeError) as e:
            raise ValueError(f"bad motion schedule JSON: {e}") from None
