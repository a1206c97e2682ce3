"""Static tissues of the neck's cross-section (everything but the vessels), as shapes.

One definition serves both the voxeliser (``volume.build_label_grid``) and the fast geometric
checks of the population sampler (``validity``), so the two cannot disagree about where the
trachea, vertebrae, thyroid or sternocleidomastoid are.

Coordinates are those of the *straight* neck (before the axis is bent): ``x`` cranial,
``y`` right lateral, ``dz`` anterior measured from the neck axis. ``depth`` is the distance
below the skin (``R - hypot(y, dz)``) and ``theta`` the angle around the neck from anterior
toward the right (``atan2(y, dz)``).

Layout at the scan site (standard neck anatomy): the carotid sheath (CCA medial, IJV lateral) lies
deep to the sternocleidomastoid (SCM); the thyroid lobe lies anteromedial to the CCA with the
trachea medial to it; the vertebral body is medial and deep, the transverse processes (carotid
tubercles) just posterior to the CCA. The thyroid and the transverse processes are placed in a
frame attached to the CCA (``geometry.carotid_frame``), so they keep those relations in every
subject.
"""
from __future__ import annotations

import math

import numpy as np

from .geometry import MM, X_RANGE, CarotidTree, carotid_frame
from .tissues import Tissue

SCM_HALF_WIDTH = math.radians(24.0)  # angular half-width of the SCM band over the sheath
STRAP_THICKNESS = 3.0 * MM  # strap muscles over the thyroid and trachea
TRACHEA_AIR_RADIUS = 9.5 * MM
TRACHEA_RING_RADIUS = 11.5 * MM  # cartilage ring (labelled soft tissue) around the air
VERTEBRA_RADIUS = 14.0 * MM
THYROID_X = 0.030  # centre height of the thyroid lobe (m), lower neck
THYROID_HALF = (22.0 * MM, 8.0 * MM, 7.0 * MM)  # half-length (x), half-width (around), half-depth
THYROID_GAP = 1.5 * MM  # between the CCA's wall and the lobe's lateral edge
THYROID_ANTERIOR = 2.5 * MM  # lobe centre above (toward the skin) the CCA centre
TP_DEPTH = 13.0 * MM  # transverse process centre below the CCA centre (local radial)
TP_DEEPEN, TP_DEEPEN_OVER = 6.0 * MM, 20.0 * MM  # ... and 6 mm more below the ICA, 20 mm up
TP_HALF = (6.0 * MM, 3.0 * MM)  # around the neck, radial (the anterior tubercle)
TP_PERIOD, TP_PHASE, TP_HALF_X = 0.016, 0.005, 5.0 * MM  # one process per vertebral level


class NeckLayout:
    """Shapes of the static tissues of one subject (see the module docstring for frames)."""

    def __init__(self, tree: CarotidTree):
        p = tree.p
        self.tree = tree
        self.R = tree.neck.radius
        self.skin = p.skin_thickness_mm * MM
        self.fat = self.skin + p.fat_thickness_mm * MM
        self.musc = self.fat + p.muscle_thickness_mm * MM  # SCM's deep border (depth)
        cca0 = tree.cca_start
        self.theta_cca = math.atan2(cca0[1], cca0[2])
        self.trachea = (0.0, self.R - self.fat - 13 * MM)  # (y, dz) centre
        self.vertebra = (0.0, cca0[2] - 24 * MM)
        self._cca_outer = 0.5 * MM * p.cca_diameter_mm + tree.vessels["CCA"].wall
        self.thyroid_half = tuple(h * p.thyroid_scale for h in THYROID_HALF)
        # The carotid frame along the sheath, tabulated once (interpolated per point/slice).
        self._xs = np.arange(X_RANGE[0] - 0.02, X_RANGE[1] + 0.02, 0.25 * MM)
        ref = tree.sheath_line(self._xs)
        er, et = carotid_frame(ref)
        self._tab = np.concatenate([ref[:, 1:], er[:, 1:], et[:, 1:]], axis=1)  # (N, 6)

    def frame_at(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sheath artery (n, 2) as (y, dz), er (n, 2), et (n, 2)) at heights ``x``."""
        xa = np.atleast_1d(np.asarray(x, dtype=np.float64))
        v = np.stack([np.interp(xa, self._xs, self._tab[:, k]) for k in range(6)], axis=1)
        return v[:, 0:2], v[:, 2:4], v[:, 4:6]

    # --- individual shapes (boolean masks; arrays broadcast) --------------------------------
    def scm_centre(self, x: np.ndarray) -> np.ndarray:
        """Angle of the SCM band's centre: over the sheath, slanting laterally cranially."""
        return self.theta_cca + np.radians(5.0 + 25.0 * (np.asarray(x) - X_RANGE[0]) / 0.12)

    def scm(self, x, theta, depth) -> np.ndarray:
        band = (depth >= self.fat) & (depth < self.musc)
        return band & (np.abs(theta - self.scm_centre(x)) < SCM_HALF_WIDTH)

    def strap(self, x, theta, depth) -> np.ndarray:
        return ((depth >= self.fat) & (depth < self.fat + STRAP_THICKNESS) & (theta > -0.3)
                & (theta < self.scm_centre(x) - SCM_HALF_WIDTH))

    def trachea_r(self, y, dz) -> np.ndarray:
        return np.hypot(y, dz - self.trachea[1])

    def vertebral_body(self, y, dz) -> np.ndarray:
        return np.hypot(y - self.vertebra[0], dz - self.vertebra[1]) < VERTEBRA_RADIUS

    def transverse_process(self, x, y, dz) -> np.ndarray:
        """Transverse processes (carotid tubercles), one per vertebral level, just posterior
        to the carotid sheath's artery (``TP_DEPTH`` below it in the local carotid frame)."""
        ref, er, et = self.frame_at(x)
        # Above the bifurcation the ICA lies on the longus capitis, further from the
        # transverse processes than the CCA lies from the carotid tubercles.
        up = np.clip((np.atleast_1d(np.asarray(x, dtype=np.float64)) - self.tree.bifurcation[0]) / TP_DEEPEN_OVER, 0, 1)
        c = ref - (TP_DEPTH + TP_DEEPEN * up * up * (3 - 2 * up))[:, None] * er
        if np.ndim(x) == 0:
            c, er, et = c[0], er[0], et[0]
        else:
            c, er, et = c.T, er.T, et.T
        level = (((np.asarray(x) - TP_PHASE) % TP_PERIOD) - 0.5 * TP_PERIOD) / TP_HALF_X
        a = (y - c[0]) * et[0] + (dz - c[1]) * et[1]
        b = (y - c[0]) * er[0] + (dz - c[1]) * er[1]
        return (a / TP_HALF[0]) ** 2 + (b / TP_HALF[1]) ** 2 < 1.0 - level * level

    def thyroid_centre(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centre (n, 2) as (y, dz), et (n, 2), er (n, 2)) of the thyroid lobe's section at
        heights ``x``: anteromedial to the CCA (toward -et from it, slightly toward the skin)."""
        ref, er, et = self.frame_at(x)
        c = ref - (self._cca_outer + THYROID_GAP + self.thyroid_half[1]) * et + THYROID_ANTERIOR * er
        return c, et, er

    def thyroid(self, x, y, dz, depth, ring_r) -> np.ndarray:
        """Thyroid mask (``x`` a scalar slice height or one height per point): deep to the
        strap muscles and outside the trachea's cartilage ring."""
        hx, hw, hd = self.thyroid_half
        ex = ((np.asarray(x) - THYROID_X) / hx) ** 2
        c, et, er = self.thyroid_centre(x)
        if np.ndim(x) == 0:
            c, et, er = c[0], et[0], er[0]
        else:
            c, et, er = c.T, et.T, er.T
        u = (y - c[0]) * et[0] + (dz - c[1]) * et[1]
        v = (y - c[0]) * er[0] + (dz - c[1]) * er[1]
        return (((u / hw) ** 2 + (v / hd) ** 2 < 1.0 - ex) & (ring_r >= TRACHEA_RING_RADIUS)
                & (depth >= self.fat + STRAP_THICKNESS))

    def thyroid_in_slice(self, x: float) -> bool:
        return abs(x - THYROID_X) < self.thyroid_half[0]

    # --- composition ------------------------------------------------------------------------
    def base_labels(self, y, dz) -> np.ndarray:
        """Labels of the x-independent layers: skin, fat, soft tissue, trachea, vertebral body."""
        rho = np.hypot(y, dz)
        depth = self.R - rho
        out = np.full(np.shape(rho), Tissue.SOFT, dtype=np.uint8)
        out[depth < self.fat] = Tissue.FAT
        out[depth < self.skin] = Tissue.SKIN
        out[depth < 0] = Tissue.OUTSIDE
        rt = self.trachea_r(y, dz)
        out[rt < TRACHEA_RING_RADIUS] = Tissue.SOFT
        out[rt < TRACHEA_AIR_RADIUS] = Tissue.AIR
        out[self.vertebral_body(y, dz)] = Tissue.BONE
        return out

    def slice_labels(self, x, y, dz, base: np.ndarray, theta=None, depth=None, ring_r=None) -> np.ndarray:
        """Labels at height(s) ``x`` (a scalar slice height or one per point) given the
        points' ``base_labels`` (a modified copy is returned)."""
        sl = base.copy()
        # theta / depth / ring_r may be passed precomputed (the voxeliser reuses a template).
        depth = self.R - np.hypot(y, dz) if depth is None else depth
        th = np.arctan2(y, dz) if theta is None else theta
        sl[self.scm(x, th, depth)] = Tissue.MUSCLE
        sl[self.strap(x, th, depth) & (sl != Tissue.AIR)] = Tissue.MUSCLE
        if np.ndim(x) > 0 or self.thyroid_in_slice(float(x)):
            sl[self.thyroid(x, y, dz, depth, self.trachea_r(y, dz) if ring_r is None else ring_r)] = Tissue.THYROID
        level = (((np.asarray(x) - TP_PHASE) % TP_PERIOD) - 0.5 * TP_PERIOD) / TP_HALF_X
        if np.ndim(x) > 0 or level * level < 1.0:
            sl[self.transverse_process(x, y, dz)] = Tissue.BONE
        return sl

    def classify(self, pts: np.ndarray) -> np.ndarray:
        """Static-tissue labels at straight-neck points (N, 3), evaluated exactly (no grid)."""
        pts = np.asarray(pts, dtype=np.float64)
        x, y, dz = pts[:, 0], pts[:, 1], pts[:, 2]
        return self.slice_labels(x, y, dz, self.base_labels(y, dz))
