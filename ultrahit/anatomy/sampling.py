"""The population sampler: draws subjects whose anatomy could exist.

Valid by construction where it can be (the IJV placed at a drawn gap beside the carotid, the
SCM thinned to the room above the sheath, CCA depth and offset truncated to the neck), valid
by rejection elsewhere (a draw whose arteries meet skin, air, bone or the jugular lumen over the
scanned length is redrawn; see ``validity``). It sits above ``params``, ``geometry`` and
``validity``, which it combines; none of them imports it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .geometry import X_RANGE, CarotidTree
from .params import (
    CCA_BELOW_SCM_MM,
    CCA_WALL_MM,
    HIGH_BIFURCATION_PREVALENCE,
    IJV_GAP_MM,
    IJV_TOP_GAP_MM,
    IJV_WALL_MM,
    MEDIAL_TAKEOFF_PREVALENCE,
    PARAM_SPECS,
    SEXES,
    SPEC_BY_NAME,
    THYROID_CARTILAGE_X_MM,
    TORTUOSITY_PREVALENCE,
    SubjectParams,
    _check_choice,
    ijv_semi_axes_mm,
)
from .validity import GeometryChecker, find_collisions


def ijv_lateral_for_gap(p: "SubjectParams", gap_mm: float) -> float:
    """Lateral IJV offset (mm, local carotid frame) that leaves ``gap_mm`` between the vein's
    wall and the carotid bulb's wall at the subject's ``ijv_anterior_mm``.

    The vein's height axis points away from the neck axis through its own centre, so the
    section is turned by the angle the offset subtends at the neck axis.
    """
    r0 = p.neck_radius_mm - p.cca_depth_mm
    a_w, a_h = ijv_semi_axes_mm(p.ijv_diameter_mm, p.ijv_aspect)
    a_w, a_h = a_w + IJV_WALL_MM, a_h + IJV_WALL_MM
    need = 0.5 * p.bulb_diameter_mm + CCA_WALL_MM + gap_mm
    th = np.linspace(0.0, 2.0 * math.pi, 181)

    def clearance(lat: float) -> float:
        phi = math.atan2(lat, r0 + p.ijv_anterior_mm)
        u, v = a_w * np.cos(th), a_h * np.sin(th)  # (around, radial) in the vein's own frame
        t = lat + u * math.cos(phi) + v * math.sin(phi)
        r = p.ijv_anterior_mm - u * math.sin(phi) + v * math.cos(phi)
        return float(np.hypot(t, r).min()) - need

    lo, hi = 0.0, 40.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if clearance(mid) < 0 else (lo, mid)
    return round(hi + 5e-5, 4)


def _fit_sheath(p: "SubjectParams", gap_mm: float, top_gap_mm: float) -> "SubjectParams":
    """Valid by construction: thin the SCM to the room above the CCA (``CCA_BELOW_SCM_MM``
    of sheath between them), then place the IJV in
    the carotid sheath ``top_gap_mm`` deep to the SCM's deep border (at the sheath's shallowest
    point below the bifurcation) and ``gap_mm`` beside the carotid bulb (wall to wall)."""

    tree = CarotidTree(p)
    chk = GeometryChecker(tree)
    x, top_cca, _ = chk.sheath_tops()
    room = (float(top_cca.min()) - chk.layout.fat) * 1e3 - CCA_BELOW_SCM_MM
    p.muscle_thickness_mm = round(min(p.muscle_thickness_mm, math.floor(room * 1e4) / 1e4), 4)
    border = p.skin_thickness_mm + p.fat_thickness_mm + p.muscle_thickness_mm
    xs = np.arange(X_RANGE[0], tree.bifurcation[0], 0.5e-3)
    ref = tree.sheath_line(xs)
    rho = np.hypot(ref[:, 1], ref[:, 2]) * 1e3  # sheath artery's distance from the neck axis
    _, a_h = ijv_semi_axes_mm(p.ijv_diameter_mm, p.ijv_aspect)
    ant = 0.0
    for _ in range(4):  # the lateral offset and the depth of the vein's top depend on each other
        p.ijv_anterior_mm = round(ant, 4)
        lat = ijv_lateral_for_gap(p, gap_mm)
        top = p.neck_radius_mm - np.hypot(rho + ant, lat) - a_h - IJV_WALL_MM
        ant = ant + float(top.min()) - (border + top_gap_mm)
    p.ijv_anterior_mm = round(ant, 4)
    p.ijv_lateral_mm = ijv_lateral_for_gap(p, gap_mm)
    # The gap above holds in the plane across the CCA; branches cross the vein's transverse
    # sections obliquely (wider sections), so move the vein out until the arteries' scanned
    # walls clear its lumen in 3-D too.
    for _ in range(6):
        tree.vessels["IJV"] = tree._ijv()
        deficit = GeometryChecker(tree).ijv_deficit_mm(gap_mm)
        if deficit <= 0.0:
            break
        p.ijv_lateral_mm = round(p.ijv_lateral_mm + deficit + 0.05, 4)
    return p


def standard_params(sex: str = "X") -> SubjectParams:
    """The population-mean subject for ``sex`` (pooled statistics for 'X'), with the IJV at
    the mean gap beside the carotid and the SCM thinned where the sheath needs the room."""
    _check_choice("sex", sex, SEXES)
    vals = {s.name: round(s.mean_for(sex), 4) for s in PARAM_SPECS}
    vals["ica_tortuosity_dir_deg"] = 0.0
    return _fit_sheath(SubjectParams(sex=sex, **vals), IJV_GAP_MM[0], IJV_TOP_GAP_MM[0]).validate()


@dataclass
class SamplingStats:
    """What the population sampler threw away to get one valid subject."""

    draws: int = 0  # complete subjects drawn (the returned one included)
    tortuosity_redraws: int = 0  # ICA kinks/coils/curves re-aimed because they left the carotid space
    reasons: list[str] = field(default_factory=list)  # why each rejected draw was rejected

    @property
    def rejected(self) -> int:
        return self.draws - 1


def sample_params(rng: np.random.Generator, sex: str) -> SubjectParams:
    """Draw one valid subject from the population distributions (see ``sample_params_counted``)."""
    return sample_params_counted(rng, sex)[0]


def _draw_tortuosity(rng: np.random.Generator, vals: dict[str, Any], tort: str) -> None:
    amp = {"none": (1.5, 1.0), "kink": (7.0, 2.0), "coil": (5.0, 1.5)}[tort]
    vals["ica_tortuosity_amp_mm"] = round(float(np.clip(rng.normal(*amp), 0.0, 14.0)), 4)
    spec = SPEC_BY_NAME["ica_tortuosity_pos_mm"]
    vals["ica_tortuosity_pos_mm"] = round(float(np.clip(rng.normal(spec.mean, spec.std),
                                                        spec.lo + 1e-4, spec.hi - 1e-4)), 4)
    vals["ica_tortuosity_dir_deg"] = round(float(rng.uniform(-180.0, 180.0)), 4)


def _redraw(rng: np.random.Generator, vals: dict[str, Any], name: str, sex: str, lo: float, hi: float) -> None:
    """Redraw one parameter from its normal until it falls in ``[lo, hi]`` (a truncated
    normal; after 50 tries the nearest bound)."""
    s = SPEC_BY_NAME[name]
    v = vals[name]
    for _ in range(50):
        if lo <= v <= hi:
            break
        v = float(rng.normal(s.mean_for(sex), s.std_for(sex)))
    vals[name] = float(np.clip(v, lo, hi))


def _truncate_to_neck(rng: np.random.Generator, vals: dict[str, Any], sex: str) -> None:
    """Valid by construction: the CCA lies deep to skin, fat and a minimal SCM plus the
    sheath above it (cca_depth_mm), and no further round the neck than the anterolateral
    position the scan assumes (cca_lateral_offset_mm): both are drawn from their normals
    truncated to what this subject's neck allows, instead of rejecting the whole subject."""
    need = (vals["skin_thickness_mm"] + vals["fat_thickness_mm"] + SPEC_BY_NAME["muscle_thickness_mm"].lo
            + CCA_BELOW_SCM_MM + 0.5 * vals["bulb_diameter_mm"] + CCA_WALL_MM + 1.5)
    # A CCA that rises toward the skin cranially needs the room at the bifurcation.
    run = THYROID_CARTILAGE_X_MM + vals["bif_height_mm"] + 10.0
    need += max(0.0, -math.tan(math.radians(vals["cca_course_depth_deg"])) * run)
    spec = SPEC_BY_NAME["cca_depth_mm"]
    if need < spec.hi:
        _redraw(rng, vals, "cca_depth_mm", sex, max(need, spec.lo), spec.hi)
    r0 = vals["neck_radius_mm"] - vals["cca_depth_mm"]
    spec = SPEC_BY_NAME["cca_lateral_offset_mm"]
    top = min(r0 - 2.0, r0 * math.sin(math.radians(60.0))) - 0.05
    if top > spec.lo:
        _redraw(rng, vals, "cca_lateral_offset_mm", sex, spec.lo, min(top, spec.hi))


def sample_params_counted(rng: np.random.Generator, sex: str) -> tuple[SubjectParams, SamplingStats]:
    """Draw one subject, rejecting and redrawing impossible anatomy; returns the subject and
    the sampling statistics.

    Valid by construction: the IJV is placed at a drawn wall-to-wall gap beside the carotid
    and the SCM over the sheath is thinned to the room above it. Valid by rejection: a draw
    whose arteries meet skin, air, bone or the jugular lumen over the scanned length
    (``validity``) is redrawn whole; an ICA whose kink, coil or mild curve leaves the carotid
    space is first re-aimed (position, size, direction; up to 10 times), so that tortuosity
    keeps its prevalence.
    """
    _check_choice("sex", sex, ("F", "M"))
    stats = SamplingStats()
    # The categorical variants are drawn once and kept through redraws, so that rejecting
    # impossible draws cannot change their prevalence (a coil is harder to fit than no coil).
    variant = "medial" if rng.random() < MEDIAL_TAKEOFF_PREVALENCE else "standard"
    u = rng.random()
    tort = "none" if u < TORTUOSITY_PREVALENCE["none"] else (
        "kink" if u < TORTUOSITY_PREVALENCE["none"] + TORTUOSITY_PREVALENCE["kink"] else "coil")
    for _ in range(200):
        stats.draws += 1
        vals: dict[str, Any] = {}
        for s in PARAM_SPECS:
            margin = 1e-6 * (s.hi - s.lo)
            vals[s.name] = float(np.clip(rng.normal(s.mean_for(sex), s.std_for(sex)),
                                         s.lo + margin, s.hi - margin))
        if rng.random() < HIGH_BIFURCATION_PREVALENCE:
            vals["bif_height_mm"] = float(np.clip(rng.normal(38.0, 6.0), -20.0, 60.0))
        else:
            vals["bif_height_mm"] = float(np.clip(rng.normal(13.0, 9.0), -20.0, 60.0))
        if variant == "medial":
            vals["ica_takeoff_deg"] = float(np.clip(rng.normal(220.0, 20.0), 121.0, 299.0))
        else:
            vals["ica_takeoff_deg"] = float(np.clip(rng.normal(40.0, 20.0), -59.0, 119.0))
        vals["bulb_diameter_mm"] = max(vals["bulb_diameter_mm"],
                                       vals["cca_diameter_mm"] + 0.3, vals["ica_diameter_mm"] + 0.3)
        _truncate_to_neck(rng, vals, sex)
        gap = float(np.clip(rng.normal(IJV_GAP_MM[0], IJV_GAP_MM[1]), IJV_GAP_MM[2], IJV_GAP_MM[3]))
        top_gap = float(np.clip(rng.normal(IJV_TOP_GAP_MM[0], IJV_TOP_GAP_MM[1]), IJV_TOP_GAP_MM[2], IJV_TOP_GAP_MM[3]))
        vals = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in vals.items()}
        _draw_tortuosity(rng, vals, tort)
        p = SubjectParams(sex=sex, ica_takeoff_variant=variant, ica_tortuosity=tort, **vals)
        try:
            p.validate()
            _fit_sheath(p, gap, top_gap)
            p.validate()
        except ValueError as e:
            stats.reasons.append(f"parameters: {str(e).split(' ')[0]}")
            continue
        cols = find_collisions(p)
        tries = 0
        while cols and tries < 10 and all(c.structure == "ICA" for c in cols):
            tries += 1
            stats.tortuosity_redraws += 1
            d = p.to_dict()
            _draw_tortuosity(rng, d, tort)
            p = SubjectParams(**d)
            cols = find_collisions(p)
        if cols:
            stats.reasons.append(f"{cols[0].structure} into {cols[0].tissue}")
            continue
        return p.validate(), stats  # collisions: just checked
    raise RuntimeError("could not draw a valid subject in 200 tries; check PARAM_SPECS and the "
                       f"clearances in ultrahit.anatomy.validity (last reasons: {stats.reasons[-5:]})")
