"""Voxel label grid of the static tissues of one subject.

A dense uint8 grid (default 0.3 mm) over the region any probe pose on the right anterolateral
neck can image. Rendering then samples labels by index arithmetic instead of evaluating the
geometry per pixel, which is what makes >150 frames/s possible on one core. The jugular vein
is *not* in the grid: it deforms with probe force, so ``Anatomy`` adds it analytically.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .geometry import MM, X_RANGE, CarotidTree
from .tissues import Tissue

VESSEL_LABEL = {"CCA": Tissue.CCA, "ICA": Tissue.ICA, "ECA": Tissue.ECA}


@dataclass
class LabelGrid:
    """Labels on a regular grid: voxel ``(i, j, k)`` is centred at ``origin + spacing*(i,j,k)``."""

    origin: np.ndarray  # (3,) m
    spacing: float  # m
    labels: np.ndarray  # (nx, ny, nz) uint8

    def __post_init__(self) -> None:
        self._flat = self.labels.reshape(-1)
        nx, ny, nz = self.labels.shape
        self._shape = np.array([nx, ny, nz])
        self._strides = np.array([ny * nz, nz, 1], dtype=np.int64)

    def lookup(self, pts: np.ndarray, fill: int = int(Tissue.SOFT)) -> np.ndarray:
        """Nearest-voxel labels at ``pts`` (N, 3); points off the grid get ``fill``."""
        idx = np.rint((pts - self.origin) * (1.0 / self.spacing)).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < self._shape), axis=1)
        flat = idx @ self._strides
        out = np.full(len(pts), fill, dtype=np.uint8)
        out[inside] = self._flat[flat[inside]]
        return out


def grid_bounds(tree: CarotidTree) -> tuple[np.ndarray, np.ndarray]:
    """Region that a probe on the right anterolateral neck can image (40 mm depth + margins)."""
    R = tree.neck.radius
    zc = tree.neck.axis_z(np.array(X_RANGE))
    lo = np.array([X_RANGE[0], -0.020, float(zc.min()) - 0.030])
    hi = np.array([X_RANGE[1], R + 0.003, float(zc.max()) + R + 0.003])
    return lo, hi


def build_label_grid(tree: CarotidTree, spacing: float = 0.3 * MM) -> LabelGrid:
    """Voxelise skin, fat, muscles, thyroid, trachea, vertebrae and the carotid tree."""
    if not 0.05 * MM <= spacing <= 2.0 * MM:
        raise ValueError(f"grid spacing {spacing} m out of range [5e-5, 2e-3] m")
    p = tree.p
    lo, hi = grid_bounds(tree)
    n = np.ceil((hi - lo) / spacing).astype(int) + 1
    xs = lo[0] + spacing * np.arange(n[0], dtype=np.float32)
    ys = lo[1] + spacing * np.arange(n[1], dtype=np.float32)
    zs = lo[2] + spacing * np.arange(n[2], dtype=np.float32)
    labels = np.empty(tuple(n), dtype=np.uint8)
    neck = tree.neck
    R = neck.radius
    skin = p.skin_thickness_mm * MM
    fat = skin + p.fat_thickness_mm * MM
    musc = fat + p.muscle_thickness_mm * MM
    cca0 = tree.cca_start
    theta_cca = math.atan2(cca0[1], cca0[2])
    # The bent neck is the straight neck shifted in z slice by slice, so the x-independent
    # layers are computed once on a taller template and each slice takes a window of it.
    zc = neck.axis_z(xs.astype(np.float64))
    shift = np.rint(zc / spacing).astype(int)
    pad_lo, pad_hi = max(0, shift.max()), max(0, -shift.min())
    zt = lo[2] + spacing * np.arange(-pad_lo, n[2] + pad_hi, dtype=np.float64)
    Y, DZ = np.meshgrid(ys.astype(np.float64), zt, indexing="ij")
    rho = np.hypot(Y, DZ)
    depth = R - rho
    theta = np.arctan2(Y, DZ).astype(np.float32)
    base = np.full(Y.shape, Tissue.SOFT, dtype=np.uint8)
    band = (depth >= fat) & (depth < musc)
    strap = (depth >= fat) & (depth < fat + 3 * MM) & (theta > -0.3)
    base[depth < fat] = Tissue.FAT
    base[depth < skin] = Tissue.SKIN
    base[depth < 0] = Tissue.OUTSIDE
    # Trachea (air in a cartilage ring) on the midline.
    rt = np.hypot(Y, DZ - (R - fat - 13 * MM))
    base[rt < 11.5 * MM] = Tissue.SOFT
    base[rt < 9.5 * MM] = Tissue.AIR
    # Vertebral body posterior to the carotid sheath: a bright surface with a shadow below.
    base[np.hypot(Y, DZ - (cca0[2] - 24 * MM)) < 14 * MM] = Tissue.BONE
    th_w = math.radians(24)
    s_thy = p.thyroid_scale
    ty, tz, tx = cca0[1] - 13 * MM, cca0[2] + 1 * MM, 0.030
    thy_yz = ((Y - ty) / (8 * MM * s_thy)) ** 2 + ((DZ - tz) / (11 * MM * s_thy)) ** 2
    tp_yz = ((Y - cca0[1] - 2 * MM) / (9 * MM)) ** 2 + ((DZ - (cca0[2] - 13 * MM)) / (3 * MM)) ** 2
    outside_ring = rt >= 11.5 * MM
    for i, x in enumerate(xs):
        w = slice(pad_lo - shift[i], pad_lo - shift[i] + n[2])
        sl = base[:, w].copy()
        # Sternocleidomastoid: a band over the carotid sheath that slants laterally cranially,
        # and thin strap muscles anteromedially over the thyroid and trachea.
        th_scm = theta_cca + math.radians(5.0 + 25.0 * (x - X_RANGE[0]) / 0.12)
        th = theta[:, w]
        sl[band[:, w] & (np.abs(th - th_scm) < th_w)] = Tissue.MUSCLE
        sl[strap[:, w] & (th < th_scm - th_w) & (sl != Tissue.AIR)] = Tissue.MUSCLE
        ex = ((x - tx) / (22 * MM * s_thy)) ** 2
        if ex < 1.0:  # thyroid lobe: medial to the CCA, in the lower neck
            sl[(thy_yz[:, w] < 1.0 - ex) & outside_ring[:, w]] = Tissue.THYROID
        level = (((x - 0.005) % 0.016) - 0.008) / (5 * MM)
        if level * level < 1.0:  # transverse processes, one per vertebral level
            sl[tp_yz[:, w] < 1.0 - level * level] = Tissue.BONE
        labels[i] = sl
    _stamp_arteries(tree, labels, lo, spacing)
    return LabelGrid(lo.astype(np.float64), float(spacing), labels)


def _stamp_arteries(tree: CarotidTree, labels: np.ndarray, lo: np.ndarray, h: float) -> None:
    """Write lumen and wall labels of CCA/ICA/ECA; a lumen beats any wall (flow divider).

    Each vessel is processed in short centreline pieces with tight voxel boxes, so the
    distance queries touch only voxels near the tube.
    """
    shape = np.array(labels.shape)
    names = ("CCA", "ICA", "ECA")
    allpts = np.concatenate([tree.vessels[n].centerline for n in names])
    rmax = max(float(tree.vessels[n].radius.max() + tree.vessels[n].wall) for n in names) + h
    u0 = np.maximum(np.floor((allpts.min(0) - rmax - lo) / h).astype(int), 0)
    u1 = np.minimum(np.ceil((allpts.max(0) + rmax - lo) / h).astype(int) + 1, shape)
    best = np.full(tuple(u1 - u0), np.inf, dtype=np.float32)  # signed distance to a lumen
    lab = np.zeros(tuple(u1 - u0), dtype=np.uint8)
    piece = 40  # centreline samples per piece (10 mm)
    for n in names:
        v = tree.vessels[n]
        kd = cKDTree(v.centerline)
        reach = float(v.radius.max() + v.wall + h)
        for a in range(0, len(v.centerline), piece):
            seg = v.centerline[a:a + piece + 1]
            b0 = np.maximum(np.floor((seg.min(0) - reach - lo) / h).astype(int), u0)
            b1 = np.minimum(np.ceil((seg.max(0) + reach - lo) / h).astype(int) + 1, u1)
            if np.any(b1 <= b0):
                continue
            g = np.meshgrid(*[np.arange(b0[k], b1[k]) for k in range(3)], indexing="ij")
            idx = np.stack([c.ravel() for c in g], axis=1)
            d, j = kd.query(lo + idx * h, distance_upper_bound=reach)
            ok = np.isfinite(d)
            idx, sd = idx[ok] - u0, (d[ok] - v.radius[j[ok]]).astype(np.float32)
            keep = sd < v.wall
            idx, sd = idx[keep], sd[keep]
            cur = best[idx[:, 0], idx[:, 1], idx[:, 2]]
            better = sd < cur
            idx, sd = idx[better], sd[better]
            best[idx[:, 0], idx[:, 1], idx[:, 2]] = sd
            lab[idx[:, 0], idx[:, 1], idx[:, 2]] = np.where(sd < 0, VESSEL_LABEL[n], Tissue.WALL)
    view = labels[u0[0]:u1[0], u0[1]:u1[1], u0[2]:u1[2]]
    hit = lab > 0
    view[hit] = lab[hit]
