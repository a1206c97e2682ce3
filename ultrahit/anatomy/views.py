"""Probe poses for named standard views of a subject (patient frame, 4x4 ``T_patient_probe``).

Conventions (docs/ARCHITECTURE.md): probe ``z`` is the beam into the tissue, ``y`` the array,
``x`` the elevation. A transverse view has ``x`` cranial; a longitudinal view is what +Yaw 90°
from transverse gives, so image ``+y`` points caudally.
"""
from __future__ import annotations

import numpy as np

from .anatomy import Anatomy

_X = np.array([1.0, 0.0, 0.0])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def pose_from_axes(origin: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Right-handed pose with beam ``z`` and elevation ``x`` (re-orthogonalised against ``z``)."""
    z = _unit(z)
    x = _unit(x - np.dot(x, z) * z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, origin
    return T


def skin_point_above(anat: Anatomy, target: np.ndarray, beam: np.ndarray | None = None) -> np.ndarray:
    """Skin point from which a beam along ``beam`` (default: radially inward) reaches ``target``."""
    if beam is None:
        beam = -anat.skin_normal(target)[0]
    beam = _unit(beam)
    # March outward along -beam until the skin is crossed, then bisect for precision.
    lo, hi = 0.0, 0.005
    while anat.skin_signed_distance(target - hi * beam)[0] < 0:
        lo, hi = hi, hi + 0.005
        if hi > 0.2:
            raise ValueError("target is not under the skin along that beam direction")
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if anat.skin_signed_distance(target - mid * beam)[0] < 0:
            lo = mid
        else:
            hi = mid
    return target - hi * beam


def transverse_view(anat: Anatomy, target: np.ndarray) -> np.ndarray:
    """Transverse view centred on ``target``, beam perpendicular to the skin."""
    beam = -anat.skin_normal(target)[0]
    return pose_from_axes(skin_point_above(anat, target, beam), _X, beam)


def longitudinal_view(anat: Anatomy, target: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """Longitudinal view whose image plane contains ``target`` and the vessel ``tangent``."""
    n = anat.skin_normal(target)[0]
    t = _unit(tangent)
    beam = -_unit(n - np.dot(n, t) * t)  # perpendicular to the vessel, as close to the normal as possible
    # Image +y caudal => elevation x = y × z with y = -t.
    x = np.cross(-t, beam)
    return pose_from_axes(skin_point_above(anat, target, beam), x, beam)


def longitudinal_candidates(anat: Anatomy, name: str, s0: float, s1: float,
                            max_tilt_deg: float = 25.0, n: int = 11) -> list[tuple[float, np.ndarray]]:
    """Longitudinal views of a vessel segment ``[s0, s1]`` (m) with the beam turned about the
    segment's principal direction by ``n`` tilts within ``max_tilt_deg`` of the skin normal;
    returns ``(rms out-of-plane distance (m), T_patient_probe)`` for each."""
    v = anat.vessels[name]
    pts = v.centerline[(v.s >= s0) & (v.s <= s1)]
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c)
    t = vt[0] if np.dot(vt[0], v.point_at(s1) - v.point_at(s0)) > 0 else -vt[0]
    nrm = anat.skin_normal(c)[0]
    beam0 = -_unit(nrm - np.dot(nrm, t) * t)
    side = np.cross(t, beam0)
    out = []
    for a in np.radians(np.linspace(-max_tilt_deg, max_tilt_deg, n)):
        beam = np.cos(a) * beam0 + np.sin(a) * side
        rms = float(np.sqrt(np.mean(((pts - c) @ np.cross(t, beam)) ** 2)))
        out.append((rms, pose_from_axes(skin_point_above(anat, c, beam), np.cross(-t, beam), beam)))
    return out


def best_longitudinal_view(anat: Anatomy, name: str, s0: float, s1: float,
                           max_tilt_deg: float = 25.0) -> np.ndarray:
    """Longitudinal view that keeps most of a vessel's segment ``[s0, s1]`` (m) in the image
    plane: the candidate (see ``longitudinal_candidates``) with the smallest RMS out-of-plane
    distance, so curved (kinked, coiled) segments get the plane of their curve where a probe
    can reach it."""
    return min(longitudinal_candidates(anat, name, s0, s1, max_tilt_deg, 51), key=lambda c: c[0])[1]


def standard_views(anat: Anatomy) -> dict[str, np.ndarray]:
    """Named probe poses: the views a sonographer records in a carotid exam."""
    cca = anat.vessels["CCA"]
    eca = anat.vessels["ECA"]
    s_cca = max(cca.length - 0.030, 0.0)
    eca_s = 0.010
    return {
        "cca_transverse": transverse_view(anat, cca.point_at(s_cca)),
        "bifurcation_transverse": transverse_view(
            anat, anat.bifurcation + np.array([anat.lumen_separation() + 0.001, 0, 0])),
        "ica_longitudinal": best_longitudinal_view(anat, "ICA", 0.0, 0.025),
        "eca_longitudinal": longitudinal_view(anat, eca.point_at(eca_s), _chord(eca, 0.0, 0.020)),
        "ijv_transverse": transverse_view(anat, 0.5 * (cca.point_at(s_cca) + _ijv_point(anat, cca.point_at(s_cca)[0]))),
    }


def _chord(v, s0: float, s1: float) -> np.ndarray:
    return _unit(v.point_at(s1) - v.point_at(s0))


def _ijv_point(anat: Anatomy, x: float) -> np.ndarray:
    return anat.ijv_section(x)[0]
