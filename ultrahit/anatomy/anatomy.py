"""``Anatomy``: the geometric and acoustic model of one subject's right neck (patient frame)."""
from __future__ import annotations

import math

import numpy as np

from .geometry import MM, CarotidTree, Vessel
from .params import SubjectParams
from .tissues import ARTERY_LUMENS, Tissue
from .validity import check_anatomy
from .volume import LabelGrid, build_label_grid

_ARTERY_OR_WALL = np.zeros(256, dtype=bool)
_ARTERY_OR_WALL[[int(t) for t in ARTERY_LUMENS] + [int(Tissue.WALL)]] = True


class Anatomy:
    """Queries the renderer, physics and view scoring need. All coordinates are in metres.

    Build through ``Subject.anatomy()`` (cached); construction voxelises the neck (~1-3 s).
    """

    def __init__(self, params: SubjectParams, grid_spacing: float = 0.3 * MM):
        self.params = params.validate()
        check_anatomy(self.params)  # never image a neck that could not exist
        self.tree = CarotidTree(params)
        self.neck = self.tree.neck
        self.vessels: dict[str, Vessel] = self.tree.vessels
        self.bifurcation: np.ndarray = self.tree.bifurcation
        self.grid: LabelGrid = build_label_grid(self.tree, grid_spacing)
        ijv = self.vessels["IJV"]
        self._ijv_x = ijv.centerline[:, 0]
        self._ijv_y = ijv.centerline[:, 1]
        self._ijv_z = ijv.centerline[:, 2]
        self._ijv_aw, self._ijv_ah = self.tree.ijv_semi_axes
        self._ijv_wall = ijv.wall
        self._ijv_eh = self.tree.ijv_height_dir

    # --- skin ----------------------------------------------------------------------------
    def skin_signed_distance(self, pts: np.ndarray) -> np.ndarray:
        """Distance (m) of each point to the skin, > 0 outside the neck."""
        return self.neck.signed_distance(_as_points(pts))

    def skin_normal(self, pts: np.ndarray) -> np.ndarray:
        """Outward unit skin normal at (or radially below/above) each point."""
        return self.neck.normal(_as_points(pts))

    def skin_capsules(self, n: int = 8) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """The skin as capsules ``(p0, p1, radius)`` in the patient frame, for the physics scene."""
        return self.neck.capsules(n)

    # --- jugular vein --------------------------------------------------------------------
    def ijv_compression(self, force_n: float) -> float:
        """Fraction (0 open .. <1 collapsed) by which probe force flattens the jugular vein."""
        if not math.isfinite(force_n) or force_n < 0:
            raise ValueError(f"force_n must be a finite non-negative number of newtons, got {force_n}")
        return float(min(1.0 - math.exp(-force_n / self.params.ijv_collapse_force_n), 0.97))

    def ijv_section(self, x: float, compression: float = 0.0) -> tuple[np.ndarray, float, float]:
        """(centre (3,), half-width, half-height) of the IJV lumen at height ``x``."""
        c = np.array([x, np.interp(x, self._ijv_x, self._ijv_y), np.interp(x, self._ijv_x, self._ijv_z)])
        # Flattening keeps the wall's perimeter roughly constant: the vein widens as it collapses.
        return c, self._ijv_aw * (1 + 0.35 * compression), max(self._ijv_ah * (1 - compression), 0.05 * MM)

    def _ijv_labels(self, pts: np.ndarray, compression: float) -> np.ndarray:
        """0 outside the IJV, 1 wall, 2 lumen, for points (N, 3)."""
        x = pts[:, 0]
        dy = pts[:, 1] - np.interp(x, self._ijv_x, self._ijv_y)
        dz = pts[:, 2] - np.interp(x, self._ijv_x, self._ijv_z)
        # Local axes: height along the radial direction from the neck axis through the vein's
        # centre (toward the skin, roughly the probe axis), width around the neck.
        ehy = np.interp(x, self._ijv_x, self._ijv_eh[:, 0])
        ehz = np.interp(x, self._ijv_x, self._ijv_eh[:, 1])
        eh = (ehy, ehz)
        ew = (ehz, -ehy)
        aw = self._ijv_aw * (1 + 0.35 * compression)
        ah = max(self._ijv_ah * (1 - compression), 0.05 * MM)
        u = (dy * ew[0] + dz * ew[1]) / aw
        v = (dy * eh[0] + dz * eh[1]) / ah
        q = u * u + v * v
        w = self._ijv_wall
        qw = (dy * ew[0] + dz * ew[1]) ** 2 / (aw + w) ** 2 + (dy * eh[0] + dz * eh[1]) ** 2 / (ah + w) ** 2
        out = np.zeros(len(pts), dtype=np.uint8)
        out[qw < 1.0] = 1
        out[q < 1.0] = 2
        return out

    # --- labels --------------------------------------------------------------------------
    def labels_at(self, pts: np.ndarray, ijv_compression: float = 0.0) -> np.ndarray:
        """Tissue label (``Tissue`` ids, uint8) at each point (N, 3) in the patient frame."""
        pts = _as_points(pts)
        if not 0.0 <= ijv_compression < 1.0:
            raise ValueError(f"ijv_compression must be in [0, 1), got {ijv_compression}")
        lab = self.grid.lookup(pts)
        # Off-grid points: classify by the skin alone.
        off = self.grid_outside(pts)
        if off.any():
            lab[off] = np.where(self.neck.signed_distance(pts[off]) > 0, Tissue.OUTSIDE, Tissue.SOFT)
        if np.any((pts[:, 0] >= self._ijv_x[0]) & (pts[:, 0] <= self._ijv_x[-1])):
            iv = self._ijv_labels(pts, ijv_compression)
            # Arteries and their walls stay in front of the vein where the two would overlap.
            free = (iv > 0) & ~_ARTERY_OR_WALL[lab] & (lab != Tissue.OUTSIDE)
            lab[free & (iv == 2)] = Tissue.IJV
            lab[free & (iv == 1)] = Tissue.WALL
        return lab

    def grid_outside(self, pts: np.ndarray) -> np.ndarray:
        g = self.grid
        hi = g.origin + g.spacing * (np.array(g.labels.shape) - 1)
        return np.any((pts < g.origin - 0.5 * g.spacing) | (pts > hi + 0.5 * g.spacing), axis=1)

    # --- landmarks -----------------------------------------------------------------------
    def lumen_separation(self) -> float:
        """Distance (m) cranial of the bifurcation point at which the ICA and ECA lumens (with
        walls) stop touching, i.e. where a transverse image first shows two lumens."""
        if not hasattr(self, "_lumen_sep"):
            ica, eca = self.vessels["ICA"], self.vessels["ECA"]
            sep = 0.025
            for s in np.arange(0.0, 0.025, 0.00025):
                gap = np.linalg.norm(ica.point_at(s) - eca.point_at(s))
                if gap > ica.radius_at(s) + eca.radius_at(s) + ica.wall + eca.wall:
                    sep = float(s * np.dot(ica.tangent_at(s) + eca.tangent_at(s), [0.5, 0, 0]))
                    break
            self._lumen_sep = max(sep, 0.0)
        return self._lumen_sep


    def landmarks(self) -> dict[str, np.ndarray]:
        """Named points (m): bifurcation, CCA start, ICA/ECA points 15 mm past the bifurcation."""
        return {
            "bifurcation": self.bifurcation.copy(),
            "cca_start": self.vessels["CCA"].centerline[0].copy(),
            "ica_15mm": self.vessels["ICA"].point_at(0.015),
            "eca_15mm": self.vessels["ECA"].point_at(0.015),
        }


def _as_points(pts: np.ndarray) -> np.ndarray:
    a = np.asarray(pts, dtype=np.float64)
    if a.ndim == 1 and a.shape == (3,):
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3) in metres, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("points must be finite")
    return a
