"""Tissue-fixed scatterer texture: a tileable 3-D complex Gaussian field in patient coordinates.

Speckle is the interference of many sub-resolution scatterers. Modelling it as a circular
complex Gaussian field (the sum of many random phasors) fixed to the patient frame gives, after
the point-spread function, a Rayleigh-distributed envelope (mean/std = sqrt(pi / (4 - pi)) ~
1.91), and makes the speckle *move with the anatomy* under small probe motions instead of being
redrawn each frame -- the property speckle-tracking and learned policies depend on.

The field is stored as a periodic ``n^3`` complex64 volume (``n`` a power of two so that the
wrap is a bit mask). It is smoothed slightly (periodic Gaussian, via FFT) so that the nearest-
voxel lookup used per frame changes continuously under sub-voxel motion. Lookups go through a
fixed random rotation so that an image plane, which in general contains no lattice vector of
the rotated tiling, shows no visible repetition of the tile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .beam import BeamGrid

__all__ = ["SpeckleConfig", "ScattererTexture"]

# Fixed-point fraction bits of the per-frame integer index arithmetic (see ScattererTexture).
FIXED_POINT_BITS = 16


@dataclass(frozen=True)
class SpeckleConfig:
    """Parameters of the scatterer texture.

    Attributes:
        size: Voxels per side of the periodic cube; a power of two in [16, 256]. Default 64:
            a 6.4 mm tile of 512 KiB (int8 pairs) that stays in a core's L2 cache, which halves
            the per-frame gather time against 128 (4 MiB). The lookup rotation hides the tiling.
        voxel_m: Voxel edge (m). Default 1e-4 (0.1 mm, below the ~0.2 mm axial resolution of
            an 8 MHz probe, so speckle size is set by the PSF, not by the texture).
        smoothing_voxels: Standard deviation (voxels) of the periodic Gaussian smoothing; the
            texture autocorrelation is then exp(-d^2 / (4 s^2)). Default 1.5, which keeps the
            correlation between lookups 0.1 mm apart near 0.9.
    """

    size: int = 64
    voxel_m: float = 1e-4
    smoothing_voxels: float = 1.5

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


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random proper rotation matrix (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


class ScattererTexture:
    """Periodic complex Gaussian scatterer field with unit mean power, ``E|t|^2 = 1``.

    The field is stored quantised to interleaved int8 (real, imaginary) pairs: 2 bytes per
    voxel keep a 64^3 tile at 512 KiB, inside a core's L2 cache, which is what makes the
    per-frame random gather fast (complex64 would be 4x larger). ``scale`` converts back; the quantisation
    noise is ~40 dB below the field, far under the display dynamic range's floor.

    Args:
        config: Texture parameters.
        seed: Seed of the field and of its rotation; equal seeds give identical textures.

    Attributes:
        quantised: ``(n, n, n, 2)`` int8 field; ``flat`` is its uint16 raveled view for ``np.take``.
        scale: Value of one int8 step (so ``t = scale * (re + 1j * im)``).
        rotation: ``(3, 3)`` rotation applied to patient coordinates before the lookup.
        offset_m: ``(3,)`` translation (m) applied after the rotation (randomises the phase).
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
        bits = int(math.log2(n))
        mask = n - 1
        # ((u >> F) & mask) << shift == (u >> (F - shift)) & (mask << shift): one shift and one
        # mask per axis build the raveled index directly (row-major, x slowest).
        self._shifts = np.array([FIXED_POINT_BITS - 2 * bits, FIXED_POINT_BITS - bits, FIXED_POINT_BITS],
                                dtype=np.int32).reshape(3, 1, 1, 1)
        self._masks = np.array([mask << (2 * bits), mask << bits, mask], dtype=np.int32).reshape(3, 1, 1, 1)
        self._idx: np.ndarray | None = None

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
        beam: "BeamGrid",
        rotation: np.ndarray,
        translation: np.ndarray,
        displacement_m: np.ndarray | None,
        out: np.ndarray,
    ) -> np.ndarray:
        """Quantised field ``(K, S, L)`` uint16 (int8 re/im pairs) at every beam sample of a pose.

        View the result as ``int8 (K, S, L, 2)`` and multiply by :attr:`scale` for the field.
        Same nearest-voxel rule as :meth:`sample`, through fixed-point index arithmetic.
        """
        a, b = self.voxel_affine()
        ax, _, _ = beam.fixed_point_coords(a @ rotation, a @ translation + b, displacement_m)
        if self._idx is None or self._idx.shape != ax.shape[1:]:
            self._idx = np.empty(ax.shape[1:], dtype=np.intp)
        np.right_shift(ax, self._shifts, out=ax)
        np.bitwise_and(ax, self._masks, out=ax)
        np.bitwise_or(ax[0], ax[1], out=self._idx)
        np.bitwise_or(self._idx, ax[2], out=self._idx)
        return np.take(self.flat, self._idx, out=out)

    def sample(self, points_m: np.ndarray) -> np.ndarray:
        """Field values (complex64) at patient points ``(N, 3)`` (m), nearest voxel.

        Reference path (float arithmetic) that tests compare the fast lookup against.
        """
        pts = np.asarray(points_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        a, b = self.voxel_affine()
        v = pts @ a.T + b
        i = np.floor(v).astype(np.int64) & (self.config.size - 1)
        n = self.config.size
        q = self.quantised[i[:, 0], i[:, 1], i[:, 2]].astype(np.float32)
        return ((q[:, 0] + 1j * q[:, 1]) * self.scale).astype(np.complex64)
