"""The live image's annotations: depth scale in cm, orientation marker, optional vessel labels."""
from __future__ import annotations

import numpy as np
import pytest

from server.image_overlay import ImageGeometry, annotate, vessel_positions
from ultrahit.anatomy.tissues import Tissue


def _frame():
    img = np.full((256, 256), 60, np.uint8)
    labels = np.full((256, 256), int(Tissue.SOFT), np.uint8)
    yy, xx = np.mgrid[:256, :256]
    labels[(yy - 100) ** 2 + (xx - 120) ** 2 < 20 ** 2] = int(Tissue.CCA)
    labels[(yy - 60) ** 2 + (xx - 60) ** 2 < 3 ** 2] = int(Tissue.IJV)  # a sliver: too small to name
    return img, labels


def test_depth_scale_marker_and_labels():
    img, labels = _frame()
    geom = ImageGeometry(depth_mm=40.0, width_mm=40.0)
    plain = annotate(img, geom)
    assert plain.shape == (512, 512, 3)
    # A long tick at each cm: 1 cm = 128 output px at 40 mm over 512 rows.
    for cm in (1, 2, 3):
        assert (plain[cm * 128, 492:509] > 200).all(), cm
    assert (plain[14, 14] != plain[300, 300]).any()  # the marker, top-left
    named = vessel_positions(labels)
    assert [n for n, *_ in named] == ["CCA"]
    assert named[0][1] == pytest.approx(100, abs=1) and named[0][2] == pytest.approx(120, abs=1)
    lab = annotate(img, geom, labels)
    diff = np.abs(lab.astype(int) - plain.astype(int)).sum(axis=2) > 0
    rows, cols = np.nonzero(diff)
    assert diff.sum() > 50 and abs(rows.mean() - 200) < 20 and abs(cols.mean() - 240) < 30  # "CCA" at the lumen


def test_bad_geometry_is_refused():
    with pytest.raises(ValueError, match="positive"):
        ImageGeometry(depth_mm=0)
    with pytest.raises(ValueError, match="grey"):
        annotate(np.zeros((4, 4, 3), np.uint8), ImageGeometry())
