"""Tortuosity that looks like its name: a coil is a compact 360-degree loop of the
ICA, a kink an acute angulation, and neither has sharp corners or leaves the neck."""
import numpy as np
import pytest

from ultrahit.anatomy import Subject
from ultrahit.anatomy.geometry import MIN_BEND_RADIUS, coil_length


def _ica(kind: str, amp: float = 7.0, direction: float = -90.0, pos: float = 22.0):
    d = Subject.standard().to_dict()
    d["params"].update(ica_tortuosity=kind, ica_tortuosity_amp_mm=amp, ica_tortuosity_dir_deg=direction,
                       ica_tortuosity_pos_mm=pos)
    s = Subject.from_dict(d)  # validates: the tortuous ICA stays clear of skin, bone, air, IJV
    from ultrahit.anatomy.geometry import CarotidTree
    return CarotidTree(s.params).vessels["ICA"], s.params


def _tangents(v, s0: float, s1: float, step: float = 0.5e-3) -> np.ndarray:
    return np.array([v.tangent_at(s, window=0.5e-3) for s in np.arange(s0, s1, step)])


def _bend_radius(v, s0: float, s1: float) -> float:
    """Smallest radius of curvature (m) along ``[s0, s1]``: turn angle per 1 mm of arclength."""
    t = _tangents(v, s0, s1, 1e-3)
    ang = np.arccos(np.clip(np.sum(t[1:] * t[:-1], axis=1), -1, 1))
    return float(1e-3 / max(ang.max(), 1e-9))


def test_coil_is_a_compact_full_loop():
    v, p = _ica("coil", amp=6.0)
    s0 = p.ica_tortuosity_pos_mm * 1e-3
    L = coil_length(p.ica_tortuosity_amp_mm * 1e-3)
    t = _tangents(v, s0 - 2e-3, s0 + L + 2e-3)
    # The tangent sweeps a full turn: it points backwards (against the course) inside the loop
    # and returns to the course after it.
    course = v.tangent_at(max(s0 - 3e-3, 0.0))
    assert np.min(t @ course) < -0.9
    assert float(t[-1] @ course) > 0.9
    # Compact: the whole loop fits in a box a few vessel widths across, not a long sideways
    # excursion (a 9 mm "coil" must never be a 70 mm long loop).
    pts = np.array([v.point_at(s) for s in np.arange(s0, s0 + L, 0.5e-3)])
    extent = np.ptp(pts, axis=0).max()
    assert extent < 2.0 * p.ica_tortuosity_amp_mm * 1e-3 + 10e-3
    # and it never runs through itself: the returning limb passes beside its entry limb
    a = np.array([v.point_at(s) for s in np.arange(s0 - 6e-3, s0 + 0.25 * L, 0.5e-3)])
    b = np.array([v.point_at(s) for s in np.arange(s0 + 0.75 * L, s0 + L + 6e-3, 0.5e-3)])
    gap = np.min(np.linalg.norm(a[:, None] - b[None], axis=2))
    assert gap > 2 * (v.radius_at(s0) + v.wall)


def test_kink_is_an_acute_angulation():
    v, p = _ica("kink", amp=7.0)
    apex = p.ica_tortuosity_pos_mm * 1e-3
    before = v.tangent_at(apex - 6e-3)
    after = v.tangent_at(apex + 6e-3)
    turn = np.degrees(np.arccos(np.clip(before @ after, -1, 1)))
    assert turn > 90.0  # the limbs meet at an acute angle (180 - turn < 90 degrees)
    # The apex lies beside the course by about the kink's size.
    chord = v.point_at(apex + 20e-3) - v.point_at(apex - 20e-3)
    rel = v.point_at(apex) - v.point_at(apex - 20e-3)
    side = np.linalg.norm(rel - (rel @ chord) / (chord @ chord) * chord)
    assert 0.6 * p.ica_tortuosity_amp_mm * 1e-3 < side < 1.6 * p.ica_tortuosity_amp_mm * 1e-3


@pytest.mark.parametrize("kind", ["none", "kink", "coil"])
def test_tortuous_courses_have_no_sharp_corners(kind):
    v, _ = _ica(kind, amp=2.0 if kind == "none" else 6.0, direction=-120.0)
    # Rounded at the tightest bend: never tighter than the construction's limit, allowing
    # for the 1 mm finite-difference estimate.
    assert _bend_radius(v, 1e-3, 0.08) > 0.8 * MIN_BEND_RADIUS
