"""Neck shape and vessel centrelines built from ``SubjectParams`` (patient frame, metres).

The neck is a tube of constant radius around a slightly bent axis (the extended neck bulges
anteriorly); every structure is first built for a straight neck and then bent with the axis, so
depths below the skin stay as parameterised.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import THYROID_CARTILAGE_X_MM, SubjectParams, ijv_semi_axes_mm

MM = 1e-3
X_MID = 0.05  # x (m) where the bent neck axis peaks
X_RANGE = (-0.010, 0.170)  # scanned neck segment, clavicle (-1 cm) to below the mandible
STEP = 0.25 * MM  # centreline sampling


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass
class NeckShape:
    """Skin surface: a circle of ``radius`` around the axis ``(x, 0, axis_z(x))``."""

    radius: float
    curvature: float  # 1/m

    def axis_z(self, x: np.ndarray) -> np.ndarray:
        return -0.5 * self.curvature * (np.asarray(x) - X_MID) ** 2

    def axis_dz(self, x: np.ndarray) -> np.ndarray:
        return -self.curvature * (np.asarray(x) - X_MID)

    def polar(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(radial distance from the axis, angle from anterior toward +y) of each point."""
        dz = pts[..., 2] - self.axis_z(pts[..., 0])
        return np.hypot(pts[..., 1], dz), np.arctan2(pts[..., 1], dz)

    def signed_distance(self, pts: np.ndarray) -> np.ndarray:
        rho, _ = self.polar(np.asarray(pts, dtype=np.float64))
        return rho - self.radius

    def normal(self, pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts, dtype=np.float64)
        dz = pts[..., 2] - self.axis_z(pts[..., 0])
        rho = np.maximum(np.hypot(pts[..., 1], dz), 1e-9)
        n = np.stack([-dz / rho * self.axis_dz(pts[..., 0]), pts[..., 1] / rho, dz / rho], axis=-1)
        return _unit(n)

    def surface_point(self, x: float, angle: float) -> np.ndarray:
        """Skin point at height ``x`` and angle ``angle`` (rad, 0 anterior, +pi/2 right lateral)."""
        return np.array([x, self.radius * math.sin(angle),
                         float(self.axis_z(x)) + self.radius * math.cos(angle)])

    def capsules(self, n: int = 8) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """The skin as ``n`` capsules ``(p0, p1, radius)`` along the bent axis, for physics."""
        xs = np.linspace(X_RANGE[0] - 0.03, X_RANGE[1] + 0.02, n + 1)
        pts = np.stack([xs, np.zeros_like(xs), self.axis_z(xs)], axis=1)
        return [(pts[i].copy(), pts[i + 1].copy(), self.radius) for i in range(n)]


@dataclass
class Vessel:
    """A tube along a smooth 3-D centreline with a varying lumen radius."""

    name: str
    centerline: np.ndarray  # (M, 3) m
    radius: np.ndarray  # (M,) m, lumen radius
    wall: float  # wall thickness, m

    def __post_init__(self) -> None:
        seg = np.linalg.norm(np.diff(self.centerline, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def point_at(self, s: float) -> np.ndarray:
        """Centreline point at arclength ``s`` (m), clamped to the vessel."""
        return np.array([np.interp(s, self.s, self.centerline[:, k]) for k in range(3)])

    def radius_at(self, s: float) -> float:
        return float(np.interp(s, self.s, self.radius))

    def tangent_at(self, s: float, window: float = 2 * MM) -> np.ndarray:
        """Unit tangent at ``s`` from a central difference over ``window`` (m)."""
        a = self.point_at(max(s - window, 0.0))
        b = self.point_at(min(s + window, self.length))
        return _unit(b - a)


def _resample(points: np.ndarray, step: float = STEP) -> tuple[np.ndarray, np.ndarray]:
    """Uniform-arclength resampling; returns (points, original-parameter of each sample)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_new = np.arange(0.0, s[-1] + 1e-12, step)
    out = np.stack([np.interp(s_new, s, points[:, k]) for k in range(3)], axis=1)
    u = np.interp(s_new, s, np.linspace(0.0, 1.0, len(points)))
    return out, u


def _integrate(start: np.ndarray, dirs: np.ndarray, step: float) -> np.ndarray:
    return start + np.concatenate([[np.zeros(3)], np.cumsum(dirs[:-1] * step, axis=0)])


def _perp_basis(t: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``t``, the first closest to ``ref``."""
    e1 = ref - np.dot(ref, t) * t
    e1 = e1 / np.linalg.norm(e1)
    return e1, np.cross(t, e1)


class CarotidTree:
    """CCA (with bulb), ICA, ECA and IJV centrelines of one subject, plus landmarks."""

    def __init__(self, p: SubjectParams):
        self.p = p
        self.neck = NeckShape(p.neck_radius_mm * MM, p.neck_curvature_per_m)
        r0 = (p.neck_radius_mm - p.cca_depth_mm) * MM
        y0 = p.cca_lateral_offset_mm * MM
        self.cca_start = np.array([X_RANGE[0], y0, math.sqrt(r0 * r0 - y0 * y0)])
        self.cca_dir = _unit(np.array([1.0, math.tan(math.radians(p.cca_course_lateral_deg)),
                                       -math.tan(math.radians(p.cca_course_depth_deg))]))
        x_b = (THYROID_CARTILAGE_X_MM + p.bif_height_mm) * MM
        t_b = (x_b - X_RANGE[0]) / self.cca_dir[0]
        self._bif_straight = self.cca_start + t_b * self.cca_dir
        self.vessels = {v.name: v for v in (self._cca(t_b), self._ica(), self._eca(), self._ijv())}
        self.bifurcation = self.vessels["CCA"].centerline[-1].copy()

    # --- bending -------------------------------------------------------------------------
    def _bend(self, pts: np.ndarray) -> np.ndarray:
        out = pts.copy()
        out[:, 2] += self.neck.axis_z(pts[:, 0])
        return out

    # --- vessels -------------------------------------------------------------------------
    def _cca(self, t_b: float) -> Vessel:
        p = self.p
        ts = np.arange(0.0, t_b + 1e-12, STEP)
        pts = self.cca_start + ts[:, None] * self.cca_dir
        dist_to_bif = t_b - ts
        # The bulb swells over the last ~12 mm of the CCA (carotid sinus).
        w = _smoothstep((12 * MM - dist_to_bif) / (10 * MM))
        r = 0.5 * MM * ((1 - w) * p.cca_diameter_mm + w * p.bulb_diameter_mm)
        return Vessel("CCA", self._bend(pts), r, wall=0.9 * MM)

    def _takeoff_dir(self) -> np.ndarray:
        psi = math.radians(self.p.ica_takeoff_deg)
        w = math.cos(psi) * np.array([0.0, 1.0, 0.0]) - math.sin(psi) * np.array([0.0, 0.0, 1.0])
        return _unit(w - np.dot(w, self.cca_dir) * self.cca_dir)

    def _branch(self, sign: float, beta: float, bend: tuple[float, float], drift: float,
                length: float) -> np.ndarray:
        """Straight-neck centreline of a branch leaving the bifurcation."""
        w = sign * self._takeoff_dir()
        u0 = _unit(math.cos(beta) * self.cca_dir + math.sin(beta) * w)
        u1 = _unit(self.cca_dir + drift * w)
        s = np.arange(0.0, length, STEP)
        b = _smoothstep((s - bend[0]) / (bend[1] - bend[0]))[:, None]
        dirs = _unit((1 - b) * u0 + b * u1)
        return _integrate(self._bif_straight, dirs, STEP)

    def _ica(self) -> Vessel:
        p = self.p
        length = max(0.05, X_RANGE[1] - self._bif_straight[0])
        base = self._branch(+1.0, math.radians(0.45 * p.bif_angle_deg), (5 * MM, 25 * MM), 0.15,
                            length)
        s = np.arange(len(base)) * STEP
        t = _unit(np.gradient(base, axis=0))
        psi = math.radians(p.ica_tortuosity_dir_deg)
        amp = p.ica_tortuosity_amp_mm * MM
        s0 = p.ica_tortuosity_pos_mm * MM
        off = np.zeros_like(base)
        for i in range(len(base)):
            e1, e2 = _perp_basis(t[i], np.array([0.0, 1.0, 0.0]))
            e = math.cos(psi) * e1 - math.sin(psi) * e2
            if p.ica_tortuosity == "kink":
                # A sharp S-shaped angulation: a narrow Gaussian excursion.
                off[i] = amp * math.exp(-((s[i] - s0) / (4 * MM)) ** 2) * e
            elif p.ica_tortuosity == "coil":
                # One helical loop of radius amp around the course.
                L = 2.2 * math.pi * amp + 6 * MM
                th = 2 * math.pi * float(np.clip((s[i] - s0) / L, 0.0, 1.0))
                f = np.cross(t[i], e)
                off[i] = amp * ((1 - math.cos(th)) * e + math.sin(th) * f)
                # Advance less along the course inside the loop, so it closes on itself.
                off[i] -= t[i] * (amp * 0.9 * math.sin(th))
            else:
                # Mild C-shaped curvature distal to the bulb.
                off[i] = amp * math.sin(math.pi * float(np.clip((s[i] - 8 * MM) / 50e-3, 0, 1))) * e
        pts, _ = _resample(self._bend(base + off))
        s_new = np.arange(len(pts)) * STEP
        taper = _smoothstep(s_new / (15 * MM))
        r = 0.5 * MM * ((1 - taper) * p.bulb_diameter_mm + taper * p.ica_diameter_mm)
        return Vessel("ICA", pts, r, wall=0.8 * MM)

    def _eca(self) -> Vessel:
        p = self.p
        length = min(0.06, max(0.03, X_RANGE[1] - self._bif_straight[0]))
        base = self._branch(-1.0, math.radians(0.55 * p.bif_angle_deg), (4 * MM, 20 * MM), 0.10,
                            length)
        pts, _ = _resample(self._bend(base))
        s = np.arange(len(pts)) * STEP
        r = 0.5 * MM * p.eca_diameter_mm * (1.0 - 0.15 * s / max(s[-1], 1e-9))
        # The ECA origin shares the bulb: start wide, narrow within 5 mm.
        r = np.maximum(r, 0.5 * MM * p.bulb_diameter_mm * (1 - _smoothstep(s / (5 * MM))))
        return Vessel("ECA", pts, r, wall=0.7 * MM)

    def _ijv(self) -> Vessel:
        p = self.p
        x = np.arange(X_RANGE[0], X_RANGE[1], STEP)
        cca_y = self.cca_start[1] + (x - X_RANGE[0]) * self.cca_dir[1] / self.cca_dir[0]
        cca_z = self.cca_start[2] + (x - X_RANGE[0]) * self.cca_dir[2] / self.cca_dir[0]
        pts = np.stack([x, cca_y + p.ijv_lateral_mm * MM, cca_z + p.ijv_anterior_mm * MM], axis=1)
        a_w, a_h = ijv_semi_axes_mm(p.ijv_diameter_mm, p.ijv_aspect)
        r = np.full(len(x), math.sqrt(a_w * a_h) * MM)
        return Vessel("IJV", self._bend(pts), r, wall=0.4 * MM)

    @property
    def ijv_semi_axes(self) -> tuple[float, float]:
        a_w, a_h = ijv_semi_axes_mm(self.p.ijv_diameter_mm, self.p.ijv_aspect)
        return a_w * MM, a_h * MM
