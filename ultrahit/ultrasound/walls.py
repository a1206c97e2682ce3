"""Layers of the arterial wall as the beam sees them: the intima-media "double line".

A B-mode image of a healthy carotid shows each wall, the far wall most clearly, as two bright
lines separated by a dark band: the lumen-intima echo, the hypoechoic media, and the bright
media-adventitia interface and adventitia (the intima-media thickness, IMT, is measured between
the two lines, ~0.5-0.8 mm in adults). The anatomy labels the whole wall ``WALL``; here, per
frame, the wall samples of each beam line that lie between ``intima_mm`` and
``intima_mm + media_mm`` from an arterial lumen (above it: the far wall; below it: the near
wall) become the renderer-internal label ``MEDIA_LABEL``, darker and with its own impedance,
so the speckle and the specular echoes draw the double line. Distances run along the beam,
which is what the image shows, and are rounded to the label samples the renderer marks (every
``label_axial_decimation``-th axial sample: 0.31 mm with the default probe, so the default
media covers 0.31-0.62 mm from the lumen). One compiled pass over the labels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["MEDIA_LABEL", "WallLayers", "mark_media"]

# Renderer-internal label of the tunica media (after the anatomy's 0..12 and the gel's 13).
MEDIA_LABEL = 14
# Anatomy label ids (ultrahit.anatomy.Tissue) the layering needs; numeric to keep this module
# free of the anatomy package.
_WALL = 8
_ARTERY_LO, _N_ARTERY = 9, 3  # CCA, ICA, ECA (9..11); the jugular vein's thin wall has no visible IMT


@dataclass(frozen=True)
class WallLayers:
    """Arterial wall layering (millimetres along the beam from the lumen).

    Attributes:
        enabled: Draw the intima-media pattern. Default True; False renders the wall as one
            uniform bright layer.
        intima_mm: Bright layer next to the lumen (the first line). Default 0.15.
        media_mm: Hypoechoic media beyond it. Default 0.35 (IMT 0.5 mm, a healthy adult; the
            anatomy's walls are 0.7-0.9 mm, which leaves the adventitia its bright rest).
        media_echogenicity: Speckle amplitude of the media relative to soft tissue. Default 0.2.
        media_impedance_mrayl: Acoustic impedance of the media (MRayl). Default 1.62, near
            blood's (1.61) against the wall's 1.75, so that the media-adventitia interface
            echoes (the second line) as strongly as the lumen-intima one.
    """

    enabled: bool = True
    intima_mm: float = 0.15
    media_mm: float = 0.35
    media_echogenicity: float = 0.2
    media_impedance_mrayl: float = 1.62

    def __post_init__(self) -> None:
        for name in ("intima_mm", "media_mm", "media_echogenicity", "media_impedance_mrayl"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"WallLayers.{name} must be a finite number >= 0, got {v!r}")
        if self.media_impedance_mrayl <= 0:
            raise ValueError(f"WallLayers.media_impedance_mrayl must be > 0, got {self.media_impedance_mrayl!r}")

    def sample_range(self, sample_m: float) -> tuple[int, int]:
        """Media as ``[first, last)`` sample counts from the lumen (1 = the first wall sample)."""
        first = int(math.floor(self.intima_mm * 1e-3 / sample_m + 0.5)) + 1
        last = int(math.floor((self.intima_mm + self.media_mm) * 1e-3 / sample_m + 0.5)) + 1
        return max(first, 2), max(last, max(first, 2))


@njit(cache=True, nogil=True)
def _mark(labels: np.ndarray, first: int, last: int, media: int) -> None:
    """Media = wall samples ``j`` in ``[first, last)`` samples past an arterial lumen sample
    with only wall between (below the lumen: the far wall; above it: the near wall).

    Written without state along the lines so that the loop over the lines vectorises: for each
    sample the ``last`` samples above and below are tested directly.
    """
    n_k, n_s, n_l = labels.shape
    src = labels.copy()  # decisions on the unmodified labels
    for k in range(n_k):
        for s in range(n_s):
            for l in range(n_l):
                v = src[k, s, l]
                hit = False
                if v == _WALL:
                    for sign in (-1, 1):  # -1: lumen above (far wall), +1: lumen below (near wall)
                        wall_between = True
                        for j in range(1, last):
                            t = s + sign * j
                            if t < 0 or t >= n_s:
                                break
                            u = src[k, t, l]
                            if j >= first and wall_between and u - _ARTERY_LO < _N_ARTERY and u >= _ARTERY_LO:
                                hit = True
                            wall_between = wall_between and u == _WALL
                if hit:
                    labels[k, s, l] = media


def mark_media(labels: np.ndarray, layers: WallLayers, sample_m: float) -> np.ndarray:
    """Relabel, in place, the media of every arterial wall in ``labels`` ``(K, S, L)`` uint8
    (axial samples ``sample_m`` apart) as :data:`MEDIA_LABEL`; returns ``labels``."""
    if labels.ndim != 3 or labels.dtype != np.uint8:
        raise ValueError(f"labels must be a (K, S, L) uint8 array, got {labels.dtype} {labels.shape}")
    if layers.enabled and layers.media_mm > 0:
        first, last = layers.sample_range(sample_m)
        if last > first:
            _mark(labels, first, last, MEDIA_LABEL)
    return labels
