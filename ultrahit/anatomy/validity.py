"""Anatomical validity of a subject: arteries stay where arteries can be, over the scanned length.

The scanned segment of the carotid tree is the CCA's last 40 mm, the ICA's first 40 mm and the
ECA's first 30 mm (``SCANNED``). Around every 0.5 mm of it, rings of points just outside the
artery's wall must not meet tissue that an artery never touches, within a clearance a
radiologist would accept (``CLEARANCE_MM``): the skin or the outside, the tracheal air, bone, the
jugular lumen. The jugular vein itself must stay inside the neck, off bone and air, and the
carotid sheath (CCA and IJV) must lie deep to the sternocleidomastoid.

These checks evaluate the tissue *shapes* exactly (``layout.NeckLayout``), in a few tens of
milliseconds, so the population sampler can reject and resample; the tests check the result
independently on the voxelised labels (``Anatomy.labels_at``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import MM, CarotidTree, Vessel, coil_length
from .layout import NeckLayout
from .params import SubjectParams, ijv_semi_axes_mm
from .tissues import Tissue

#: Scanned part of each artery: (from the end of the CCA / from the start of a branch, mm).
SCANNED: dict[str, tuple[str, float]] = {"CCA": ("end", 40.0), "ICA": ("start", 40.0), "ECA": ("start", 30.0)}

#: Least distance (mm) between an artery's outer wall and each forbidden tissue: subcutaneous
#: fat/fascia under the dermis, the trachea's cartilage and paratracheal tissue, the
#: prevertebral fascia and longus colli over bone, the vein's own wall plus a sliver of sheath.
CLEARANCE_MM: dict[Tissue, float] = {Tissue.OUTSIDE: 2.0, Tissue.SKIN: 2.0, Tissue.AIR: 2.5,
                                     Tissue.BONE: 1.0, Tissue.IJV: 0.5}
RING_MM = (0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 2.5)  # ring distances outside the wall that are probed
SHEATH_BELOW_SCM_MM = 0.3  # the sheath's top lies at least this far below the SCM's deep border
IJV_CLEARANCE_MM = 0.3  # beyond the vein's wall: no bone, air, skin or outside
IJV_CHECK_ABOVE_BIF_MM = 60.0
_ANGLES = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
_S_STEP = 0.5 * MM


@dataclass(frozen=True)
class Collision:
    """One place where the anatomy is impossible."""

    structure: str  # "CCA", "ICA", "ECA", "IJV" or "sheath"
    tissue: str  # what it runs into
    s_mm: float  # arclength along the vessel (CCA: from its start; branches: from the bifurcation)
    point_mm: tuple[float, float, float]  # patient frame
    clearance_mm: float  # measured (upper bound: first ring that meets the tissue)
    required_mm: float

    def message(self) -> str:
        x, y, z = self.point_mm
        where = f"at patient (x, y, z) = ({x:.1f}, {y:.1f}, {z:.1f}) mm"
        if self.structure == "sheath":
            return (f"the carotid sheath reaches into the sternocleidomastoid {where}: the "
                    f"{self.tissue} top lies {self.clearance_mm:.1f} mm below the muscle's deep "
                    f"border, at least {self.required_mm:.1f} mm is required (reduce "
                    f"muscle_thickness_mm or place the vessels deeper)")
        along = {"CCA": f"{self.s_mm:.1f} mm below the bifurcation",
                 "IJV": f"{self.s_mm:.1f} mm above the vein's caudal end"}.get(
                     self.structure, f"{self.s_mm:.1f} mm past the bifurcation")
        return (f"{self.structure} runs into {self.tissue} {along}, {where}: "
                f"{'inside it' if self.clearance_mm <= 0 else f'within {self.clearance_mm:.1f} mm of its wall'}"
                f", at least {self.required_mm:.1f} mm of clearance is required")


def scanned_range(v: Vessel, p: SubjectParams | None = None) -> tuple[float, float]:
    """Arclength interval (m) of the scanned part of artery ``v``; for the ICA of subject
    ``p`` it extends past a kink or coil lying further up, so tortuosity stays in the neck."""
    side, length = SCANNED[v.name]
    if side == "end":
        return max(v.length - length * MM, 0.0), v.length
    end = length * MM
    if p is not None and v.name == "ICA" and p.ica_tortuosity != "none":
        end = max(end, tortuous_end(p))
    return 0.0, min(end, v.length)


def tortuous_end(p: SubjectParams) -> float:
    """Arclength (m) along the ICA at which its kink or coil has ended (plus 5 mm)."""
    amp = p.ica_tortuosity_amp_mm * MM
    # A coil: the loop, then 25 mm over which its pitch returns to the course.
    extent = coil_length(amp) + 25 * MM if p.ica_tortuosity == "coil" else 2.0 * amp + 15 * MM
    return p.ica_tortuosity_pos_mm * MM + extent + 5 * MM


def artery_rings(v: Vessel, d_mm: np.ndarray | float, s0: float, s1: float, step: float = _S_STEP,
                 angles: np.ndarray = _ANGLES) -> tuple[np.ndarray, np.ndarray]:
    """Points (D, M, K, 3) on rings ``d_mm`` (D distances) outside the wall of ``v`` every
    ``step`` over ``[s0, s1]`` (patient frame), and the ring centres' arclengths (M,)."""
    d = np.atleast_1d(np.asarray(d_mm, dtype=np.float64)) * MM
    ss = np.arange(s0, s1 + 1e-9, step)
    c = np.stack([np.interp(ss, v.s, v.centerline[:, k]) for k in range(3)], axis=1)
    w = 2 * MM
    t = (np.stack([np.interp(np.minimum(ss + w, v.length), v.s, v.centerline[:, k]) for k in range(3)], axis=1)
         - np.stack([np.interp(np.maximum(ss - w, 0.0), v.s, v.centerline[:, k]) for k in range(3)], axis=1))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    ref = np.where(np.abs(t[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(t, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(t, e1)
    r = np.interp(ss, v.s, v.radius) + v.wall  # (M,)
    dirs = np.cos(angles)[None, :, None] * e1[:, None] + np.sin(angles)[None, :, None] * e2[:, None]
    rings = c[None, :, None] + (r[None, :, None, None] + d[:, None, None, None]) * dirs[None]
    return rings, ss


class GeometryChecker:
    """Exact (grid-free) tissue classification for one subject's checks."""

    def __init__(self, tree: CarotidTree):
        self.tree = tree
        self.layout = NeckLayout(tree)
        p = tree.p
        self._aw, self._ah = (a * MM for a in ijv_semi_axes_mm(p.ijv_diameter_mm, p.ijv_aspect))
        self._ijv = tree.ijv_straight
        self._eh = tree.ijv_height_dir
        self._ijv_wall = tree.vessels["IJV"].wall

    def straight(self, pts: np.ndarray) -> np.ndarray:
        out = np.array(pts, dtype=np.float64, copy=True)
        out[..., 2] -= self.tree.neck.axis_z(out[..., 0])
        return out

    def ijv_q(self, pts_straight: np.ndarray, grow: float = 0.0) -> np.ndarray:
        """Normalised ellipse radius of each straight-neck point in the IJV section (< 1:
        inside the lumen grown by ``grow`` m); points beyond the vein's ends get +inf."""
        x = pts_straight[:, 0]
        dy = pts_straight[:, 1] - np.interp(x, self._ijv[:, 0], self._ijv[:, 1])
        dz = pts_straight[:, 2] - np.interp(x, self._ijv[:, 0], self._ijv[:, 2])
        ehy = np.interp(x, self._ijv[:, 0], self._eh[:, 0])
        ehz = np.interp(x, self._ijv[:, 0], self._eh[:, 1])
        u = (dy * ehz - dz * ehy) / (self._aw + grow)
        w = (dy * ehy + dz * ehz) / (self._ah + grow)
        q = u * u + w * w
        q[(x < self._ijv[0, 0]) | (x > self._ijv[-1, 0])] = np.inf
        return q

    def labels(self, pts: np.ndarray) -> np.ndarray:
        """Static labels plus the resting IJV lumen at patient-frame points (N, 3)."""
        st = self.straight(pts)
        lab = self.layout.classify(st)
        lab[(self.ijv_q(st) < 1.0) & (lab != Tissue.OUTSIDE)] = Tissue.IJV
        return lab

    # --- checks -------------------------------------------------------------------------
    def artery_collisions(self) -> list[Collision]:
        out: list[Collision] = []
        d_all = np.array(RING_MM)
        for name in SCANNED:
            v = self.tree.vessels[name]
            s0, s1 = scanned_range(v, self.tree.p)
            rings, ss = artery_rings(v, d_all, s0, s1)
            lab = self.labels(rings.reshape(-1, 3)).reshape(rings.shape[:3])
            for tissue, need in CLEARANCE_MM.items():
                hit = np.argwhere(lab[d_all <= need] == tissue)
                if len(hit):
                    j, i, k = min(hit.tolist())  # the innermost ring that meets the tissue
                    s_rep = ss[i] if name != "CCA" else v.length - ss[i]  # CCA: below the bifurcation
                    out.append(Collision(name, TISSUE_NAMES[tissue], float(s_rep) * 1e3,
                                         tuple(float(c) * 1e3 for c in rings[j, i, k]), float(d_all[j]), need))
        return out

    def ijv_deficit_mm(self, gap_mm: float) -> float:
        """How much (mm, along the vein's width) the IJV lumen must move out for every scanned
        artery wall to clear it by ``IJV clearance`` and the vein wall plus ``gap_mm``."""
        grow = (self._ijv_wall + gap_mm * MM)
        worst = 0.0
        for name in SCANNED:
            v = self.tree.vessels[name]
            s0, s1 = scanned_range(v, self.tree.p)
            rings, _ = artery_rings(v, 0.0, s0, s1, step=1.0 * MM)
            q = self.ijv_q(self.straight(rings.reshape(-1, 3)), grow)
            if np.isfinite(q).any() and q.min() < 1.0:
                # Radial shortfall at the innermost ring point, in units of the grown width.
                worst = max(worst, (1.0 - math.sqrt(max(q.min(), 0.0))) * (self._aw + grow) / MM)
        return worst

    def ijv_collisions(self, step: float = 1.0 * MM) -> list[Collision]:
        """The vein stays inside the neck and off bone and air from the clavicle to
        ``IJV_CHECK_ABOVE_BIF_MM`` above the bifurcation (the region any scan images)."""
        ijv = self._ijv[:: max(1, int(round(step / 0.25e-3)))]
        ijv = ijv[ijv[:, 0] <= self.tree.bifurcation[0] + IJV_CHECK_ABOVE_BIF_MM * MM]
        grow = self._ijv_wall + IJV_CLEARANCE_MM * MM
        aw, ah = self._aw + grow, self._ah + grow
        ehy = np.interp(ijv[:, 0], self._ijv[:, 0], self._eh[:, 0])
        ehz = np.interp(ijv[:, 0], self._ijv[:, 0], self._eh[:, 1])
        ca, sa = np.cos(_ANGLES)[None], np.sin(_ANGLES)[None]
        pts = np.empty((len(ijv), len(_ANGLES), 3))
        pts[..., 0] = ijv[:, 0:1]
        # Width axis (ehz, -ehy), height axis (ehy, ehz).
        pts[..., 1] = ijv[:, 1:2] + aw * ca * ehz[:, None] + ah * sa * ehy[:, None]
        pts[..., 2] = ijv[:, 2:3] - aw * ca * ehy[:, None] + ah * sa * ehz[:, None]
        lab = self.layout.classify(pts.reshape(-1, 3)).reshape(pts.shape[:2])
        out = []
        for tissue in (Tissue.OUTSIDE, Tissue.SKIN, Tissue.AIR, Tissue.BONE):
            hit = np.argwhere(lab == tissue)
            if len(hit):
                i, k = hit[0]
                p = pts[i, k].copy()
                p[2] += float(self.tree.neck.axis_z(p[0]))
                s = float(ijv[i, 0] - self._ijv[0, 0])
                out.append(Collision("IJV", TISSUE_NAMES[tissue], s * 1e3, tuple(float(c) * 1e3 for c in p),
                                     0.0, IJV_CLEARANCE_MM))
        return out

    def sheath_tops(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x (m), depth of the CCA's outer top (m), depth of the IJV's outer top (m)) along the
        CCA, where the sternocleidomastoid lies over the sheath."""
        cca = self.tree.vessels["CCA"]
        st = self.straight(cca.centerline)
        R = self.tree.neck.radius
        top_cca = R - np.hypot(st[:, 1], st[:, 2]) - cca.radius - cca.wall
        x = st[:, 0]
        ic = np.stack([np.interp(x, self._ijv[:, 0], self._ijv[:, k]) for k in range(3)], axis=1)
        top_ijv = R - np.hypot(ic[:, 1], ic[:, 2]) - self._ah - self._ijv_wall
        return x, top_cca, top_ijv

    def max_muscle_thickness_mm(self) -> float:
        """Thickest SCM (mm) that keeps the carotid sheath deep to it along the CCA."""
        _, a, b = self.sheath_tops()
        room = min(float(a.min()), float(b.min())) - self.layout.fat - SHEATH_BELOW_SCM_MM * MM
        return room / MM

    def sheath_collisions(self) -> list[Collision]:
        x, a, b = self.sheath_tops()
        out = []
        for name, top in (("CCA", a), ("IJV", b)):
            gap = top - self.layout.musc
            i = int(np.argmin(gap))
            if gap[i] < SHEATH_BELOW_SCM_MM * MM:
                if name == "CCA":
                    pt = self.tree.vessels["CCA"].centerline[i]
                else:
                    pt = np.array([x[i], np.interp(x[i], self._ijv[:, 0], self._ijv[:, 1]),
                                   np.interp(x[i], self._ijv[:, 0], self._ijv[:, 2])
                                   + float(self.tree.neck.axis_z(x[i]))])
                out.append(Collision("sheath", name, float(x[i]) * 1e3, tuple(float(c) * 1e3 for c in pt),
                                     float(gap[i]) / MM, SHEATH_BELOW_SCM_MM))
        return out

    def collisions(self) -> list[Collision]:
        return self.artery_collisions() + self.ijv_collisions() + self.sheath_collisions()


TISSUE_NAMES = {Tissue.OUTSIDE: "the outside (air beyond the skin)", Tissue.SKIN: "the skin",
                Tissue.AIR: "the tracheal air", Tissue.BONE: "bone", Tissue.IJV: "the IJV lumen"}


def find_collisions(p: SubjectParams) -> list[Collision]:
    """Every collision of subject ``p`` (empty for a valid anatomy); ``p`` must be in range."""
    return GeometryChecker(CarotidTree(p)).collisions()


def check_anatomy(p: SubjectParams) -> None:
    """Raise ``ValueError`` naming the first collision (which structure, which tissue, where)."""
    cols = find_collisions(p)
    if cols:
        more = f" (and {len(cols) - 1} more)" if len(cols) > 1 else ""
        raise ValueError(f"impossible anatomy: {cols[0].message()}{more}")
