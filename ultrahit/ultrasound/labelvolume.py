"""Fast per-frame tissue labels from the anatomy: the static voxel grid plus a cache of the
compressible jugular vein.

``Anatomy.labels_at`` is exact but costs ~0.25 us per point; a frame has ~10^5 samples. The
renderer therefore reads the anatomy's static ``LabelGrid`` by index arithmetic (nearest voxel,
like ``LabelGrid.lookup``) and only asks ``labels_at`` about the voxels near the jugular vein,
whose labels depend on the probe force. Those answers are cached per compression level (the
compression is quantised to ``1 / IJV_LEVELS``) and per slab of grid slices, filled lazily, so a
scan pays the exact query once per (level, slab) it visits and then reads a small dense volume
that follows the vein's centreline.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import numpy as np

from .acoustics import DYNAMIC_BIT
from .beam import FIXED_POINT_BITS, BeamGrid

__all__ = ["LabelVolume", "IJV_LEVELS"]

# Compression quantisation: 32 levels move the vein's half-height by < 0.15 mm per level,
# about half a 0.3 mm voxel.
IJV_LEVELS = 32
# Grid slices per lazily filled slab of the jugular-vein cache.
_SLAB = 16
# Compression levels kept in memory (each a few MB); older ones are dropped first.
_MAX_CACHED_LEVELS = 12
# Largest compression the anatomy maps a force to (labels_at rejects 1.0).
_MAX_COMPRESSION = 0.97
_OUTSIDE = 0
_SOFT = 4


def _shareable_padding(grid: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    """The grid's own padded labels when the renderer may index and flag them in place: one
    voxel of border, C-contiguous uint8, and the grid leaving :data:`DYNAMIC_BIT` to its
    reader (``grid.flag_bit``, as ``ultrahit.anatomy.LabelGrid`` declares); else None."""
    pad = getattr(grid, "padded", None)
    if getattr(grid, "flag_bit", None) != DYNAMIC_BIT or not isinstance(pad, np.ndarray):
        return None
    if pad.dtype != np.uint8 or not pad.flags.c_contiguous or pad.shape != tuple(int(v) + 2 for v in shape):
        return None
    return pad


class LabelVolume:
    """Nearest-voxel tissue labels of an ``Anatomy`` at beam-sample points.

    Args:
        anatomy: The subject's anatomy (``grid``, ``labels_at``, ``skin_signed_distance``,
            ``ijv_section``, ``vessels['IJV']``).
    """

    def __init__(self, anatomy: Any) -> None:
        self.anatomy = anatomy
        grid = anatomy.grid
        labels = np.asarray(grid.labels)
        if labels.ndim != 3 or labels.dtype != np.uint8:
            raise ValueError(f"anatomy.grid.labels must be a 3-D uint8 array, got {labels.dtype} {labels.shape}")
        shared = _shareable_padding(grid, labels.shape)
        if shared is None and labels.max(initial=0) >= DYNAMIC_BIT:
            raise ValueError("anatomy label ids must be < 128")
        self.spacing = float(grid.spacing)
        self.origin = np.asarray(grid.origin, dtype=float)
        self.shape = np.array(labels.shape)
        nx, ny, nz = labels.shape
        if (nx + 2) * (ny + 2) * (nz + 2) >= 2**31:
            raise ValueError(f"label grid {labels.shape} is too large for int32 voxel indexing (< 2**31 voxels)")
        # One voxel of padding on every side: indices are clipped onto it, so a point off the
        # grid reads the label the anatomy gives off-grid points (by the skin alone). An
        # anatomy whose grid keeps its labels padded, with the flag bit left to its reader, is
        # read in place: every renderer of the subject (the console's, a trial batch's, one per
        # render seed) then shares its one grid instead of a ~50 MB copy each. Writing the
        # border and the flags is idempotent (the same values every time), so renderers built
        # on the same anatomy, even at once in two threads, agree and leave its tissue ids alone.
        if shared is not None:
            pad = shared
        else:
            pad = np.zeros((nx + 2, ny + 2, nz + 2), dtype=np.uint8)  # (the border keeps flags: start clear)
            pad[1:-1, 1:-1, 1:-1] = labels
        self.shares_grid = shared is not None
        self._fill_border(pad)
        self.padded = pad
        self.flat = pad.reshape(-1)
        self.pshape = np.array(pad.shape)
        self.strides = np.array([(ny + 2) * (nz + 2), nz + 2, 1], dtype=np.int64)
        self._mark_jugular(pad)
        self._clip_hi = (self.pshape - 1).astype(np.int32).reshape(3, 1, 1, 1)
        self._strides4 = self.strides.astype(np.int32).reshape(3, 1, 1, 1)
        self._levels: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._idx: np.ndarray | None = None

    # ------------------------------------------------------------------ setup
    def _fill_border(self, pad: np.ndarray) -> None:
        """Label the padding voxels OUTSIDE or SOFT by the skin, as ``labels_at`` does off-grid."""
        nx, ny, nz = pad.shape
        sl = [
            (slice(0, 1), slice(None), slice(None)), (slice(nx - 1, nx), slice(None), slice(None)),
            (slice(None), slice(0, 1), slice(None)), (slice(None), slice(ny - 1, ny), slice(None)),
            (slice(None), slice(None), slice(0, 1)), (slice(None), slice(None), slice(nz - 1, nz)),
        ]
        for s in sl:
            idx = np.stack(np.meshgrid(*[np.arange(pad.shape[d])[s[d]] for d in range(3)], indexing="ij"), -1)
            pts = self.origin + (idx.reshape(-1, 3) - 1) * self.spacing
            sd = self.anatomy.skin_signed_distance(pts)
            lab = np.where(sd > 0, _OUTSIDE, _SOFT).astype(np.uint8).reshape(idx.shape[:3])
            # Keep flags an earlier reader of a shared grid set: a renderer already scanning it
            # never sees a flagged voxel lose its flag while this one is built.
            pad[s] = lab | (pad[s] & np.uint8(DYNAMIC_BIT))

    def _mark_jugular(self, pad: np.ndarray) -> None:
        """Flag voxels whose label can change with the vein's compression (DYNAMIC_BIT).

        The vein keeps its cross-section along the neck while its centre moves, so the set of
        changeable voxels is found in a box that follows the centre: ``labels_at`` is compared
        with the static grid at several compressions on a few sample slices, the union is
        dilated by one voxel, and that 2-D mask is applied to every slice.
        """
        ijv = self.anatomy.vessels["IJV"]
        x_lo, x_hi = float(ijv.centerline[:, 0].min()), float(ijv.centerline[:, 0].max())
        h = self.spacing
        nx = int(self.shape[0])
        xs = self.origin[0] + h * np.arange(nx)
        inside = np.flatnonzero((xs >= x_lo) & (xs <= x_hi))
        centres = np.empty((nx, 2))
        reach = 0.0
        for i in range(nx):
            xi = float(np.clip(xs[i], x_lo, x_hi))
            c0, w0, h0 = self.anatomy.ijv_section(xi, 0.0)
            _, w1, h1 = self.anatomy.ijv_section(xi, _MAX_COMPRESSION)
            centres[i] = c0[1:]
            reach = max(reach, w0, h0, w1, h1)
        reach += float(ijv.wall) + 2.0 * h
        half = int(math.ceil(reach / h))
        self._half = half
        self._width = 2 * half + 1
        # Padded-grid voxel index of the vein centre in every slice (clamped into the grid).
        cyz = np.rint((centres - self.origin[1:]) / h).astype(np.int64) + 1
        cy = np.clip(cyz[:, 0], half, self.pshape[1] - 1 - half)
        cz = np.clip(cyz[:, 1], half, self.pshape[2] - 1 - half)
        # Gather tables indexed by padded x index.
        self._cy_pad = np.concatenate([[cy[0]], cy, [cy[-1]]]).astype(np.int32)
        self._cz_pad = np.concatenate([[cz[0]], cz, [cz[-1]]]).astype(np.int32)
        self._slices = inside
        self.jugular_mask: np.ndarray | None = None
        if inside.size == 0:
            return
        a = np.arange(-half, half + 1)
        ga, gb = np.meshgrid(a, a, indexing="ij")
        mask = np.zeros((self._width, self._width), dtype=bool)
        probe_slices = inside[np.linspace(0, inside.size - 1, min(9, inside.size)).round().astype(int)]
        for i in probe_slices:
            iy = cy[i] + ga  # padded indices
            iz = cz[i] + gb
            pts = self.origin + (np.stack([np.full_like(iy, i + 1), iy, iz], -1).reshape(-1, 3) - 1) * h
            static = pad[i + 1, iy, iz].reshape(-1) & np.uint8(DYNAMIC_BIT - 1)  # (flagged by an earlier reader)
            for c in (0.0, 0.2, 0.4, 0.6, 0.8, _MAX_COMPRESSION):
                mask |= (self.anatomy.labels_at(pts, ijv_compression=c) != static).reshape(mask.shape)
        # One voxel of dilation covers the sub-voxel drift of the centre between slices.
        grown = mask.copy()
        grown[1:] |= mask[:-1]
        grown[:-1] |= mask[1:]
        grown[:, 1:] |= mask[:, :-1]
        grown[:, :-1] |= mask[:, 1:]
        self.jugular_mask = grown
        for i in inside:
            view = pad[i + 1, cy[i] - half : cy[i] + half + 1, cz[i] - half : cz[i] + half + 1]
            view[grown] |= DYNAMIC_BIT

    # -------------------------------------------------------------- per frame
    def lookup(
        self,
        beam: BeamGrid,
        rotation: np.ndarray,
        translation: np.ndarray,
        displacement_m: np.ndarray | None,
        ijv_compression: float,
        out: np.ndarray,
    ) -> np.ndarray:
        """Labels ``(K, S, L)`` uint8 of every beam sample for probe pose ``(rotation, translation)``.

        ``ijv_compression`` in ``[0, 1)`` flattens the jugular vein as in ``labels_at``.
        """
        inv = 1.0 / self.spacing
        m = rotation * inv
        # +1 for the padding voxel, +0.5 so that flooring rounds to the nearest voxel centre.
        o = (translation - self.origin) * inv + 1.5
        ax, lo, hi = beam.fixed_point_coords(m, o, displacement_m)
        if self._idx is None or self._idx.shape != ax.shape[1:]:
            self._idx = np.empty(ax.shape[1:], dtype=np.intp)
        idx = self._idx
        np.right_shift(ax, FIXED_POINT_BITS, out=ax)
        if np.any(lo < 0.0) or np.any(hi >= self.pshape):
            # Part of the frame leaves the grid: clip onto the padding (off-grid labels).
            np.clip(ax, 0, self._clip_hi, out=ax)
        np.multiply(ax, self._strides4, out=ax)
        np.add(ax[0], ax[1], out=idx)
        idx += ax[2]
        np.take(self.flat, idx, out=out)
        dyn = np.flatnonzero(out.reshape(-1) >= DYNAMIC_BIT)
        if dyn.size:
            out.reshape(-1)[dyn] = self._jugular_labels(idx.reshape(-1)[dyn], ijv_compression)
        return out

    def _jugular_labels(self, flat_index: np.ndarray, compression: float) -> np.ndarray:
        """Exact (cached) labels of flagged voxels given by raveled padded-grid indices."""
        if not 0.0 <= compression < 1.0:
            raise ValueError(f"ijv_compression must be in [0, 1), got {compression!r}")
        level = min(int(round(compression * IJV_LEVELS)), IJV_LEVELS - 1)
        s0, s1 = int(self.strides[0]), int(self.strides[1])
        ix = flat_index // s0
        rem = flat_index - ix * s0
        iy = rem // s1
        iz = rem - iy * s1
        vol, filled = self._level(level)
        lo, hi = int(ix.min()) // _SLAB, int(ix.max()) // _SLAB
        if not filled[lo : hi + 1].all():
            present = np.zeros(hi - lo + 1, dtype=bool)
            present[np.unique(ix // _SLAB) - lo] = True
            for s in range(lo, hi + 1):
                if present[s - lo] and not filled[s]:
                    self._fill(vol, level, s)
                    filled[s] = True
        w = self._width
        ry = iy - self._cy_pad[ix] + self._half
        rz = iz - self._cz_pad[ix] + self._half
        return vol.reshape(-1)[(ix * w + ry) * w + rz]

    def _level(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        if level in self._levels:
            self._levels.move_to_end(level)
            return self._levels[level]
        n_slab = (int(self.pshape[0]) + _SLAB - 1) // _SLAB
        vol = np.zeros((n_slab * _SLAB, self._width, self._width), dtype=np.uint8)
        entry = (vol, np.zeros(n_slab, dtype=bool))
        self._levels[level] = entry
        while len(self._levels) > _MAX_CACHED_LEVELS:
            self._levels.popitem(last=False)
        return entry

    def _fill(self, vol: np.ndarray, level: int, slab: int) -> None:
        """Ask the anatomy for the labels of one slab of the vein box at one compression level.

        Only flagged voxels are ever read back, so only they are queried.
        """
        p0 = slab * _SLAB
        p1 = min(p0 + _SLAB, int(self.pshape[0]))
        if self.jugular_mask is None:
            return
        ga, gb = np.nonzero(self.jugular_mask)
        px = np.arange(p0, p1)
        gx = np.repeat(px, ga.size)
        a = np.tile(ga, px.size)
        b = np.tile(gb, px.size)
        iy = self._cy_pad[gx] + a - self._half
        iz = self._cz_pad[gx] + b - self._half
        pts = self.origin + (np.stack([gx, iy, iz], axis=-1) - 1) * self.spacing
        vol[gx, a, b] = self.anatomy.labels_at(pts, ijv_compression=level / IJV_LEVELS)
