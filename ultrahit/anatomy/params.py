"""Subject parameters: one source of truth for names, units, allowed ranges and population
distributions, so sampling, validation, JSON and documentation can never disagree.

Distributions cite the design brief §3:
- CCA diameter: women 6.10 ± 0.80 mm, men 6.52 ± 0.98 mm; ICA: women 4.66 ± 0.78 mm, men
  5.11 ± 0.87 mm (Krejza et al., Stroke 2006, n = 500). Bulb ~7.6 ± 1.0 mm. ECA ~4 ± 0.7 mm.
- Bifurcation 1.6 ± 1.2 cm above the upper border of the thyroid cartilage, ~12 % "high".
- ICA kinking or coiling in ~10 % (duplex) to 25-39 % (CTA); kinks more common than coils.
- CCA depth below the skin roughly 15-25 mm.
- Internal jugular vein lateral/superficial to the CCA, larger, collapses under probe pressure.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

SEXES = ("F", "M", "X")  # X: pooled statistics (used by the standard subject)
TORTUOSITY_TYPES = ("none", "kink", "coil")
TAKEOFF_VARIANTS = ("standard", "medial")

# Prevalences of ICA tortuosity: between the duplex (10 %) and CTA (25-39 %) figures of the
# brief, kinks about twice as common as coils.
TORTUOSITY_PREVALENCE = {"none": 0.80, "kink": 0.13, "coil": 0.07}
# Medial ICA origin (ICA anteromedial to the ECA): reported in roughly 10 % of necks.
MEDIAL_TAKEOFF_PREVALENCE = 0.10
HIGH_BIFURCATION_PREVALENCE = 0.12
# Upper border of the thyroid cartilage, in patient x (mm above the clavicle level); the
# bifurcation height is measured from it, as in the CTA studies of the brief.
THYROID_CARTILAGE_X_MM = 55.0


@dataclass(frozen=True)
class ParamSpec:
    """Name, unit, allowed range and population distribution of one continuous parameter.

    ``mean``/``std`` may be dicts keyed by sex. Samples are drawn from a normal distribution and
    clipped to ``[lo + margin, hi - margin]`` (truncated to the allowed range).
    """

    name: str
    unit: str
    lo: float
    hi: float
    mean: float | dict[str, float]
    std: float | dict[str, float]
    doc: str
    dist: str = ""  # set where sampling is not the plain truncated normal of mean/std

    def describe(self) -> str:
        """The population distribution in words, for tables and documentation."""
        if self.dist:
            return self.dist
        m = (f"F {self.mean['F']:g} / M {self.mean['M']:g}" if isinstance(self.mean, dict) else f"{self.mean:g}")
        sd = (f"F {self.std['F']:g} / M {self.std['M']:g}" if isinstance(self.std, dict) else f"{self.std:g}")
        return f"normal, mean {m}, sd {sd}"

    def mean_for(self, sex: str) -> float:
        return _by_sex(self.mean, sex)

    def std_for(self, sex: str) -> float:
        return _by_sex(self.std, sex)


def _by_sex(v: float | dict[str, float], sex: str) -> float:
    if isinstance(v, dict):
        if sex == "X":
            return 0.5 * (v["F"] + v["M"])
        return v[sex]
    return float(v)


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("neck_radius_mm", "mm", 42, 75, {"F": 53.0, "M": 60.0}, {"F": 4.0, "M": 4.5},
              "radius of the neck's (circular) cross-section"),
    ParamSpec("neck_curvature_per_m", "1/m", 0.0, 5.0, 2.0, 0.8,
              "anterior bulge of the extended neck: curvature of the neck axis in the x-z plane"),
    ParamSpec("skin_thickness_mm", "mm", 1.0, 3.0, 1.8, 0.3, "skin (dermis) thickness"),
    ParamSpec("fat_thickness_mm", "mm", 1.5, 15.0, {"F": 5.5, "M": 4.5}, 2.0,
              "subcutaneous fat thickness"),
    ParamSpec("muscle_thickness_mm", "mm", 1.0, 16.0, {"F": 6.0, "M": 7.0}, {"F": 1.5, "M": 1.5},
              "sternocleidomastoid thickness over the carotid sheath (the sheath lies deep to it)",
              "normal, mean F 6 / M 7, sd 1.5, truncated by the room above the carotid sheath"),
    ParamSpec("cca_depth_mm", "mm", 12.0, 32.0, 20.0, 3.0,
              "depth of the CCA centreline below the skin at the clavicle level",
              "normal, mean 20, sd 3, truncated below by skin + fat + SCM + sheath + bulb radius"),
    ParamSpec("cca_lateral_offset_mm", "mm", 15.0, 40.0, 27.0, 4.0,
              "distance of the CCA centreline from the midline (patient y) at the clavicle level",
              "normal, mean 27, sd 4, truncated above at 60 deg round the neck from the midline"),
    ParamSpec("cca_course_lateral_deg", "deg", -15.0, 15.0, 2.0, 3.5,
              "CCA course angle in the coronal plane (+ = drifts laterally going cranially)"),
    ParamSpec("cca_course_depth_deg", "deg", -10.0, 10.0, 0.0, 2.5,
              "CCA course angle in the sagittal plane (+ = runs deeper going cranially)"),
    ParamSpec("bif_height_mm", "mm", -20.0, 60.0, 16.0, 12.0,
              "bifurcation height above the upper border of the thyroid cartilage "
              "(mixture: 88 % N(13, 9), 12 % high N(38, 6))",
              "mixture: 88 % normal(13, 9), 12 % high normal(38, 6)"),
    ParamSpec("bif_angle_deg", "deg", 20.0, 90.0, 50.0, 12.0, "angle between ICA and ECA origins"),
    ParamSpec("ica_takeoff_deg", "deg", -60.0, 300.0, 40.0, 20.0,
              "ICA take-off azimuth in the cross-section, from lateral (+y) toward posterior (-z): "
              "standard ~40 (posterolateral); medial variant ~220 (anteromedial)",
              "standard (90 %): normal(40, 20); medial variant (10 %): normal(220, 20)"),
    ParamSpec("ica_tortuosity_amp_mm", "mm", 0.0, 14.0, 1.5, 1.0,
              "tortuosity size: kink offset, coil loop radius, or mild C-curve amplitude (none)",
              "by type: none normal(1.5, 1), kink normal(7, 2), coil normal(5, 1.5)"),
    ParamSpec("ica_tortuosity_pos_mm", "mm", 8.0, 40.0, 22.0, 5.0,
              "arclength along the ICA from the bifurcation to the kink or coil"),
    ParamSpec("ica_tortuosity_dir_deg", "deg", -180.0, 180.0, 0.0, 100.0,
              "direction of the kink / coil / curve in the cross-section (0 = lateral)",
              "uniform(-180, 180)"),
    ParamSpec("cca_diameter_mm", "mm", 4.0, 10.0, {"F": 6.10, "M": 6.52}, {"F": 0.80, "M": 0.98},
              "CCA lumen diameter (Krejza 2006)"),
    ParamSpec("bulb_diameter_mm", "mm", 5.0, 12.0, 7.6, 1.0, "carotid bulb lumen diameter"),
    ParamSpec("ica_diameter_mm", "mm", 2.5, 8.0, {"F": 4.66, "M": 5.11}, {"F": 0.78, "M": 0.87},
              "distal ICA lumen diameter (Krejza 2006)"),
    ParamSpec("eca_diameter_mm", "mm", 2.0, 7.0, 4.0, 0.7, "ECA lumen diameter"),
    ParamSpec("ijv_lateral_mm", "mm", 3.0, 25.0, 11.5, 1.5,
              "IJV centre offset from the CCA centre (above the bifurcation: the ICA's course) "
              "around the neck, laterally, in the local carotid frame",
              "set by the wall-to-wall gap between IJV and carotid bulb: normal(1.0, 0.7) mm "
              "clipped to [0.2, 4]"),
    ParamSpec("ijv_anterior_mm", "mm", -8.0, 8.0, 0.0, 1.5,
              "IJV centre offset from the CCA centre toward the skin (local radial direction); "
              "the vein lies lateral, often slightly superficial, in the carotid sheath",
              "set so the IJV's wall lies normal(1.0, 0.5) mm (clipped [0.5, 3]) deep to the SCM"),
    ParamSpec("ijv_diameter_mm", "mm", 5.0, 20.0, 11.0, 2.5,
              "IJV circle-equivalent lumen diameter at rest"),
    ParamSpec("ijv_aspect", "1", 1.0, 2.5, 1.5, 0.25, "IJV cross-section width / height at rest"),
    ParamSpec("ijv_collapse_force_n", "N", 1.0, 12.0, 4.0, 1.5,
              "probe force that flattens the IJV by 63 % (compression = 1 - exp(-F / this))"),
    ParamSpec("thyroid_scale", "1", 0.6, 1.5, 1.0, 0.15, "thyroid lobe size relative to average"),
)
SPEC_BY_NAME = {s.name: s for s in PARAM_SPECS}


@dataclass
class SubjectParams:
    """Every anatomical parameter of one simulated subject, explicit (see ``PARAM_SPECS``)."""

    sex: str = "X"
    ica_takeoff_variant: str = "standard"
    ica_tortuosity: str = "none"
    neck_radius_mm: float = 56.5
    neck_curvature_per_m: float = 2.0
    skin_thickness_mm: float = 1.8
    fat_thickness_mm: float = 5.0
    muscle_thickness_mm: float = 5.0
    cca_depth_mm: float = 20.0
    cca_lateral_offset_mm: float = 27.0
    cca_course_lateral_deg: float = 2.0
    cca_course_depth_deg: float = 0.0
    bif_height_mm: float = 16.0
    bif_angle_deg: float = 50.0
    ica_takeoff_deg: float = 40.0
    ica_tortuosity_amp_mm: float = 1.5
    ica_tortuosity_pos_mm: float = 22.0
    ica_tortuosity_dir_deg: float = 0.0
    cca_diameter_mm: float = 6.31
    bulb_diameter_mm: float = 7.6
    ica_diameter_mm: float = 4.885
    eca_diameter_mm: float = 4.0
    ijv_lateral_mm: float = 12.8226
    ijv_anterior_mm: float = 0.2314
    ijv_diameter_mm: float = 11.0
    ijv_aspect: float = 1.5
    ijv_collapse_force_n: float = 4.0
    thyroid_scale: float = 1.0

    def validate(self, anatomy: bool = True) -> "SubjectParams":
        """Raise ``ValueError`` naming the first offending parameter and its allowed range, or
        (``anatomy=True``) the first collision of the anatomy it builds (``validity``)."""
        _check_choice("sex", self.sex, SEXES)
        _check_choice("ica_takeoff_variant", self.ica_takeoff_variant, TAKEOFF_VARIANTS)
        _check_choice("ica_tortuosity", self.ica_tortuosity, TORTUOSITY_TYPES)
        for spec in PARAM_SPECS:
            v = getattr(self, spec.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{spec.name} must be a finite number in [{spec.lo}, {spec.hi}] "
                                 f"{spec.unit}, got {v!r}")
            if not spec.lo <= v <= spec.hi:
                raise ValueError(f"{spec.name} = {v} is out of range: allowed "
                                 f"[{spec.lo}, {spec.hi}] {spec.unit} ({spec.doc})")
        lo, hi = (-60.0, 120.0) if self.ica_takeoff_variant == "standard" else (120.0, 300.0)
        if not lo <= self.ica_takeoff_deg <= hi:
            raise ValueError(f"ica_takeoff_deg = {self.ica_takeoff_deg} does not match "
                             f"ica_takeoff_variant '{self.ica_takeoff_variant}': allowed "
                             f"[{lo}, {hi}] deg for that variant")
        _check_cross_constraints(self)
        if anatomy:
            from .validity import check_anatomy  # noqa: PLC0415 (validity builds on this module)
            check_anatomy(self)
        return self

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SubjectParams":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown subject parameter(s) {unknown}; allowed: {sorted(known)}")
        missing = sorted(known - set(d))
        if missing:
            raise ValueError(f"subject parameter(s) missing: {missing} (every parameter must be "
                             "explicit so that a trial can be reproduced from its file alone)")
        return cls(**d).validate()


def _check_choice(name: str, v: object, allowed: tuple[str, ...]) -> None:
    if v not in allowed:
        raise ValueError(f"{name} = {v!r} is not allowed; choose one of {list(allowed)}")


def _check_cross_constraints(p: SubjectParams) -> None:
    """Constraints between parameters that keep the anatomy physically consistent."""
    cover = p.skin_thickness_mm + p.fat_thickness_mm + 0.5 * p.bulb_diameter_mm + 1.5
    if p.cca_depth_mm < cover:
        raise ValueError(f"cca_depth_mm = {p.cca_depth_mm} is too shallow: it must be at least "
                         f"skin + fat + bulb radius + 1.5 mm = {cover:.1f} mm for this subject")
    r0 = p.neck_radius_mm - p.cca_depth_mm
    if p.cca_lateral_offset_mm > r0 - 2.0:
        raise ValueError(f"cca_lateral_offset_mm = {p.cca_lateral_offset_mm} must be at most "
                         f"neck_radius_mm - cca_depth_mm - 2 = {r0 - 2.0:.1f} mm")
    # The carotid sheath lies anterolateral (under the sternocleidomastoid), not on the side of
    # the neck: its angle from the anterior midline stays below ~60 degrees.
    angle = math.degrees(math.asin(min(1.0, p.cca_lateral_offset_mm / r0)))
    if angle > 60.0:
        raise ValueError(f"cca_lateral_offset_mm = {p.cca_lateral_offset_mm} puts the CCA {angle:.0f} deg "
                         f"from the anterior midline; at most 60 deg is allowed, i.e. an offset of at "
                         f"most {r0 * math.sin(math.radians(60)):.1f} mm for this neck and depth")
    if p.bulb_diameter_mm < max(p.cca_diameter_mm, p.ica_diameter_mm):
        raise ValueError(f"bulb_diameter_mm = {p.bulb_diameter_mm} must be at least the CCA and "
                         f"ICA diameters ({max(p.cca_diameter_mm, p.ica_diameter_mm):.2f} mm)")
    # Collisions in 3-D (arteries against skin, air, bone, the jugular lumen; the sheath
    # against the sternocleidomastoid) are checked on the geometry (validity.check_anatomy).


def ijv_semi_axes_mm(diameter_mm: float, aspect: float) -> tuple[float, float]:
    """(half-width, half-height) of the resting IJV with the area of a circle of ``diameter``."""
    r = 0.5 * diameter_mm
    return r * math.sqrt(aspect), r / math.sqrt(aspect)


IJV_GAP_MM = (1.0, 0.7, 0.2, 4.0)  # wall-to-wall gap IJV - carotid bulb: mean, sd, lo, hi
IJV_TOP_GAP_MM = (1.0, 0.5, 0.5, 3.0)  # IJV wall top below the SCM's deep border: mean, sd, lo, hi
# The CCA lies deeper in the sheath than the (taller) IJV: its wall's top at least this far
# below the SCM, so that the vein's centre comes out level with or superficial to the CCA's.
CCA_BELOW_SCM_MM = 3.5
CCA_WALL_MM = 0.9  # kept equal to geometry's CCA wall (geometry imports this module)
IJV_WALL_MM = 0.4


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
    from .geometry import CarotidTree, X_RANGE  # noqa: PLC0415 (geometry imports this module)
    from .validity import GeometryChecker  # noqa: PLC0415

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
    vals["ica_tortuosity_pos_mm"] = round(float(np.clip(rng.normal(spec.mean, spec.std), spec.lo + 1e-4, spec.hi - 1e-4)), 4)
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
    from .validity import find_collisions  # noqa: PLC0415 (validity builds on this module)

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
            p.validate(anatomy=False)
            _fit_sheath(p, gap, top_gap)
            p.validate(anatomy=False)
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
        return p.validate(anatomy=False), stats  # collisions: just checked
    raise RuntimeError("could not draw a valid subject in 200 tries; check PARAM_SPECS and the "
                       f"clearances in ultrahit.anatomy.validity (last reasons: {stats.reasons[-5:]})")
