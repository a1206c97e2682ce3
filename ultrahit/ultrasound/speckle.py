"""Tissue-fixed scatterer texture: a 3-D complex Gaussian field in patient coordinates that
never repeats inside an image.

Speckle is the interference of many sub-resolution scatterers. Modelling it as a circular
complex Gaussian field (the sum of many random phasors) fixed to the patient frame gives, after
the point-spread function, a Rayleigh-distributed envelope (mean/std = sqrt(pi / (4 - pi)) ~
1.91), and makes the speckle *move with the anatomy* under small probe motions instead of being
redrawn each frame -- the property speckle-tracking and learned policies depend on.

Storage and lookup. The field comes from one periodic ``n^3`` tile (``n`` a power of two, int8
re/im pairs, 512 KiB at ``n = 64`` so that the per-frame random gather stays in a core's L2
cache), smoothed slightly (periodic Gaussian, via FFT) so that the nearest-voxel lookup changes
continuously under sub-voxel motion. A periodic tile alone repeats every ``n`` voxels (6.4 mm):
an image plane passes near lattice vectors of the tiling however it is rotated, and the
envelope's autocorrelation then has off-centre peaks of 0.5-0.8. So the tissue-fixed space is
cut into cubic *cells* of one tile period, and each cell shows the tile under its own random
toroidal shift, drawn by hashing the cell's integer coordinates with the seed ("hashed lattice
cells"). Inside a cell the field is continuous and contains every tile voxel once (no repeat);
two cells show the same content only under a random relative shift, which an image plane meets
over at most the overlap of two cells, so no lag correlates over a whole image (peaks < 0.1,
as for random speckle). The cell faces are seams where the field jumps between independent
values -- invisible, as the scatterers of real tissue are independent there too. The field
stays a circular Gaussian of unit power, so the speckle statistics are unchanged. Against a
non-periodic field covering the neck (10^9 voxels at 0.1 mm) or a sum of several incommensurate
tiles (one gather per tile per sample), this costs one integer hash per sample inside the same
compiled gather and no memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .beam import FIXED_POINT_BITS, BeamGrid

__all__ = ["SpeckleConfig", "ScattererTexture"]

# Cell coordinates enter the hash key with this many bits per axis: 1024 cells of 6.4 mm
# (6.5 m) before the cell pattern itself repeats.
_CELL_KEY_BITS = 10
_CELL_KEY_MASK = (1 << _CELL_KEY_BITS) - 1
_U32 = 0xFFFFFFFF


def _seed_key(seed: int) -> int:
    """32-bit hash salt of a texture seed (distinct seeds give unrelated cell shifts)."""
    return int(np.random.default_rng([int(seed), 7]).integers(0, 2**32, dtype=np.uint64))


@njit(cache=True, nogil=True)
def _mix32(h: int) -> int:
    """A 32-bit avalanche finaliser ("lowbias32"); ``h`` and the result lie in [0, 2**32).

    int64 arithmetic with a 32-bit mask after each product: a product may wrap the int64, which
    keeps its low 32 bits exact, so this matches the numpy reference bit for bit.
    """
    h ^= h >> 16
    h = (h * 0x7FEB352D) & 0xFFFFFFFF
    h ^= h >> 15
    h = (h * 0x846CA68B) & 0xFFFFFFFF
    h ^= h >> 16
    return h


@njit(cache=True, nogil=True, inline="always")
def _texel(ux: int, uy: int, uz: int, h: int, bits: int) -> np.uint64:
    """Raveled tile index of fixed-point voxel ``(ux, uy, uz)`` in a cell of hash ``h``: the
    voxel shifted by ``bits`` bits of the hash per axis, wrapped into the tile."""
    mask = (1 << bits) - 1
    f = FIXED_POINT_BITS
    ix = ((ux >> f) + h) & mask
    iy = ((uy >> f) + (h >> bits)) & mask
    iz = ((uz >> f) + (h >> (2 * bits))) & mask
    # Unsigned: a non-negative index needs no wrap-around check in the gather.
    return np.uint64((ix << (2 * bits)) | (iy << bits) | iz)


@njit(cache=True, nogil=True)
def _gather_hashed(base: np.ndarray, plane: np.ndarray, flat: np.ndarray, bits: int, salt: int,
                   out: np.ndarray) -> None:
    """Tile values ``out[k, s, l]`` (uint16 re/im pairs) at the fixed-point voxel coordinates
    ``base[:, s, l] + plane[:, k]`` (``BeamGrid.fixed_point_terms``).

    Cell = voxel >> bits (arithmetic shift: floor, negative coordinates too); its hash gives the
    cell's shift of the tile. Neighbouring samples nearly always share a cell, so the hash is
    recomputed only when the cell changes. ``salt < 0``: no shifts (the plain periodic tile).
    """
    n_k, n_s, n_l = out.shape
    cell_shift = FIXED_POINT_BITS + bits
    for k in range(n_k):
        px, py, pz = np.int64(plane[0, k]), np.int64(plane[1, k]), np.int64(plane[2, k])
        last, h = np.int64(-1), np.int64(0)
        for s in range(n_s):
            for l in range(n_l):
                ux = np.int64(base[0, s, l]) + px
                uy = np.int64(base[1, s, l]) + py
                uz = np.int64(base[2, s, l]) + pz
                if salt >= 0:
                    packed = (((ux >> cell_shift) & _CELL_KEY_MASK)
                              | (((uy >> cell_shift) & _CELL_KEY_MASK) << _CELL_KEY_BITS)
                              | (((uz >> cell_shift) & _CELL_KEY_MASK) << (2 * _CELL_KEY_BITS)))
                    if packed != last:
                        last = packed
                        h = _mix32(packed ^ salt)
                out[k, s, l] = flat[_texel(ux, uy, uz, h, bits)]


@njit(cache=True, nogil=True)
def _scatter_hashed(base: np.ndarray, plane: np.ndarray, pairs: np.ndarray, bits: int, salt: int,
                    labels: np.ndarray, luts: np.ndarray, centre: int, scale: np.float32,
                    iq: np.ndarray, raw_centre: np.ndarray) -> None:
    """Gather and coherent elevation sum in one pass: ``iq[s, l] = sum_k luts[k, labels[k, s, l]]
    * t_k(s, l)`` with ``t_k`` the int8 (re, im) tile value of plane ``k`` (``pairs`` ``(n^3, 2)``
    int8), and ``raw_centre[s, l] = scale * t_centre(s, l)``. ``iq``/``raw_centre`` are
    ``(S, L, 2)`` float32 (complex64 viewed as pairs). The planes are summed in index order, in
    float32, so the result is bit-identical between runs and processes.
    """
    n_k, n_s, n_l = labels.shape
    cell_shift = FIXED_POINT_BITS + bits
    last = np.full(n_k, -1, dtype=np.int64)
    hk = np.zeros(n_k, dtype=np.int64)
    for s in range(n_s):
        for l in range(n_l):
            acc_re = np.float32(0.0)
            acc_im = np.float32(0.0)
            for k in range(n_k):
                ux = np.int64(base[0, s, l]) + plane[0, k]
                uy = np.int64(base[1, s, l]) + plane[1, k]
                uz = np.int64(base[2, s, l]) + plane[2, k]
                if salt >= 0:
                    packed = (((ux >> cell_shift) & _CELL_KEY_MASK)
                              | (((uy >> cell_shift) & _CELL_KEY_MASK) << _CELL_KEY_BITS)
                              | (((uz >> cell_shift) & _CELL_KEY_MASK) << (2 * _CELL_KEY_BITS)))
                    if packed != last[k]:
                        last[k] = packed
                        hk[k] = _mix32(packed ^ salt)
                i = _texel(ux, uy, uz, hk[k], bits)
                re = np.float32(pairs[i, 0])
                im = np.float32(pairs[i, 1])
                w = luts[k, labels[k, s, l]]
                acc_re += w * re
                acc_im += w * im
                if k == centre:
                    raw_centre[s, l, 0] = scale * re
                    raw_centre[s, l, 1] = scale * im
            iq[s, l, 0] = acc_re
            iq[s, l, 1] = acc_im


def cell_shifts(cells: np.ndarray, bits: int, salt: int) -> np.ndarray:
    """Reference (numpy) per-cell tile shift ``(N, 3)`` of integer cell coordinates ``(N, 3)``.

    Independent re-implementation of the hash in :func:`_gather_hashed`, used by
    :meth:`ScattererTexture.sample`.
    """
    c = np.asarray(cells, dtype=np.int64) & _CELL_KEY_MASK
    h = (c[:, 0] | (c[:, 1] << _CELL_KEY_BITS) | (c[:, 2] << (2 * _CELL_KEY_BITS))).astype(np.uint64) ^ np.uint64(salt)
    m = np.uint64(_U32)
    h ^= h >> np.uint64(16)
    h = (h * np.uint64(0x7FEB352D)) & m
    h ^= h >> np.uint64(15)
    h = (h * np.uint64(0x846CA68B)) & m
    h ^= h >> np.uint64(16)
    n_mask = np.uint64((1 << bits) - 1)
    b = np.uint64(bits)
    return np.stack([h & n_mask, (h >> b) & n_mask, (h >> (b + b)) & n_mask], axis=1).astype(np.int64)


@dataclass(frozen=True)
class SpeckleConfig:
    """Parameters of the scatterer texture.

    Attributes:
        size: Voxels per side of the periodic tile and of a hashed cell; a power of two in
            [16, 256]. Default 64: a 6.4 mm tile of 512 KiB (int8 pairs) that stays in a core's
            L2 cache, which halves the per-frame gather time against 128 (4 MiB).
        voxel_m: Voxel edge (m). Default 1e-4 (0.1 mm, below the ~0.2 mm axial resolution of
            an 8 MHz probe, so speckle size is set by the PSF, not by the texture).
        smoothing_voxels: Standard deviation (voxels) of the periodic Gaussian smoothing; the
            texture autocorrelation is then exp(-d^2 / (4 s^2)). Default 1.7: correlation 0.92
            between lookups 0.1 mm apart. (1.5 with the plain tile; the cell seams decorrelate
            ~2 % of the samples per 0.1 mm of motion, and the slightly smoother field keeps a
            0.1 mm move of the probe at the envelope correlation it had, ~0.85.)
        hashed_cells: Give every tile-sized cell of tissue its own random shift of the tile
            (module docstring). Default True. False leaves the plain periodic tile, whose
            speckle repeats every ``size`` voxels; it exists to measure that repetition.
    """

    size: int = 64
    voxel_m: float = 1e-4
    smoothing_voxels: float = 1.7
    hashed_cells: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.size, (int, np.integer)) or self.size < 16 or self.size > 256 or (
            self.size & (self.size - 1)
        ):
            raise ValueError(f"SpeckleConfig.size must be a power of two in [16, 256], got {self.size!r}")
        if not (math.isfinite(self.voxel_m) and 1e-6 <= self.voxel_m <= 1e-3):
            raise ValueError(f"SpeckleConfig.voxel_m must be in [1e-6, 1e-3] m, got {self.voxel_m!r}")
        if not (math.isfinite(self.smoothing_voxels) and 0.0 <= self.smoothing_voxels <= 8.0):
            raise ValueError(
                f"SpeckleConfig.smoothing_voxels must be in [0, 8], got {self.smoothing_voxels!r}"
            )
        if not isinstance(self.hashed_cells, (bool, np.bool_)):
            raise ValueError(f"SpeckleConfig.hashed_cells must be True or False, got {self.hashed_cells!r}")


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random proper rotation matrix (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


class ScattererTexture:
    """Tissue-fixed complex Gaussian scatterer field with unit mean power, ``E|t|^2 = 1``.

    The tile is stored quantised to interleaved int8 (real, imaginary) pairs: 2 bytes per
    voxel keep a 64^3 tile at 512 KiB, inside a core's L2 cache, which is what makes the
    per-frame random gather fast (complex64 would be 4x larger). ``scale`` converts back; the quantisation
    noise is ~40 dB below the field, far under the display dynamic range's floor.

    Args:
        config: Texture parameters.
        seed: Seed of the tile, its rotation and the cell shifts; equal seeds give identical
            textures.

    Attributes:
        quantised: ``(n, n, n, 2)`` int8 tile; ``flat`` is its uint16 raveled view.
        scale: Value of one int8 step (so ``t = scale * (re + 1j * im)``).
        rotation: ``(3, 3)`` rotation applied to patient coordinates before the lookup.
        offset_m: ``(3,)`` translation (m) applied after the rotation (randomises the phase).
        salt: 32-bit hash salt of the cell shifts (derived from the seed).
    """

    def __init__(self, config: SpeckleConfig = SpeckleConfig(), seed: int = 0) -> None:
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.config = config
        rng = np.random.default_rng(seed)
        n = config.size
        field = rng.standard_normal((n, n, n), dtype=np.float32) + 1j * rng.standard_normal(
            (n, n, n), dtype=np.float32
        )
        if config.smoothing_voxels > 0:
            # Periodic Gaussian low-pass in the Fourier domain keeps the volume tileable.
            k = np.fft.fftfreq(n).astype(np.float32)
            s = config.smoothing_voxels
            g = np.exp(-2.0 * (math.pi * s) ** 2 * k**2).astype(np.float32)
            spec = np.fft.fftn(field.astype(np.complex64))
            spec *= g[:, None, None] * g[None, :, None] * g[None, None, :]
            field = np.fft.ifftn(spec)
        field = field.astype(np.complex64)
        field /= np.sqrt(np.mean(np.abs(field) ** 2)).astype(np.float32)
        # Per component std is 1/sqrt(2); 4.2 std fit in +-127, so clipping is negligible.
        step = 4.2 / math.sqrt(2.0) / 127.0
        q = np.empty((n, n, n, 2), dtype=np.int8)
        q[..., 0] = np.clip(np.rint(field.real / step), -127, 127)
        q[..., 1] = np.clip(np.rint(field.imag / step), -127, 127)
        del field
        self.quantised: np.ndarray = q
        self.flat: np.ndarray = q.view(np.uint16).reshape(-1)
        power = float(np.mean(q.astype(np.float32) ** 2) * 2.0)
        self.scale = float(1.0 / math.sqrt(power))  # exact unit power after quantisation
        self.rotation: np.ndarray = _random_rotation(rng)
        self.offset_m: np.ndarray = rng.uniform(0.0, n * config.voxel_m, size=3)
        self._bits = int(math.log2(n))
        self.salt = _seed_key(int(seed)) if config.hashed_cells else 0
        self._salt_arg = self.salt if config.hashed_cells else -1  # the kernels' "no shifts"

    @property
    def size(self) -> int:
        """Voxels per side."""
        return self.config.size

    def voxel_affine(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, b)`` mapping patient points (m) to continuous voxel coordinates ``A @ p + b``."""
        inv = 1.0 / self.config.voxel_m
        return self.rotation * inv, self.offset_m * inv

    def lookup(
        self,
        beam: BeamGrid,
        rotation: np.ndarray,
        translation: np.ndarray,
        displacement_m: np.ndarray | None,
        out: np.ndarray,
    ) -> np.ndarray:
        """Quantised field ``(K, S, L)`` uint16 (int8 re/im pairs) at every beam sample of a pose.

        View the result as ``int8 (K, S, L, 2)`` and multiply by :attr:`scale` for the field.
        Same nearest-voxel rule as :meth:`sample`, through fixed-point index arithmetic.
        """
        if out.shape != beam.shape or out.dtype != np.uint16 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous uint16 array of shape {beam.shape}")
        base, plane = self._terms(beam, rotation, translation, displacement_m)
        _gather_hashed(base, plane, self.flat, self._bits, self._salt_arg, out)
        return out

    def scatter(
        self,
        beam: BeamGrid,
        rotation: np.ndarray,
        translation: np.ndarray,
        displacement_m: np.ndarray | None,
        labels: np.ndarray,
        luts: np.ndarray,
        iq: np.ndarray,
        raw_centre: np.ndarray,
    ) -> None:
        """Echogenicity-weighted coherent sum over the elevation planes, fused with the lookup.

        ``iq[s, l] = sum_k luts[k, labels[k, s, l]] * q_k(s, l)`` where ``q_k`` is the int8 field
        of plane ``k`` (what :meth:`lookup` returns), so ``luts`` carries the beam-profile weight
        and :attr:`scale`; ``raw_centre`` gets the unit-power field ``scale * q`` of the centre
        plane. One compiled pass, no ``(K, S, L)`` intermediate.

        Args:
            beam, rotation, translation, displacement_m: As in :meth:`lookup`.
            labels: ``(K, S, L)`` uint8 label of every sample.
            luts: ``(K, 256)`` float32 weight per plane and label.
            iq, raw_centre: ``(S, L)`` complex64 outputs (C-contiguous).
        """
        k, s, l = beam.shape
        if labels.shape != beam.shape or labels.dtype != np.uint8:
            raise ValueError(f"labels must be uint8 of shape {beam.shape}, got {labels.dtype} {labels.shape}")
        if luts.shape != (k, 256) or luts.dtype != np.float32:
            raise ValueError(f"luts must be float32 of shape {(k, 256)}, got {luts.dtype} {luts.shape}")
        for name, arr in (("iq", iq), ("raw_centre", raw_centre)):
            if arr.shape != (s, l) or arr.dtype != np.complex64 or not arr.flags.c_contiguous:
                raise ValueError(f"{name} must be a C-contiguous complex64 array of shape {(s, l)}")
        base, plane = self._terms(beam, rotation, translation, displacement_m)
        _scatter_hashed(base, plane, self.quantised.reshape(-1, 2), self._bits, self._salt_arg, labels, luts,
                        beam.centre, np.float32(self.scale), iq.view(np.float32).reshape(s, l, 2),
                        raw_centre.view(np.float32).reshape(s, l, 2))

    def _terms(self, beam: BeamGrid, rotation: np.ndarray, translation: np.ndarray,
               displacement_m: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.voxel_affine()
        base, plane, _, _ = beam.fixed_point_terms(a @ rotation, a @ translation + b, displacement_m)
        return base, plane.astype(np.int64)

    def sample(self, points_m: np.ndarray) -> np.ndarray:
        """Field values (complex64) at patient points ``(N, 3)`` (m), nearest voxel.

        Reference path (float arithmetic) that tests compare the fast lookup against.
        """
        pts = np.asarray(points_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        a, b = self.voxel_affine()
        v = np.floor(pts @ a.T + b).astype(np.int64)
        n = self.config.size
        if self.config.hashed_cells:
            v += cell_shifts(v // n, self._bits, self.salt)
        i = v & (n - 1)
        q = self.quantised[i[:, 0], i[:, 1], i[:, 2]].astype(np.float32)
        return ((q[:, 0] + 1j * q[:, 1]) * self.scale).astype(np.complex64)
