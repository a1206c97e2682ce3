"""Arteries stay where arteries can be, checked on the tissue labels themselves.

The check here does not reuse the generator's shapes: it puts rings of points just outside
each artery's wall (from the public ``Vessel`` API) and asks ``Anatomy.labels_at`` what tissue
is there, over the whole scanned length (CCA's last 40 mm, ICA's first 40 mm, ECA's first 30).
"""
from pathlib import Path

import numpy as np
import pytest

from ultrahit.anatomy import Population, Subject, Tissue
from ultrahit.anatomy.validity import find_collisions

DATA = Path(__file__).resolve().parents[1] / "assets"
SCANNED_MM = {"CCA": ("end", 40.0), "ICA": ("start", 40.0), "ECA": ("start", 30.0)}
# Distance beyond the wall (mm) at which each tissue must no longer appear. Slightly less
# than the sampler's clearances (validity.CLEARANCE_MM) to allow for the 0.3 mm voxels.
JUST_OUTSIDE_MM = 0.5
NEVER_JUST_OUTSIDE = (Tissue.OUTSIDE, Tissue.SKIN, Tissue.AIR, Tissue.BONE, Tissue.IJV)
FURTHER = {Tissue.SKIN: 1.7, Tissue.OUTSIDE: 1.7, Tissue.AIR: 2.2, Tissue.BONE: 0.7}


def _rings(v, d_mm: float, s0: float, s1: float, n_ang: int = 24):
    ss = np.arange(s0, s1 + 1e-9, 0.5e-3)
    ang = np.linspace(0, 2 * np.pi, n_ang, endpoint=False)
    out = []
    for s in ss:
        c, t = v.point_at(s), v.tangent_at(s)
        a = np.cross(t, [0.0, 0.0, 1.0] if abs(t[2]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(t, a)
        r = v.radius_at(s) + v.wall + d_mm * 1e-3
        out.append(c + r * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b))
    return np.array(out), ss


def label_collisions(anat) -> list[str]:
    """Where the labels put forbidden tissue just outside an artery's scanned wall (for a
    kinked or coiled ICA: up to past the end of the loop or angulation, however far up)."""
    found = []
    p = anat.params
    for name, (side, length) in SCANNED_MM.items():
        v = anat.vessels[name]
        s0, s1 = (v.length - length * 1e-3, v.length) if side == "end" else (0.0, length * 1e-3)
        if name == "ICA" and p.ica_tortuosity != "none":
            extent = (2 * np.pi * p.ica_tortuosity_amp_mm + 25 if p.ica_tortuosity == "coil"
                      else 2 * p.ica_tortuosity_amp_mm + 15)
            s1 = max(s1, (p.ica_tortuosity_pos_mm + extent + 5) * 1e-3)
        for d, tissues in [(JUST_OUTSIDE_MM, NEVER_JUST_OUTSIDE)] + [(d, (t,)) for t, d in FURTHER.items()]:
            rings, ss = _rings(v, d, max(s0, 0.0), s1)
            lab = anat.labels_at(rings.reshape(-1, 3)).reshape(rings.shape[:2])
            for t in tissues:
                hit = np.argwhere(lab == t)
                if len(hit):
                    i, k = hit[0]
                    found.append(f"{name} {Tissue(t).name} {d} mm outside the wall at x = "
                                 f"{rings[i, k, 0] * 1e3:.1f} mm")
    return found


@pytest.mark.parametrize("sid", ["S0000", "S0021"])
def test_impossible_draws_of_the_old_sampler_are_rejected_naming_the_collision(sid):
    # The default population's S0000 (ICA inside the IJV near x = 96 mm) and S0021 (ICA and
    # ECA out of the neck near x = 112 mm) as an earlier sampler drew them.
    with pytest.raises(ValueError, match=r"impossible anatomy: (CCA|ICA|ECA) runs into .* at patient "
                                         r"\(x, y, z\) = \(.*\) mm") as e:
        Subject.load(DATA / f"impossible_{sid}.json")
    assert "clearance" in str(e.value)


def test_a_subject_file_with_an_artery_out_of_the_neck_names_artery_tissue_and_place():
    d = Subject.standard().to_dict()
    # A wide coil aimed laterally (0 deg), toward the skin of the side of the neck.
    d["params"].update(ica_tortuosity="coil", ica_tortuosity_amp_mm=12.0, ica_tortuosity_dir_deg=0.0,
                       ica_tortuosity_pos_mm=12.0)
    with pytest.raises(ValueError) as e:
        Subject.from_dict(d)
    msg = str(e.value)
    assert "ICA runs into" in msg and "mm past the bifurcation" in msg and "(x, y, z)" in msg


@pytest.mark.parametrize("sid", ["S0000", "S0021", "S0004", "S0013"])
def test_reported_subjects_are_clear_by_their_labels(sid):
    anat = Population().subject(sid).anatomy()
    assert label_collisions(anat) == []


def test_standard_subjects_are_clear_by_their_labels():
    for sex in "XFM":
        assert label_collisions(Subject.standard(sex).anatomy()) == []


def test_tortuous_subjects_are_clear_by_their_labels():
    pop = Population()
    picked = {}
    for sid in pop.ids():
        p = pop.subject(sid).params
        if p.ica_tortuosity != "none" and p.ica_tortuosity not in picked:
            picked[p.ica_tortuosity] = sid
        if len(picked) == 2:
            break
    assert set(picked) == {"kink", "coil"}
    for sid in picked.values():
        assert label_collisions(pop.subject(sid).anatomy()) == [], sid


@pytest.mark.slow
def test_every_subject_of_the_default_population_is_clear_by_its_labels():
    pop = Population()
    assert (pop.seed, pop.size) == (2025, 200)
    bad = {}
    for sid in pop.ids():
        found = label_collisions(Anatomyless(pop.subject(sid)))
        if found:
            bad[sid] = found[:2]
    assert bad == {}


def Anatomyless(subject):  # noqa: N802 - reads like a constructor at the call site
    """The subject's anatomy built outside the small shared cache (200 grids would evict the
    other tests' subjects and hold ~40 MB each)."""
    from ultrahit.anatomy.anatomy import Anatomy
    return Anatomy(subject.params)


def test_sampler_rejects_and_reports_impossible_draws():
    stats = [Subject.sample_with_stats(seed)[1] for seed in range(12)]
    assert all(s.draws >= 1 and s.rejected == len(s.reasons) for s in stats)
    assert sum(s.rejected for s in stats) > 0  # some draws are impossible and are redrawn
    for seed in range(12):
        assert find_collisions(Subject.sample(seed).params) == []
