"""Neck shape and vessel centrelines built from ``SubjectParams`` (patient frame, metres).

The neck is a tube of constant radius around a slightly bent axis (the extended neck bulges
anteriorly); every structure is first built for a straight neck and then bent with the axis, so
depths below the skin stay as parameterised.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import CCA_WALL_MM, IJV_WALL_MM, THYROID_CARTILAGE_X_MM, SubjectParams, ijv_semi_axes_mm

MM = 1e-3
X_MID = 0.05  # x (m) where the bent neck axis peaks
X_RANGE = (-0.010, 0.170)  # scanned neck segment, clavicle (-1 cm) to below the mandible
STEP = 0.25 * MM  # centreline sampling


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


# --- tortuosity shapes -------------------------------------------------------------------
# Kinks and coils are built as curvature profiles along the ICA (the tangent turns in one
# plane), so the centreline is smooth by construction and its tightest bend is bounded.
MIN_BEND_RADIUS = 3.5 * MM  # tightest centreline bend: about the ICA's outer radius
_RAMP = 0.15  # each trapezoidal curvature pulse ramps up and down over 15 % of its length
KINK_ANGLE_DEG = 60.0  # each limb leaves the course by 60 deg: the apex angle is acute (60 deg)


def _turn(s: np.ndarray, start: float, width: float, angle: float) -> np.ndarray:
    """Tangent angle of one curvature pulse: 0 before ``start``, ``angle`` after ``start +
    width``, with a trapezoidal curvature (peak = angle / (0.85 width)) in between."""
    u = np.clip((np.asarray(s) - start) / width, 0.0, 1.0)
    a = _RAMP
    # Integral of the unit-area trapezoid with ramps of length a on both sides.
    h = 1.0 / (1.0 - a)
    up = 0.5 * h * u * u / a
    mid = h * (0.5 * a + (u - a))
    down = 1.0 - 0.5 * h * (1.0 - u) ** 2 / a
    g = np.where(u < a, up, np.where(u <= 1.0 - a, mid, down))
    return angle * g


def _pulse_width(angle: float) -> float:
    """Length over which a turn of ``angle`` rad keeps the bend radius >= MIN_BEND_RADIUS."""
    return abs(angle) * MIN_BEND_RADIUS / (1.0 - _RAMP)


def kink_angle(s: np.ndarray, apex: float, offset: float) -> np.ndarray:
    """Tangent angle (rad) along ``s`` of a kink whose apex at arclength ``apex`` lies
    ``offset`` (m) to the side of the course: out by 60 deg, an acute turn back by 120 deg at
    the apex, in again by 60 deg (a V-shaped angulation with rounded corners)."""
    beta = math.radians(KINK_ANGLE_DEG)
    w1, w2 = _pulse_width(beta), _pulse_width(2 * beta)
    limb = max(offset / math.sin(beta) - 0.5 * (w1 + w2), 0.0)
    if limb == 0.0:  # a small kink: a shallower angulation with the same rounded corners
        beta *= min(1.0, offset / (math.sin(beta) * 0.5 * (w1 + w2)))
        w1, w2 = _pulse_width(beta), _pulse_width(2 * beta)
    a0 = apex - 0.5 * w2 - limb - w1
    return (_turn(s, a0, w1, beta) + _turn(s, apex - 0.5 * w2, w2, -2 * beta)
            + _turn(s, apex + 0.5 * w2 + limb, w1, beta))


def coil_length(radius: float) -> float:
    """Arclength (m) of a coil's 360-degree loop of mean radius ``radius``."""
    return 2.0 * math.pi * max(radius, MIN_BEND_RADIUS * (1.0 - _RAMP))


def coil_angle(s: np.ndarray, start: float, radius: float) -> np.ndarray:
    """Tangent angle (rad) of a compact 360-degree loop starting at arclength ``start``."""
    return _turn(s, start, coil_length(radius), 2.0 * math.pi)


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


def carotid_frame(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local frame at straight-neck points (N, 3): ``er`` radial from the neck axis (toward
    the skin above the point, i.e. anterior for the probe over it), ``et`` around the neck
    toward lateral/posterior (the patient's lateral on the anterolateral approach)."""
    yz = pts[:, 1:] / np.linalg.norm(pts[:, 1:], axis=1, keepdims=True)
    zero = np.zeros(len(pts))
    er = np.stack([zero, yz[:, 0], yz[:, 1]], axis=1)
    et = np.stack([zero, yz[:, 1], -yz[:, 0]], axis=1)
    return er, et


class CarotidTree:
    """CCA (with bulb), ICA, ECA and IJV centrelines of one subject, plus landmarks."""

    def __init__(self, p: SubjectParams):
        self.p = p
        self.neck = NeckShape(p.neck_radius_mm * MM, p.neck_curvature_per_m)
        self._r0 = (p.neck_radius_mm - p.cca_depth_mm) * MM
        self._th0 = math.asin(p.cca_lateral_offset_mm / (p.neck_radius_mm - p.cca_depth_mm))
        self.cca_start = self.cca_at(np.array([X_RANGE[0]]))[0]
        x_b = (THYROID_CARTILAGE_X_MM + p.bif_height_mm) * MM
        self._x_b = x_b
        self._bif_straight = self.cca_at(np.array([x_b]))[0]
        self.cca_dir = _unit(self._bif_straight - self.cca_at(np.array([x_b - 1 * MM]))[0])
        self.vessels = {v.name: v for v in (self._cca(), self._ica(), self._eca(), self._ijv())}
        self.bifurcation = self.vessels["CCA"].centerline[-1].copy()

    def cca_at(self, x: np.ndarray) -> np.ndarray:
        """Straight-neck CCA centreline points (N, 3) at heights ``x``. The course angles act
        in the local carotid frame: the lateral angle carries the artery around the neck at
        constant depth, the depth angle carries it deeper (so neither lifts it out of the skin
        as a straight line across the neck's curve would)."""
        p = self.p
        u = np.asarray(x, dtype=np.float64) - X_RANGE[0]
        rr = self._r0 - math.tan(math.radians(p.cca_course_depth_deg)) * u
        th = self._th0 + math.tan(math.radians(p.cca_course_lateral_deg)) * u / self._r0
        return np.stack([u + X_RANGE[0], rr * np.sin(th), rr * np.cos(th)], axis=1)

    # --- bending -------------------------------------------------------------------------
    def _bend(self, pts: np.ndarray) -> np.ndarray:
        out = pts.copy()
        out[:, 2] += self.neck.axis_z(pts[:, 0])
        return out

    # --- vessels -------------------------------------------------------------------------
    def _cca(self) -> Vessel:
        p = self.p
        xs = np.arange(X_RANGE[0], self._x_b + 1e-12, 0.5 * STEP)
        pts, _ = _resample(self.cca_at(np.append(xs, self._x_b)))
        pts = np.vstack([pts[:-1], self._bif_straight]) if np.linalg.norm(pts[-1] - self._bif_straight) > 1e-9 else pts
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        dist_to_bif = s[-1] - s
        # The bulb swells over the last ~12 mm of the CCA (carotid sinus).
        w = _smoothstep((12 * MM - dist_to_bif) / (10 * MM))
        r = 0.5 * MM * ((1 - w) * p.cca_diameter_mm + w * p.bulb_diameter_mm)
        return Vessel("CCA", self._bend(pts), r, wall=CCA_WALL_MM * MM)

    def _takeoff_dir(self) -> np.ndarray:
        psi = math.radians(self.p.ica_takeoff_deg)
        w = math.cos(psi) * np.array([0.0, 1.0, 0.0]) - math.sin(psi) * np.array([0.0, 0.0, 1.0])
        return _unit(w - np.dot(w, self.cca_dir) * self.cca_dir)

    def _branch_dirs(self, sign: float, beta: float, bend: tuple[float, float], drift: float,
                     length: float) -> np.ndarray:
        """Unit tangents (straight neck) of a branch leaving the bifurcation, one per STEP."""
        w = sign * self._takeoff_dir()
        u0 = _unit(math.cos(beta) * self.cca_dir + math.sin(beta) * w)
        u1 = _unit(self.cca_dir + drift * w)
        s = np.arange(0.0, length, STEP)
        b = _smoothstep((s - bend[0]) / (bend[1] - bend[0]))[:, None]
        return _unit((1 - b) * u0 + b * u1)

    def _ica_base_dirs(self, length: float) -> np.ndarray:
        return self._branch_dirs(+1.0, math.radians(0.45 * self.p.bif_angle_deg), (5 * MM, 25 * MM),
                                 0.15, length)

    def _ica_e(self, t: np.ndarray) -> np.ndarray:
        """Unit vectors (N, 3) perpendicular to the tangents ``t`` in the tortuosity direction
        (angle from the lateral-most perpendicular, ``_perp_basis`` with ref +y, vectorised)."""
        psi = math.radians(self.p.ica_tortuosity_dir_deg)
        ref = np.array([0.0, 1.0, 0.0])
        e1 = ref - (t @ ref)[:, None] * t
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(t, e1)
        return math.cos(psi) * e1 - math.sin(psi) * e2

    def ica_base(self) -> np.ndarray:
        """Straight-neck centreline of the ICA's course without kink or coil (the mild C-curve
        of an untortuous ICA included): what the jugular vein and the transverse processes
        follow above the bifurcation."""
        if not hasattr(self, "_ica_base"):
            p = self.p
            length = max(0.05, X_RANGE[1] - self._bif_straight[0]) + 0.02
            t = self._ica_base_dirs(length)
            pts = _integrate(self._bif_straight, t, STEP)
            if p.ica_tortuosity == "none":
                # Mild C-shaped curvature distal to the bulb: a smooth sideways excursion.
                s = np.arange(len(t)) * STEP
                amp = p.ica_tortuosity_amp_mm * MM
                pts = pts + amp * np.sin(math.pi * np.clip((s - 8 * MM) / 50e-3, 0, 1))[:, None] * self._ica_e(t)
            self._ica_base = pts
        return self._ica_base

    def _ica(self) -> Vessel:
        p = self.p
        amp = p.ica_tortuosity_amp_mm * MM
        s0 = p.ica_tortuosity_pos_mm * MM
        if p.ica_tortuosity == "none":
            pts = self.ica_base()
        else:
            loop = coil_length(amp) if p.ica_tortuosity == "coil" else 0.0
            length = max(0.05, X_RANGE[1] - self._bif_straight[0]) + loop
            t = self._ica_base_dirs(length)
            s = np.arange(len(t)) * STEP
            e = self._ica_e(t)
            # Kink and coil turn the tangent within the plane (course, e): the curve stays
            # smooth (bounded curvature) however acute the angulation is.
            ang = (kink_angle(s, s0, amp) if p.ica_tortuosity == "kink" else coil_angle(s, s0, amp))
            dirs = np.cos(ang)[:, None] * t + np.sin(ang)[:, None] * e
            pts = _integrate(self._bif_straight, dirs, STEP)
            if p.ica_tortuosity == "coil":
                # A coil is a helical 360-degree loop: shift the returning limb out of the
                # loop's plane by a pitch wider than the vessel so it never runs through itself.
                f = np.cross(t, e)
                # Toward the side with room: the pitch points away from the spine (outward
                # from the neck axis), the returning limb passing superficial to the loop.
                outward = np.stack([np.zeros(len(t)), self._bif_straight[1] * np.ones(len(t)),
                                    self._bif_straight[2] * np.ones(len(t))], axis=1)
                f = f * np.sign(np.sum(f * outward, axis=1) + 1e-12)[:, None]
                pitch = p.ica_diameter_mm * MM + 2 * 0.8 * MM + 1.0 * MM
                # Once clear of the loop (10 mm on), the limb returns to the course over 15 mm,
                # so the ICA above the coil runs where it would have run.
                shift = _smoothstep((s - s0) / loop) - _smoothstep((s - s0 - loop - 10 * MM) / (15 * MM))
                pts = pts + pitch * shift[:, None] * f
        pts, _ = _resample(self._bend(pts))
        s_new = np.arange(len(pts)) * STEP
        taper = _smoothstep(s_new / (15 * MM))
        r = 0.5 * MM * ((1 - taper) * p.bulb_diameter_mm + taper * p.ica_diameter_mm)
        return Vessel("ICA", pts, r, wall=0.8 * MM)

    def _eca(self) -> Vessel:
        p = self.p
        length = min(0.06, max(0.03, X_RANGE[1] - self._bif_straight[0]))
        base = _integrate(self._bif_straight, self._branch_dirs(
            -1.0, math.radians(0.55 * p.bif_angle_deg), (4 * MM, 20 * MM), 0.10, length), STEP)
        self._eca_straight = base
        pts, _ = _resample(self._bend(base))
        s = np.arange(len(pts)) * STEP
        r = 0.5 * MM * p.eca_diameter_mm * (1.0 - 0.15 * s / max(s[-1], 1e-9))
        # The ECA origin shares the bulb: start wide, narrow within 5 mm.
        r = np.maximum(r, 0.5 * MM * p.bulb_diameter_mm * (1 - _smoothstep(s / (5 * MM))))
        return Vessel("ECA", pts, r, wall=0.7 * MM)

    def sheath_line(self, x: np.ndarray) -> np.ndarray:
        """Straight-neck points (N, 3) of the carotid sheath's artery at heights ``x``: the CCA
        below the bifurcation, blending (from 6 mm below to 1 mm above it) into the more
        lateral branch above it (the ICA's course without kink or coil; the ECA for a medial
        ICA take-off), so the jugular vein stays lateral to both branches."""
        x = np.asarray(x, dtype=np.float64)
        cca = self.cca_at(x)
        base = self.ica_base()
        br = np.stack([x, np.interp(x, base[:, 0], base[:, 1]), np.interp(x, base[:, 0], base[:, 2])], axis=1)
        e = self._eca_straight
        eca = np.stack([x, np.interp(x, e[:, 0], e[:, 1]), np.interp(x, e[:, 0], e[:, 2])], axis=1)
        use_eca = ((np.arctan2(eca[:, 1], eca[:, 2]) > np.arctan2(br[:, 1], br[:, 2]))
                   & (x <= e[-1, 0]))[:, None]
        br = np.where(use_eca, eca, br)
        b = _smoothstep((x - self._bif_straight[0] + 6 * MM) / (7 * MM))[:, None]
        return (1 - b) * cca + b * br

    def _ijv(self) -> Vessel:
        p = self.p
        x = np.arange(X_RANGE[0], X_RANGE[1], STEP)
        ref = self.sheath_line(x)
        er, et = carotid_frame(ref)
        # Offsets in the local carotid frame (et lateral around the neck, er toward the skin),
        # so on the anterolateral neck the vein sits beside the artery, not on top of it.
        pts = ref + p.ijv_lateral_mm * MM * et + p.ijv_anterior_mm * MM * er
        a_w, a_h = ijv_semi_axes_mm(p.ijv_diameter_mm, p.ijv_aspect)
        r = np.full(len(x), math.sqrt(a_w * a_h) * MM)
        self.ijv_straight = pts  # (N, 3) straight-neck centre line (before bending)
        self.ijv_height_dir = carotid_frame(pts)[0][:, 1:]  # (N, 2) (y, z): the vein's height axis
        return Vessel("IJV", self._bend(pts), r, wall=IJV_WALL_MM * MM)

    @property
    def ijv_semi_axes(self) -> tuple[float, float]:
        a_w, a_h = ijv_semi_axes_mm(self.p.ijv_diameter_mm, self.p.ijv_aspect)
        return a_w * MM, a_h * MM
