"""Per-label acoustic lookup tables and the deterministic part of the echo model:
cumulative attenuation and transmission loss down each beam line, and specular reflection at
impedance jumps with its angle dependence.

Everything that depends only on the labels of two neighbouring samples (reflection
coefficient, transmission loss, attenuation) is tabulated per label *pair*, so a frame needs
two table lookups (``cv2.LUT``) and one cumulative sum (``cv2.integral``) instead of a chain of
float operations. Per-frame work is on ``(S, L)`` float32 arrays with buffers allocated once.
"""

from __future__ import annotations

import math
from typing import Mapping

import cv2
import numpy as np

from .probe import ProbeSpec

__all__ = ["AcousticTables", "EchoModel", "GEL_LABEL", "DYNAMIC_BIT", "N_ACOUSTIC_LABELS", "aligned_empty"]

# Extra label (beyond the anatomy's ids) for coupling gel between the probe face and the skin.
GEL_LABEL = 13
# Labels 0..14 (13 gel, 14 the renderer's arterial media, see walls.py) fit in 4 bits, so a
# neighbour pair (a << 4) | b fits one uint8 table index.
N_ACOUSTIC_LABELS = 15
# High bit of the renderer's private label volume: "ask the anatomy, this voxel can change"
# (the compressible jugular vein). Tissue ids are < 128.
DYNAMIC_BIT = 0x80
# Coupling gel (aquasonic-like): water impedance, negligible attenuation, anechoic.
_GEL_IMPEDANCE_MRAYL = 1.52
# Largest power reflection used in the transmission loss; R^2 -> 1 (air) would give log(0).
_MAX_R2 = 0.999999
# Round-trip loss (dB) per sample is capped: deeper than ~200 dB everything is black anyway,
# and the cap bounds the float32 running sum of the integral image.
_MAX_LOSS_DB_PER_SAMPLE = 8.0


# Alignment (bytes) of every per-frame buffer handed to OpenCV.
_ALIGN = 64


def aligned_empty(shape: int | tuple[int, ...], dtype: np.dtype | type = np.float32) -> np.ndarray:
    """Uninitialised C-contiguous array whose data starts on a 64-byte boundary.

    OpenCV's SIMD kernels process an unaligned head or tail with scalar code whose rounding can
    differ in the last bit (``cv2.magnitude``, ``cv2.exp``); numpy's own allocations are
    aligned differently from one process to the next. With every buffer on the same boundary
    the same code paths run everywhere, so frames are bit-identical between processes.
    """
    dt = np.dtype(dtype)
    n = int(np.prod(shape))
    raw = np.empty(n * dt.itemsize + _ALIGN, dtype=np.uint8)
    start = (-raw.ctypes.data) % _ALIGN
    return raw[start : start + n * dt.itemsize].view(dt).reshape(shape)


class AcousticTables:
    """Lookup tables indexed by label id or by label pair ``(upper << 4) | lower``.

    Attributes:
        echo: ``(256,)`` mean scatter amplitude (echogenicity) per label (dynamic bit included).
        impedance: ``(N_ACOUSTIC_LABELS,)`` acoustic impedance (MRayl); ``GEL_LABEL`` is gel.
        atten_db_per_sample: ``(N_ACOUSTIC_LABELS,)`` round-trip attenuation (dB) over one
            axial sample at the probe's centre frequency.
        pair_reflection: ``(256,)`` ``|R|`` of the interface below the upper label.
        pair_increment: ``(256,)`` round-trip loss (nepers, <= 0) added by the upper sample:
            its attenuation plus the two-way transmission loss ``1 - R^2`` of the interface below.
        pair_half: ``(256,)`` the part of ``pair_increment`` not yet suffered at the upper
            sample's own centre (nepers, <= 0): half its attenuation and the transmission loss
            of the interface below it.
    """

    def __init__(self, tissue_props: Mapping[object, object], probe: ProbeSpec,
                 extra_labels: Mapping[int, tuple[float, float, float]] | None = None) -> None:
        """``extra_labels``: renderer-internal labels beyond the gel, id -> (echogenicity,
        impedance MRayl, attenuation dB/cm/MHz)."""
        self.echo = np.zeros(256, dtype=np.float32)
        z = np.full(N_ACOUSTIC_LABELS, _GEL_IMPEDANCE_MRAYL)
        att = np.zeros(N_ACOUSTIC_LABELS)
        for tissue, props in tissue_props.items():
            i = int(tissue)  # type: ignore[call-overload]
            if not 0 <= i < GEL_LABEL:
                raise ValueError(f"tissue id {i} does not fit the renderer's label tables (0..{GEL_LABEL - 1})")
            for j in (i, i | DYNAMIC_BIT):
                self.echo[j] = float(props.echogenicity)  # type: ignore[attr-defined]
            z[i] = float(props.impedance_mrayl)  # type: ignore[attr-defined]
            att[i] = float(props.attenuation_db_cm_mhz)  # type: ignore[attr-defined]
        for i, (echo, imp, atten) in (extra_labels or {}).items():
            if not GEL_LABEL < int(i) < N_ACOUSTIC_LABELS:
                raise ValueError(f"extra label id {i} must lie in ({GEL_LABEL}, {N_ACOUSTIC_LABELS})")
            self.echo[int(i)], z[int(i)], att[int(i)] = echo, imp, atten
        if np.any(z <= 0) or np.any(att < 0) or np.any(self.echo < 0):
            raise ValueError("tissue properties need impedance > 0, attenuation >= 0 and echogenicity >= 0")
        self.echo[GEL_LABEL] = 0.0
        self.impedance = z.astype(np.float32)
        dz_cm = probe.depth_m / probe.axial_samples * 100.0
        self.atten_db_per_sample = (2.0 * probe.center_freq_mhz * dz_cm * att).astype(np.float32)

        upper, lower = np.divmod(np.arange(256), 16)
        valid = (upper < N_ACOUSTIC_LABELS) & (lower < N_ACOUSTIC_LABELS)
        u, v = np.where(valid, upper, 0), np.where(valid, lower, 0)
        r = (z[v] - z[u]) / (z[v] + z[u])
        trans_db = -20.0 * np.log10(1.0 - np.minimum(r * r, _MAX_R2))
        att_db = self.atten_db_per_sample.astype(float)[u]
        inc_db = np.minimum(att_db + trans_db, _MAX_LOSS_DB_PER_SAMPLE)
        half_db = np.minimum(0.5 * att_db + trans_db, inc_db)
        to_np = -math.log(10.0) / 20.0
        self.pair_reflection = np.where(valid, np.abs(r), 0.0).astype(np.float32)
        self.pair_increment = np.where(valid, inc_db * to_np, 0.0).astype(np.float32)
        self.pair_half = np.where(valid, half_db * to_np, 0.0).astype(np.float32)


class EchoModel:
    """Attenuation map and specular echoes of one frame from its centre-plane labels.

    Args:
        tables: Label lookup tables.
        probe: Probe (sample spacing, specular settings).
    """

    def __init__(self, tables: AcousticTables, probe: ProbeSpec) -> None:
        self.tables = tables
        self.probe = probe
        s, l = probe.axial_samples, probe.n_lines
        self.dz = probe.depth_m / s
        self.dy = probe.footprint_m / l
        self._acoustic = aligned_empty((s, l), np.uint8)
        self._pair = aligned_empty((s, l), np.uint8)
        gap_m = (probe.coupling_gap_mm + probe.max_conform_mm) * 1e-3
        self._gel_rows = min(s, int(math.ceil(2.0 * gap_m / self.dz)) + 2)
        self._imp_lut = np.full(256, _GEL_IMPEDANCE_MRAYL, dtype=np.float32)
        self._imp_lut[:N_ACOUSTIC_LABELS] = tables.impedance
        self._inc = aligned_empty((s, l), np.float32)
        self._half = aligned_empty((s, l), np.float32)
        self._r = aligned_empty((s, l), np.float32)
        self._z = aligned_empty((s, l), np.float32)
        self.gain = aligned_empty((s, l), np.float32)
        self.specular = aligned_empty((s, l), np.float32)
        # Sobel derivatives are per pixel; scale the lateral one so both are per metre.
        self._lateral_scale = np.float32(self.dz / self.dy)
        self._spec_gain = np.float32(probe.specular_gain)
        self._half_exp = 0.5 * probe.specular_exponent

    def _acoustic_labels(self, labels_c: np.ndarray) -> np.ndarray:
        """Labels with the OUTSIDE samples above a line's first tissue turned into gel.

        Deeper ``OUTSIDE`` samples (the beam leaving the body) keep the air impedance and shadow.
        A gel layer can only be as thick as the largest gap that still couples, so only the top
        ``_gel_rows`` rows are searched.
        """
        if np.all(labels_c[0] != 0):  # the usual case: every line starts in the skin
            return labels_c
        np.copyto(self._acoustic, labels_c)
        top = labels_c[: self._gel_rows]
        entered = np.logical_or.accumulate(top != 0, axis=0)
        np.copyto(self._acoustic[: self._gel_rows], np.uint8(GEL_LABEL), where=~entered)
        return self._acoustic

    def compute(self, labels_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Amplitude gain and specular amplitude maps ``(S, L)`` for centre-plane labels.

        Returns:
            ``(gain, specular)`` float32 views of internal buffers: ``gain`` is the round-trip
            amplitude factor from attenuation and interface transmission losses accumulated from
            the face to each sample; ``specular`` is the coherent echo amplitude (before
            ``gain``) at each interface, ``specular_gain * |R| * cos(theta) ** exponent``.
        """
        t = self.tables
        lab = self._acoustic_labels(labels_c)
        # Pair index of each sample with the one below it (the last row pairs with itself).
        np.left_shift(lab, 4, out=self._pair)
        self._pair[:-1] += lab[1:]
        self._pair[-1] += lab[-1]
        cv2.LUT(self._pair, t.pair_increment, dst=self._inc)
        cv2.LUT(self._pair, t.pair_half, dst=self._half)
        # Running sum down each line via the integral image (column differences).
        integ = cv2.integral(self._inc, sdepth=cv2.CV_32F)
        cv2.subtract(integ[1:, 1:], integ[1:, :-1], dst=self.gain)
        # Loss at a sample's centre: everything above it plus half its own attenuation, i.e.
        # the running sum minus the part of its own increment it has not suffered yet.
        self.gain -= self._half
        # Below ~-220 dB the gain is black anyway; clamping avoids exp()'s slow denormal path.
        np.maximum(self.gain, np.float32(-25.0), out=self.gain)
        cv2.exp(self.gain, dst=self.gain)

        # Angle dependence: interface normal from the (Sobel-smoothed) impedance gradient.
        cv2.LUT(lab, self._imp_lut, dst=self._z)
        gz = cv2.Sobel(self._z, cv2.CV_32F, 0, 1, ksize=5)
        gy = cv2.Sobel(self._z, cv2.CV_32F, 1, 0, ksize=5)
        gy *= self._lateral_scale
        cv2.multiply(gz, gz, dst=gz)
        cv2.multiply(gy, gy, dst=gy)
        gy += gz
        gy += np.float32(1e-12)
        cv2.divide(gz, gy, dst=gz)  # cos^2(theta)
        if self._half_exp == 2.0:
            cv2.multiply(gz, gz, dst=gz)
        elif self._half_exp != 1.0:
            cv2.pow(gz, self._half_exp, dst=gz)
        cv2.LUT(self._pair, t.pair_reflection, dst=self.specular)
        cv2.multiply(self.specular, gz, dst=self.specular, scale=float(self._spec_gain))
        return self.gain, self.specular
