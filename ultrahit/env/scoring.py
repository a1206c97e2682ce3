"""Ground-truth view scoring: how good is the current image for each stage's goal?

Everything here is privileged (it uses the subject's vessel geometry): it feeds experts,
dataset labels and trial evaluation, never a policy's observation.

Thresholds (``ViewScoring`` defaults, all documented in the dataclass):

- Stage 1, *bifurcation visible in a transverse view*: the image plane is transverse
  (its normal within ``transverse_max_deg`` of the CCA direction) and cuts the carotid tree
  within ``bif_window_mm`` of where the ICA and ECA lumens separate (the flow divider: two
  lumens in the bulb), with the bifurcation inside the field of view. Score in [0, 1].
- Stage 2, *ICA longitudinal view*: the ICA centreline lies in the image plane
  (out-of-plane distance ``<= ica_max_offplane_mm`` RMS, angle ``<= ica_max_angle_deg``) over a
  visible length ``>= ica_min_length_mm``, centred (``<= ica_max_lateral_mm`` from the image
  centre line) and in focus (depth within ``focus_mm``). Score in [0, 1].

*Reached* has one definition per stage, :meth:`ViewScoring.bifurcation_reached` (stage-1 score
``>= stage1_threshold``) and :meth:`ViewScoring.ica_view_reached` (stage-2 score
``>= stage2_threshold`` and ``>= ica_reached_length_mm`` of ICA in view). ``score_view`` stores
them as ``ViewScores.bifurcation_visible`` / ``ica_longitudinal``, and everything that asks
"is the view reached?" reads those through :func:`stage_reached`: the environment's Final-ICA
and Pass-ICA, the rule-based executor's ground-truth stop and the expert's stop. A ground-truth
stop therefore never ends a scan that the success test calls a failure.
- *Mis-targeted*: a longitudinal view in which the ECA, CCA or IJV is in plane over
  ``>= mistarget_length_mm`` while the ICA is not.
- *Lost*: no carotid lumen (CCA, ICA, ECA) intersects the image.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Mapping

import numpy as np

from ..anatomy import Anatomy

MM = 1e-3


@dataclass(frozen=True)
class ViewScoring:
    """Thresholds of the ground-truth view scores (millimetres and degrees)."""

    footprint_mm: float = 40.0  # image width (probe footprint)
    depth_mm: float = 40.0  # image depth
    transverse_max_deg: float = 35.0  # plane normal vs CCA direction for a "transverse" view
    bif_window_mm: tuple[float, float] = (-2.0, 6.0)  # plane position relative to where the ICA and ECA lumens separate
    stage1_threshold: float = 0.5  # stage-1 score at which the bifurcation view is reached
    ica_min_length_mm: float = 15.0  # visible in-plane ICA length for a full score
    ica_max_offplane_mm: float = 1.2  # RMS out-of-plane distance of the visible ICA centreline
    ica_max_angle_deg: float = 10.0  # angle between the ICA and the image plane
    ica_max_lateral_mm: float = 12.0  # centre of the visible ICA from the image centre line
    focus_mm: tuple[float, float] = (6.0, 35.0)  # depth band in focus (9L, 40 mm display)
    ica_scored_length_mm: float = 40.0  # ICA from the bifurcation considered for stage 2
    stage2_threshold: float = 0.6  # stage-2 score the ICA view needs to count as reached
    ica_reached_length_mm: float = 12.0  # ... and this much ICA visible in plane (a sonographer's "long enough")
    mistarget_length_mm: float = 10.0
    # a centreline sample counts as in plane within this distance (plane still cuts >= 75 % of the lumen diameter)
    inplane_tol_mm: float = 1.25

    def bifurcation_reached(self, stage1_score: float) -> bool:
        """Stage 1's goal, the bifurcation in a transverse view, is reached (the one definition)."""
        return bool(stage1_score >= self.stage1_threshold)

    def ica_view_reached(self, stage2_score: float, ica_visible_length_mm: float) -> bool:
        """Stage 2's goal, the ICA longitudinal view, is reached (the one definition): a good
        enough score over a long enough visible ICA."""
        return bool(stage2_score >= self.stage2_threshold and ica_visible_length_mm >= self.ica_reached_length_mm)


@dataclass
class ViewScores:
    """Scores of one probe pose. ``vessels_in_view`` lists lumens the image plane cuts."""

    stage1: float
    stage2: float
    bifurcation_visible: bool
    ica_longitudinal: bool
    mistargeted: str | None
    lost: bool
    vessels_in_view: list[str] = field(default_factory=list)
    ica_visible_length_mm: float = 0.0
    ica_offplane_mm: float = float("inf")
    ica_angle_deg: float = 90.0

    def to_dict(self) -> dict:
        return asdict(self)


def _to_probe(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return (pts - T[:3, 3]) @ T[:3, :3]


def _in_fov(local: np.ndarray, cfg: ViewScoring, margin_mm: float = 0.0) -> np.ndarray:
    half = 0.5 * cfg.footprint_mm * MM - margin_mm * MM
    return (np.abs(local[:, 1]) <= half) & (local[:, 2] >= 0) & (local[:, 2] <= cfg.depth_mm * MM)


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """(start, stop) of the longest run of True."""
    best, start = (0, 0), None
    for i, m in enumerate(np.append(mask, False)):
        if m and start is None:
            start = i
        elif not m and start is not None:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    return best


def inplane_length(anat: Anatomy, name: str, T: np.ndarray, cfg: ViewScoring,
                   s_max: float | None = None) -> tuple[float, np.ndarray]:
    """Longest in-plane, in-view centreline length (m) of a vessel and its local samples."""
    v = anat.vessels[name]
    pts = v.centerline
    if s_max is not None:
        pts = pts[v.s <= s_max]
    local = _to_probe(T, pts)
    tol = max(cfg.inplane_tol_mm * MM, 0.0)
    ok = (np.abs(local[:, 0]) <= tol) & _in_fov(local, cfg)
    a, b = _longest_run(ok)
    if b - a < 2:
        return 0.0, local[a:a]
    seg = local[a:b]
    return float(np.sum(np.linalg.norm(np.diff(seg, axis=0), axis=1))), seg


def _cut(anat: Anatomy, name: str, T: np.ndarray, cfg: ViewScoring) -> bool:
    """Does the image plane cut this vessel's lumen inside the field of view?"""
    v = anat.vessels[name]
    local = _to_probe(T, v.centerline)
    return bool(np.any((np.abs(local[:, 0]) <= v.radius) & _in_fov(local, cfg)))


def chord_world(T: np.ndarray, seg_local: np.ndarray) -> np.ndarray:
    """Direction (world/patient frame) from the first to the last point of a local segment
    ordered along the vessel (proximal to distal, i.e. cranially for the ICA)."""
    return T[:3, :3] @ (seg_local[-1] - seg_local[0])


def score_view(anat: Anatomy, T_patient_probe: np.ndarray, cfg: ViewScoring = ViewScoring(),
               in_contact: bool = True) -> ViewScores:
    """Ground-truth scores of the view from probe pose ``T_patient_probe`` (patient frame).

    ``in_contact=False`` (no acoustic coupling) makes every score zero and the view lost.
    """
    T = np.asarray(T_patient_probe, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("T_patient_probe must be a finite 4x4 pose")
    names = ("CCA", "ICA", "ECA", "IJV")
    in_view = [n for n in names if _cut(anat, n, T, cfg)] if in_contact else []
    lost = not any(n in in_view for n in ("CCA", "ICA", "ECA"))
    # --- stage 1 -------------------------------------------------------------------------
    cca = anat.vessels["CCA"]
    cca_dir = cca.tangent_at(cca.length - 0.005, window=0.005)
    normal = T[:3, 0]
    tilt = math.degrees(math.acos(min(1.0, abs(float(np.dot(normal, cca_dir))))))
    b_local = _to_probe(T, anat.bifurcation[None])[0]
    s1 = 0.0
    if in_contact and tilt <= cfg.transverse_max_deg:
        # Signed plane position relative to the divider along the CCA direction.
        pos_mm = -float(np.dot(normal, anat.bifurcation - T[:3, 3])) / MM * np.sign(np.dot(normal, cca_dir))
        pos_mm -= anat.lumen_separation() / MM
        lo, hi = cfg.bif_window_mm
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        s_pos = math.exp(-((pos_mm - centre) / half) ** 4)
        half_w = 0.5 * cfg.footprint_mm
        s_lat = float(np.clip((half_w - abs(b_local[1]) / MM) / 6.0, 0.0, 1.0))
        depth = b_local[2] / MM
        s_depth = float(np.clip(min(depth - 2.0, cfg.depth_mm - 2.0 - depth) / 4.0, 0.0, 1.0))
        s_tilt = float(np.clip((cfg.transverse_max_deg - tilt) / 10.0, 0.0, 1.0))
        s1 = s_pos * s_lat * s_depth * s_tilt
    # --- stage 2 -------------------------------------------------------------------------
    s2, length_mm, off_mm, ang = 0.0, 0.0, float("inf"), 90.0
    if in_contact:
        L, seg = inplane_length(anat, "ICA", T, cfg, cfg.ica_scored_length_mm * MM)
        length_mm = L / MM
        if len(seg) >= 2:
            off_mm = float(np.sqrt(np.mean(seg[:, 0] ** 2))) / MM
            chord = seg[-1] - seg[0]
            ang = math.degrees(math.asin(min(1.0, abs(chord[0]) / max(np.linalg.norm(chord), 1e-9))))
            mid = seg[len(seg) // 2]
            s_len = min(1.0, length_mm / cfg.ica_min_length_mm)
            s_off = math.exp(-(off_mm / cfg.ica_max_offplane_mm) ** 2 * 0.5)
            s_ang = math.exp(-(ang / cfg.ica_max_angle_deg) ** 2 * 0.5)
            s_lat = float(np.clip((cfg.ica_max_lateral_mm + 5 - abs(mid[1]) / MM) / 5.0, 0.0, 1.0))
            d = mid[2] / MM
            f0, f1 = cfg.focus_mm
            s_focus = float(np.clip(min(d - f0 + 4, f1 + 4 - d) / 4.0, 0.0, 1.0))
            # Display convention: in a longitudinal view the head is on the left of the screen
            # (image +y caudal); the mirrored view (probe turned past 180 deg) does not count.
            s_orient = 1.0 if float(np.dot(T[:3, 1], chord_world(T, seg))) < 0 else 0.0
            s2 = s_len * s_off * s_ang * s_lat * s_focus * s_orient
    ica_long = cfg.ica_view_reached(s2, length_mm)
    mis = None
    if in_contact and not ica_long and length_mm < cfg.mistarget_length_mm:
        best = 0.0
        for n in ("ECA", "CCA", "IJV"):
            Ln, _ = inplane_length(anat, n, T, cfg)
            if Ln / MM >= cfg.mistarget_length_mm and Ln > best:
                mis, best = n, Ln
    return ViewScores(stage1=float(s1), stage2=float(s2), bifurcation_visible=cfg.bifurcation_reached(s1),
                      ica_longitudinal=bool(ica_long), mistargeted=mis, lost=lost,
                      vessels_in_view=in_view, ica_visible_length_mm=float(length_mm),
                      ica_offplane_mm=float(off_mm), ica_angle_deg=float(ang))


def stage_reached(info: Mapping[str, Any], stage: int) -> bool:
    """Has the goal of ``stage`` (1: bifurcation, 2: ICA longitudinal view) been reached in the
    view an environment step reported? ``info`` is ``ScanEnv``'s privileged info; its
    ``"view"`` (:class:`ViewScores`) carries the verdicts of :class:`ViewScoring`.

    Raises:
        ValueError: for a stage other than 1 or 2, or an ``info`` without a ``ViewScores`` view.
    """
    if stage not in (1, 2):
        raise ValueError(f"stage must be 1 or 2, got {stage!r}")
    view = info.get("view") if isinstance(info, Mapping) else None
    if not isinstance(view, ViewScores):
        raise ValueError("stage_reached needs the environment's info with its 'view' (ViewScores)")
    return view.bifurcation_visible if stage == 1 else view.ica_longitudinal


def ica_target_view(anat: Anatomy, cfg: ViewScoring = ViewScoring()) -> np.ndarray:
    """The stage-2 target: the reachable ICA longitudinal view a sonographer would aim for.

    Candidates are longitudinal views of proximal ICA segments at probe tilts within 25 deg of
    the skin normal. Among those scoring at least ``GOOD_VIEW`` the least tilted one wins (a
    beam near the skin normal keeps full contact); if none does, the best-scoring one.
    Cached on the anatomy.
    """
    cached = getattr(anat, "_ica_target", None)
    if cached is not None and cached[0] == cfg:
        return cached[1].copy()
    from ..anatomy.views import longitudinal_candidates
    best, key = None, None
    for s1 in (0.020, 0.025, 0.030):
        for rms, T in longitudinal_candidates(anat, "ICA", 0.0, s1, 25.0, 11):
            score = score_view(anat, T, cfg).stage2
            n = anat.skin_normal(T[:3, 3])[0]
            tilt = float(np.degrees(np.arccos(np.clip(-T[:3, 2] @ n, -1.0, 1.0))))
            k = (min(round(score, 3), GOOD_VIEW), -round(tilt, 1), score, -rms)
            if key is None or k > key:
                best, key = T, k
    anat._ica_target = (cfg, best)
    return best.copy()


GOOD_VIEW = 0.85  # stage-2 score above which a less tilted target is preferred
