"""Voxel label grid of the static tissues of one subject.

A dense uint8 grid (default 0.3 mm) over the region any probe pose on the right anterolateral
neck can image. Rendering then samples labels by index arithmetic instead of evaluating the
geometry per pixel, which is what makes >150 frames/s possible on one core. The jugular vein
is *not* in the grid: it deforms with probe force, so ``Anatomy`` adds it analytically.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .geometry import MM, X_RANGE, CarotidTree
from .layout import NeckLayout
from .tissues import Tissue

VESSEL_LABEL = {"CCA": Tissue.CCA, "ICA": Tissue.ICA, "ECA": Tissue.ECA}


#: Tissue ids stay below this bit. A reader of the grid may set it on voxels for its own
#: bookkeeping (the renderer flags the voxels whose label the compressible jugular vein can
#: change) without a copy of the grid; :meth:`LabelGrid.lookup` ignores it.
FLAG_BIT = 0x80


class LabelGrid:
    """Labels on a regular grid: voxel ``(i, j, k)`` is centred at ``origin + spacing*(i,j,k)``.

    The labels are stored with one voxel of border on every side (``padded``; ``labels`` is
    its interior) so that the renderer can index the same array, clipping onto that border,
    instead of holding a second ~50 MB copy: the border and :data:`FLAG_BIT` belong to the
    renderer, the interior's tissue ids to the anatomy.
    """

    flag_bit = FLAG_BIT

    def __init__(self, origin: np.ndarray, spacing: float, padded: np.ndarray) -> None:
        padded = np.asarray(padded)
        if padded.ndim != 3 or padded.dtype != np.uint8 or min(padded.shape) < 3 or not padded.flags.c_contiguous:
            raise ValueError("LabelGrid.padded must be a C-contiguous 3-D uint8 array with one voxel of border "
                             f"on every side, got {padded.dtype} {padded.shape}")
        self.origin = np.asarray(origin, dtype=np.float64)
        self.spacing = float(spacing)
        self.padded = padded
        self._flat = padded.reshape(-1)
        self._shape = np.array(padded.shape) - 2
        py, pz = padded.shape[1], padded.shape[2]
        self._strides = np.array([py * pz, pz, 1], dtype=np.int64)
        self._offset = int(self._strides.sum())  # the interior's first voxel

    @classmethod
    def from_labels(cls, origin: np.ndarray, spacing: float, labels: np.ndarray) -> LabelGrid:
        """A grid holding a copy of ``labels`` (nx, ny, nz) uint8, tissue ids < ``FLAG_BIT``."""
        labels = np.asarray(labels)
        if labels.ndim != 3 or labels.dtype != np.uint8:
            raise ValueError(f"labels must be a 3-D uint8 array, got {labels.dtype} {labels.shape}")
        if labels.max(initial=0) >= FLAG_BIT:
            raise ValueError(f"tissue ids must be < {FLAG_BIT}")
        padded = np.zeros(tuple(np.array(labels.shape) + 2), dtype=np.uint8)
        padded[1:-1, 1:-1, 1:-1] = labels
        return cls(origin, spacing, padded)

    @property
    def labels(self) -> np.ndarray:
        """The (nx, ny, nz) voxels (a view of ``padded``; a reader's flag bit may be set)."""
        return self.padded[1:-1, 1:-1, 1:-1]

    @property
    def shape(self) -> tuple[int, int, int]:
        """Voxels along x, y, z."""
        return tuple(int(v) for v in self._shape)  # type: ignore[return-value]

    def lookup(self, pts: np.ndarray, fill: int = int(Tissue.SOFT)) -> np.ndarray:
        """Nearest-voxel labels at ``pts`` (N, 3); points off the grid get ``fill``."""
        idx = np.rint((pts - self.origin) * (1.0 / self.spacing)).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < self._shape), axis=1)
        flat = idx @ self._strides + self._offset
        out = np.full(len(pts), fill, dtype=np.uint8)
        out[inside] = self._flat[flat[inside]] & np.uint8(FLAG_BIT - 1)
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
    lo, hi = grid_bounds(tree)
    n = np.ceil((hi - lo) / spacing).astype(int) + 1
    xs = lo[0] + spacing * np.arange(n[0], dtype=np.float32)
    ys = lo[1] + spacing * np.arange(n[1], dtype=np.float32)
    # Written in place into the interior of the padded array the grid keeps (see LabelGrid).
    padded = np.zeros(tuple(n + 2), dtype=np.uint8)
    labels = padded[1:-1, 1:-1, 1:-1]
    layout = NeckLayout(tree)
    # The bent neck is the straight neck shifted in z slice by slice, so the x-independent
    # layers are computed once on a taller template and each slice takes a window of it.
    zc = tree.neck.axis_z(xs.astype(np.float64))
    shift = np.rint(zc / spacing).astype(int)
    pad_lo, pad_hi = max(0, shift.max()), max(0, -shift.min())
    zt = lo[2] + spacing * np.arange(-pad_lo, n[2] + pad_hi, dtype=np.float64)
    Y, DZ = np.meshgrid(ys.astype(np.float64), zt, indexing="ij")
    depth = layout.R - np.hypot(Y, DZ)
    theta = np.arctan2(Y, DZ)
    ring_r = layout.trachea_r(Y, DZ)
    base = layout.base_labels(Y, DZ)
    for i, x in enumerate(xs):
        w = slice(pad_lo - shift[i], pad_lo - shift[i] + n[2])
        labels[i] = layout.slice_labels(float(x), Y[:, w], DZ[:, w], base[:, w], theta=theta[:, w],
                                        depth=depth[:, w], ring_r=ring_r[:, w])
    _stamp_arteries(tree, labels, lo, spacing)
    return LabelGrid(lo.astype(np.float64), float(spacing), padded)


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
