"""A uniform tissue-mimicking phantom: one tissue below a flat skin, no structures.

A quality-assurance phantom is how a real scanner's speckle statistics are measured; this one
does the same for the renderer. It satisfies the part of the ``ultrahit.anatomy.Anatomy``
interface that :class:`~ultrahit.ultrasound.UltrasoundRenderer` uses (label grid, exact
labels, skin signed distance, a jugular vein that never enters the phantom), so a frame of it
is pure speckle plus the deterministic gain chain: the reference for the Rayleigh statistics
and for "the speckle never repeats" (``tests/ultrasound/test_renderer.py``, ``bench/bench_renderer.py``).

Frame ``P`` as the anatomy's: the skin is the plane ``z = 0``, tissue fills ``z < 0``; a probe
looking straight in has its beam (probe ``z``) along patient ``-z``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

__all__ = ["UniformPhantom", "phantom_pose"]

# Labels (ultrahit.anatomy.Tissue ids) used here; kept numeric so that this module stays free
# of the anatomy package (the renderer's lower layer).
_OUTSIDE = 0
_SOFT = 4


@dataclass
class _Line:
    """The minimal vessel the renderer asks for: a centreline (outside the phantom) and a wall."""

    centerline: np.ndarray
    radius: float = 1e-3
    wall: float = 0.3e-3


@dataclass
class UniformPhantom:
    """A block of one tissue label under the flat skin ``z = 0`` (metres).

    Args:
        tissue: Label id filling ``z < 0``. Default 4 (``Tissue.SOFT``, echogenicity 1).
        half_width_m: Half extent of the voxelised block along ``x`` and ``y`` (m). Default 0.05.
        depth_m: Depth of the voxelised block (m). Default 0.06, more than any preset's depth.
        spacing_m: Label-grid spacing (m). Default 5e-4: a uniform block needs no detail.
    """

    tissue: int = _SOFT
    half_width_m: float = 0.05
    depth_m: float = 0.06
    spacing_m: float = 5e-4
    vessels: dict = field(init=False)
    grid: SimpleNamespace = field(init=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.tissue, (int, np.integer)) and 1 <= int(self.tissue) < 128):
            raise ValueError(f"tissue must be a tissue label id in [1, 127], got {self.tissue!r}")
        for name in ("half_width_m", "depth_m", "spacing_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"UniformPhantom.{name} must be a positive number of metres, got {v!r}")
        h = float(self.spacing_m)
        n_xy = int(np.ceil(2 * self.half_width_m / h)) + 1
        n_z = int(np.ceil(self.depth_m / h)) + 2
        origin = np.array([-self.half_width_m, -self.half_width_m, -(n_z - 2) * h])
        zc = origin[2] + h * np.arange(n_z)
        labels = np.empty((n_xy, n_xy, n_z), dtype=np.uint8)
        labels[...] = np.where(zc < 0.0, np.uint8(self.tissue), np.uint8(_OUTSIDE))[None, None, :]
        self.grid = SimpleNamespace(origin=origin, spacing=h, labels=labels)
        # The renderer caches the jugular vein's compressible voxels; this one lies beyond the
        # block (x past its end), so there are none.
        far = self.half_width_m + 0.05
        self.vessels = {"IJV": _Line(np.array([[far, 0.0, -0.01], [far + 0.01, 0.0, -0.01]]))}

    def labels_at(self, pts: np.ndarray, ijv_compression: float = 0.0) -> np.ndarray:
        """Exact labels at patient points ``(N, 3)``: the tissue below the skin, else outside."""
        p = np.asarray(pts, dtype=float).reshape(-1, 3)
        return np.where(p[:, 2] < 0.0, np.uint8(self.tissue), np.uint8(_OUTSIDE))

    def skin_signed_distance(self, pts: np.ndarray) -> np.ndarray:
        """Signed distance (m) to the skin plane, > 0 outside."""
        return np.asarray(pts, dtype=float).reshape(-1, 3)[:, 2].copy()

    def skin_normal(self, pts: np.ndarray) -> np.ndarray:
        """Outward skin normal at each point (always ``+z``)."""
        n = len(np.asarray(pts, dtype=float).reshape(-1, 3))
        return np.tile([0.0, 0.0, 1.0], (n, 1))

    def ijv_compression(self, force_n: float) -> float:
        """No vein to compress."""
        return 0.0

    def ijv_section(self, x: float, compression: float = 0.0) -> tuple[np.ndarray, float, float]:
        """Section of the (absent) vein: a small circle beyond the block."""
        c = self.vessels["IJV"].centerline[0]
        return np.array([float(x), c[1], c[2]]), 1e-3, 1e-3


def phantom_pose(yaw_rad: float = 0.0, tilt_rad: float = 0.0, xy_m: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Probe pose on the phantom's skin: beam along ``-z`` (straight in), turned by ``yaw_rad``
    about the beam and then tilted by ``tilt_rad`` about the array axis (probe ``y``), which
    keeps every element on the skin; the face centre at ``(x, y, 0)``."""
    base = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # probe z = -patient z
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    c, s = np.cos(tilt_rad), np.sin(tilt_rad)
    tilt = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    T = np.eye(4)
    T[:3, :3] = base @ yaw @ tilt
    T[:2, 3] = xy_m
    return T


def off_centre_autocorrelation(envelope: np.ndarray, pitch_m: tuple[float, float], exclude_m: float = 1.5e-3,
                               max_lag_fraction: float = 0.4) -> tuple[float, tuple[float, float]]:
    """Largest normalised autocorrelation of an envelope image away from zero lag.

    Repeating speckle (a periodic scatterer texture) shows as off-centre peaks; fully random
    speckle of this size stays below ~0.1 everywhere outside the speckle spot itself.

    Args:
        envelope: ``(rows, cols)`` envelope (or any image) of uniform tissue.
        pitch_m: ``(row, col)`` sample spacing (m).
        exclude_m: Lags closer than this (m, elliptic distance) to zero are the speckle spot
            and are ignored. Default 1.5 mm, several PSF widths.
        max_lag_fraction: Largest lag considered, as a fraction of the image size along each
            axis (larger lags rest on too few overlapping samples). Default 0.4.

    Returns:
        ``(peak, (row_lag_m, col_lag_m))``: the largest correlation and where it lies.
    """
    e = np.asarray(envelope, dtype=np.float64)
    if e.ndim != 2 or min(e.shape) < 8:
        raise ValueError(f"envelope must be a 2-D image of at least 8x8 samples, got shape {e.shape}")
    if not 0.0 < max_lag_fraction <= 0.9:
        raise ValueError(f"max_lag_fraction must be in (0, 0.9], got {max_lag_fraction!r}")
    r, c = e.shape
    x = e - e.mean()
    fr, fc = 2 * r, 2 * c  # zero padding: linear (not circular) correlation
    spec = np.fft.rfft2(x, s=(fr, fc))
    acf = np.fft.irfft2(spec * np.conj(spec), s=(fr, fc))
    ones = np.fft.rfft2(np.ones_like(x), s=(fr, fc))
    overlap = np.fft.irfft2(ones * np.conj(ones), s=(fr, fc))
    acf = np.fft.fftshift(acf / np.maximum(np.rint(overlap), 1.0)) / x.var()
    lr = np.fft.fftshift(np.fft.fftfreq(fr, 1.0 / fr))[:, None]
    lc = np.fft.fftshift(np.fft.fftfreq(fc, 1.0 / fc))[None, :]
    dist = np.hypot(lr * pitch_m[0], lc * pitch_m[1])
    keep = (dist >= exclude_m) & (np.abs(lr) <= max_lag_fraction * r) & (np.abs(lc) <= max_lag_fraction * c)
    masked = np.where(keep, acf, -np.inf)
    i = np.unravel_index(int(np.argmax(masked)), masked.shape)
    return float(masked[i]), (float(lr[i[0], 0] * pitch_m[0]), float(lc[0, i[1]] * pitch_m[1]))
