"""Subject parameters: one source of truth for names, units, allowed ranges and population
distributions, so sampling, validation, JSON and documentation can never disagree.

Distributions follow published carotid anatomy (duplex and CTA studies):
- CCA diameter: women 6.10 ± 0.80 mm, men 6.52 ± 0.98 mm; ICA: women 4.66 ± 0.78 mm, men
  5.11 ± 0.87 mm (Krejza et al., Stroke 2006, n = 500). Bulb ~7.6 ± 1.0 mm. ECA ~4 ± 0.7 mm.
- Bifurcation 1.6 ± 1.2 cm above the upper border of the thyroid cartilage, ~12 % "high".
- ICA kinking or coiling in ~10 % (duplex) to 25-39 % (CTA); kinks more common than coils.
- CCA depth below the skin roughly 15-25 mm.
- Internal jugular vein lateral/superficial to the CCA, larger, collapses under probe pressure.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

SEXES = ("F", "M", "X")  # X: pooled statistics (used by the standard subject)
TORTUOSITY_TYPES = ("none", "kink", "coil")
TAKEOFF_VARIANTS = ("standard", "medial")
#: A subject's ICA variation as the evaluation groups scans by it (``SubjectParams.ica_variant``).
ICA_VARIANTS = ("none", "kink", "coil", "medial take-off")

# Prevalences of ICA tortuosity: between the duplex (10 %) and CTA (25-39 %) figures above,
# kinks about twice as common as coils.
TORTUOSITY_PREVALENCE = {"none": 0.80, "kink": 0.13, "coil": 0.07}
# Medial ICA origin (ICA anteromedial to the ECA): reported in roughly 10 % of necks.
MEDIAL_TAKEOFF_PREVALENCE = 0.10
HIGH_BIFURCATION_PREVALENCE = 0.12
# Upper border of the thyroid cartilage, in patient x (mm above the clavicle level); the
# bifurcation height is given from it, as in the CTA studies cited above.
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

    def validate(self) -> "SubjectParams":
        """Raise ``ValueError`` naming the first offending parameter and its allowed range.

        Only the parameters: whether the anatomy they build is possible (no artery in air,
        bone, skin or the jugular lumen) is ``validity.check_anatomy``'s job, which builds the
        geometry from this module and so cannot be called from it."""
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
        return self

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def ica_variant(self) -> str:
        """The variation of the ICA a scan must cope with, one of ``ICA_VARIANTS``: a medial
        take-off (whatever its course: it is what sends a policy to the wrong branch), else
        the ICA's tortuosity (``none``, ``kink``, ``coil``)."""
        return "medial take-off" if self.ica_takeoff_variant == "medial" else self.ica_tortuosity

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
