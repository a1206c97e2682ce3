"""What a sonographer expects on the live B-mode image: a depth scale in cm, the orientation
marker, and (simulation only, off by default) labels on the vessels.

The display frames are annotated here, once per frame and view, for the operator page
(``/api/ws/frames``, ``/api/image.png?annotate=1``) and the viser panel. Recorded frames never
pass through here: datasets keep the plain image.

Geometry: row 0 is the probe face, rows span ``depth_mm``; columns span the probe footprint
along its ``y`` axis, the orientation marker's side (probe ``-y``) on the image's left.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ultrahit.anatomy.tissues import Tissue

#: Lumens that get a label, with the colour (BGR) of their text.
VESSEL_LABELS: tuple[tuple[Tissue, str, tuple[int, int, int]], ...] = (
    (Tissue.CCA, "CCA", (80, 220, 255)), (Tissue.ICA, "ICA", (80, 255, 140)),
    (Tissue.ECA, "ECA", (255, 200, 90)), (Tissue.IJV, "IJV", (200, 140, 255)))


@dataclass(frozen=True)
class ImageGeometry:
    """Physical extent of the display image.

    Attributes:
        depth_mm: depth of the last row below the probe face (the probe's display depth).
        width_mm: lateral extent of the columns (the probe footprint).
        scale: output pixels per input pixel (2: legible text on a 256 px frame).
        min_label_px: a lumen smaller than this many input pixels gets no label (a sliver
            at the edge of the beam is not worth naming).
    """

    depth_mm: float = 40.0
    width_mm: float = 40.0
    scale: int = 2
    min_label_px: int = 30

    def __post_init__(self) -> None:
        if not (self.depth_mm > 0 and self.width_mm > 0):
            raise ValueError(f"ImageGeometry needs positive depth and width, got {self.depth_mm}, {self.width_mm}")
        if not isinstance(self.scale, int) or not 1 <= self.scale <= 4:
            raise ValueError(f"ImageGeometry.scale must be an integer 1..4, got {self.scale!r}")


def vessel_positions(labels: np.ndarray, min_px: int = 30) -> list[tuple[str, float, float, tuple[int, int, int]]]:
    """``(name, row, col, colour)`` at the centroid of each lumen in a tissue-label image."""
    out = []
    for tissue, name, colour in VESSEL_LABELS:
        rows, cols = np.nonzero(labels == int(tissue))
        if rows.size >= min_px:
            out.append((name, float(rows.mean()), float(cols.mean()), colour))
    return out


def annotate(img: np.ndarray, geom: ImageGeometry, labels: np.ndarray | None = None) -> np.ndarray:
    """A BGR copy of a grey B-mode frame with the depth scale (cm), the orientation marker and,
    if ``labels`` (the frame's tissue labels) is given, the vessel names."""
    if img.ndim != 2:
        raise ValueError(f"annotate wants a grey (H, W) frame, got shape {img.shape}")
    h, w = img.shape
    k = geom.scale
    out = cv2.cvtColor(cv2.resize(img, (w * k, h * k), interpolation=cv2.INTER_LINEAR), cv2.COLOR_GRAY2BGR)
    H, W = out.shape[:2]
    px_per_mm = H / geom.depth_mm
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, 0.38 * k
    tick, x = 5 * k, W - 2
    # Depth scale on the right edge: a tick every 5 mm, long ticks and labels every cm.
    for mm in range(0, int(geom.depth_mm) + 1, 5):
        y = min(int(round(mm * px_per_mm)), H - 1)
        long = mm % 10 == 0
        cv2.line(out, (x - (2 * tick if long else tick), y), (x, y), (255, 255, 255), 1, cv2.LINE_AA)
        if long and mm > 0:
            txt = f"{mm // 10} cm"
            (tw, th), _ = cv2.getTextSize(txt, font, fs, 1)
            cv2.putText(out, txt, (x - 2 * tick - tw - 3, min(y + th // 2, H - 3)), font, fs, (255, 255, 255), 1,
                        cv2.LINE_AA)
    cv2.line(out, (x, 0), (x, H - 1), (255, 255, 255), 1, cv2.LINE_AA)
    # Orientation marker: the probe's marked side (-y) is the image's left.
    c = (7 * k, 7 * k)
    cv2.circle(out, c, 3 * k, (0, 200, 255), -1, cv2.LINE_AA)
    cv2.putText(out, "M", (c[0] + 5 * k, c[1] + 3 * k), font, fs, (0, 200, 255), 1, cv2.LINE_AA)
    if labels is not None and labels.shape == img.shape:
        for name, r, cl, colour in vessel_positions(labels, geom.min_label_px):
            (tw, th), _ = cv2.getTextSize(name, font, fs, 1)
            org = (int(cl * k - tw / 2), int(r * k + th / 2))
            cv2.putText(out, name, org, font, fs, (0, 0, 0), 3, cv2.LINE_AA)  # dark halo: legible on speckle
            cv2.putText(out, name, org, font, fs, colour, 1, cv2.LINE_AA)
    return out
