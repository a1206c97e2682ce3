"""Beam-sample geometry: where each (elevation plane, axial sample, beam line) lies, as voxel
indices into a 3-D volume, computed with precomputed fixed-point index arithmetic.

Every sample point of a linear probe is an affine function of its three integer indices:
``p_probe = (x_k, y_j, z_i)``. Composed with the pose and a volume's voxel map, each voxel
coordinate is ``u_d = c_dk + a_di + b_dj`` -- a sum of three 1-D terms. Building it by broadcast
addition in int32 fixed point (``FIXED_POINT_BITS`` fraction bits) and flooring with an
arithmetic shift costs a handful of passes over the samples, far cheaper than an ``(N, 3)``
matrix product followed by float rounding. Probe indentation (tissue pushed toward the probe)
adds a per-(sample, line) displacement along the beam, one more term.
"""

from __future__ import annotations

import numpy as np

from .probe import ProbeSpec

__all__ = ["BeamGrid", "FIXED_POINT_BITS"]

# Fraction bits of the per-frame fixed-point voxel coordinates. 16 bits resolve 1/65536 of a
# voxel and leave 15 integer bits (+-16k voxels: 1.6 m at the 0.1 mm speckle voxel) in int32.
FIXED_POINT_BITS = 16

_SCALE = float(1 << FIXED_POINT_BITS)
# Fixed-point voxel coordinates must stay inside int32 after scaling.
_MAX_VOXEL_COORD = (2**31 - 1) / _SCALE / 2.0


class BeamGrid:
    """Probe-frame sample coordinates of one :class:`ProbeSpec`, and index builders.

    Arrays are laid out ``(K, S, L)``: elevation plane, axial sample (image row), beam line
    (image column), so a plane slice is already in image orientation.

    Attributes:
        x, y, z: Probe-frame elevation offsets ``(K,)``, line positions ``(L,)``, sample depths
            ``(S,)`` in metres.
        weights: Elevation-profile weight of each plane ``(K,)`` (sum of squares 1).
        centre: Index of the plane nearest ``x = 0`` (gives the label map).
        axial_decimation: Full-resolution samples per sample of this grid (1: every sample).
    """

    def __init__(self, probe: ProbeSpec, axial_decimation: int = 1) -> None:
        if axial_decimation < 1 or probe.axial_samples % axial_decimation:
            raise ValueError(
                f"axial_decimation must be a positive divisor of axial_samples ({probe.axial_samples}), "
                f"got {axial_decimation}"
            )
        self.probe = probe
        self.axial_decimation = axial_decimation
        self.x, self.weights = probe.elevation_x_m()
        self.y = probe.line_y_m()
        # With decimation, one sample stands for `axial_decimation` consecutive ones: its
        # depth is their centre, so repeating it back is symmetric.
        self.z = probe.sample_z_m().reshape(-1, axial_decimation).mean(axis=1)
        self.shape = (len(self.x), len(self.z), len(self.y))
        self.centre = int(np.argmin(np.abs(self.x)))
        k, s, l = self.shape
        self._axis = np.empty((3, k, s, l), dtype=np.int32)
        self._base = np.empty((3, s, l), dtype=np.int32)
        self._disp_tmp = np.empty((3, s, l), dtype=np.float32)
        self._disp_int = np.empty((3, s, l), dtype=np.int32)
        # Design matrix: probe-frame vectors of every depth sample, line and plane offset.
        self._design = np.zeros((3, s + l + k))
        self._design[2, :s] = self.z
        self._design[1, s : s + l] = self.y
        self._design[0, s + l :] = self.x
        self._n_zy = s + l
        self._xy_max = np.array([np.abs(self.x).max(), np.abs(self.y).max()])
        self._z_range = (float(self.z.min()), float(self.z.max()))

    def fixed_point_coords(
        self,
        voxel_per_m: np.ndarray,
        origin_vox: np.ndarray,
        displacement_m: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fixed-point voxel coordinates of every sample for one volume and pose.

        ``coords[:, k, s, l] = base[:, s, l] + plane[:, k]`` of :meth:`fixed_point_terms`.

        Args:
            voxel_per_m: ``(3, 3)`` matrix mapping a probe-frame vector (m) to a voxel-coordinate
                vector (the volume's voxel map composed with the probe rotation).
            origin_vox: ``(3,)`` continuous voxel coordinate of the probe origin (include any
                rounding offset, e.g. +0.5 for nearest-voxel lookup).
            displacement_m: Optional ``(S, L)`` tissue displacement (m) toward the depth: the
                sample at depth ``z`` then shows the tissue that rests at ``z - displacement``.

        Returns:
            ``(coords, lo, hi)``: ``coords`` is a ``(3, K, S, L)`` int32 view of an internal
            buffer (overwritten by the next call) holding voxel coordinates times
            ``2**FIXED_POINT_BITS``; consumers floor them with a right shift, in place.
            ``lo``/``hi`` ``(3,)`` bound the continuous voxel coordinates over all samples, so a
            caller can skip clipping when the whole frame lies inside its volume.
        """
        base, plane, lo, hi = self.fixed_point_terms(voxel_per_m, origin_vox, displacement_m)
        np.add(base[:, None], plane[:, :, None, None], out=self._axis)
        return self._axis, lo, hi

    def fixed_point_terms(
        self,
        voxel_per_m: np.ndarray,
        origin_vox: np.ndarray,
        displacement_m: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The two parts of :meth:`fixed_point_coords` before their sum (arguments the same).

        Returns:
            ``(base, plane, lo, hi)``: ``base`` ``(3, S, L)`` int32 (a view of an internal
            buffer) holds the fixed-point voxel coordinates of the samples of the plane
            ``x = 0`` (displacement included), ``plane`` ``(3, K)`` int32 the offset of each
            elevation plane and the origin; ``lo``/``hi`` as in :meth:`fixed_point_coords`.
            A compiled consumer adds them per sample instead of reading a ``(3, K, S, L)`` array.
        """
        m = np.asarray(voxel_per_m, dtype=float)
        o = np.asarray(origin_vox, dtype=float)
        # Bounds of the affine part over the sample box (y and x are symmetric about 0).
        zt = m[:, 2]
        span = np.abs(m[:, :2]) @ self._xy_max
        z_lo, z_hi = zt * self._z_range[0], zt * self._z_range[1]
        lo = o + np.minimum(z_lo, z_hi) - span
        hi = o + np.maximum(z_lo, z_hi) + span
        if displacement_m is not None:
            reach = np.abs(zt) * float(np.max(np.abs(displacement_m)))
            lo, hi = lo - reach, hi + reach
        if max(float(np.max(np.abs(lo))), float(np.max(np.abs(hi)))) > _MAX_VOXEL_COORD:
            raise ValueError(
                "probe pose lies too far from the volume origin for fixed-point indexing "
                f"(|voxel coordinate| must stay below {_MAX_VOXEL_COORD:.0f}); check the pose units (m)"
            )
        # All 1-D terms in one product: columns are the z samples, then the lines, then planes.
        terms = (m * _SCALE) @ self._design
        terms[:, self._n_zy :] += o[:, None] * _SCALE
        q = np.rint(terms, out=terms).astype(np.int32)
        s_n, l_n = self.shape[1], self.shape[2]
        # Two broadcast adds. Operand order matters: numpy's inner loop runs over the last
        # axis, fastest with the contiguous operand first and the stride-0 one second.
        np.add(q[:, None, s_n : s_n + l_n], q[:, :s_n, None], out=self._base)
        if displacement_m is not None:
            np.multiply(displacement_m[None], (zt * _SCALE).astype(np.float32)[:, None, None], out=self._disp_tmp)
            np.copyto(self._disp_int, self._disp_tmp, casting="unsafe")
            self._base -= self._disp_int
        return self._base, np.ascontiguousarray(q[:, self._n_zy :]), lo, hi
