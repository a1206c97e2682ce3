"""Behaviour of the simulated patient population that trials and training rely on."""
import json

import numpy as np
import pytest

from ultrahit.anatomy import PARAM_SPECS, LabelGrid, Population, Subject, SubjectParams, Tissue, standard_views
from ultrahit.anatomy.params import TORTUOSITY_PREVALENCE


@pytest.fixture(scope="module")
def std():
    return Subject.standard().anatomy()


def test_subject_json_round_trip_is_exact_and_explicit():
    s = Population().subject("S0011")
    d = json.loads(s.to_json())
    assert set(d["params"]) == set(SubjectParams().to_dict())  # every parameter explicit
    assert Subject.from_json(s.to_json()) == s


def test_sampling_is_deterministic_and_varies_between_seeds():
    a, b = Subject.sample(5), Subject.sample(5)
    assert a == b
    assert Subject.sample(6).params != a.params


@pytest.mark.parametrize("name,value", [("cca_depth_mm", 80.0), ("ica_diameter_mm", -1.0),
                                        ("neck_radius_mm", float("nan"))])
def test_invalid_parameter_is_rejected_with_name_and_range(name, value):
    d = Subject.standard().to_dict()
    d["params"][name] = value
    with pytest.raises(ValueError, match=name) as e:
        Subject.from_dict(d)
    spec = next(s for s in PARAM_SPECS if s.name == name)
    assert str(spec.lo) in str(e.value) and str(spec.hi) in str(e.value)


def test_unknown_missing_and_categorical_parameters_are_rejected():
    d = Subject.standard().to_dict()
    d["params"]["neck_len"] = 1.0
    with pytest.raises(ValueError, match="unknown subject parameter"):
        Subject.from_dict(d)
    d = Subject.standard().to_dict()
    del d["params"]["bif_angle_deg"]
    with pytest.raises(ValueError, match="missing"):
        Subject.from_dict(d)
    d = Subject.standard().to_dict()
    d["params"]["ica_tortuosity"] = "loop"
    with pytest.raises(ValueError, match="none.*kink.*coil"):
        Subject.from_dict(d)


def test_population_statistics_follow_the_published_anatomy():
    subs = [Subject.sample(i).params for i in range(600)]
    f = np.array([p.cca_diameter_mm for p in subs if p.sex == "F"])
    m = np.array([p.cca_diameter_mm for p in subs if p.sex == "M"])
    assert abs(f.mean() - 6.10) < 0.15 and abs(m.mean() - 6.52) < 0.2
    ica_f = np.array([p.ica_diameter_mm for p in subs if p.sex == "F"])
    assert abs(ica_f.mean() - 4.66) < 0.15
    bif = np.array([p.bif_height_mm for p in subs])
    assert abs(bif.mean() - 16.0) < 2.0 and 8.0 < bif.std() < 16.0
    tort = [p.ica_tortuosity for p in subs]
    frac_none = tort.count("none") / len(tort)
    assert abs(frac_none - TORTUOSITY_PREVALENCE["none"]) < 0.06
    assert tort.count("kink") > tort.count("coil") > 0
    medial = sum(p.ica_takeoff_variant == "medial" for p in subs) / len(subs)
    assert 0.05 < medial < 0.16


def test_splits_are_disjoint_complete_and_reproducible():
    pop = Population(size=50)
    sp = pop.splits()
    ids = sum(sp.values(), [])
    assert sorted(ids) == pop.ids()
    assert len(set(ids)) == len(ids)
    assert Population(size=50).splits() == sp
    assert Population(size=50, seed=7).splits() != sp
    with pytest.raises(ValueError, match="S0000..S0049"):
        pop.subject("S0050")


def test_vessel_tree_layout(std):
    """ICA posterolateral, ECA anteromedial, IJV lateral and superficial to the CCA."""
    bif = std.bifurcation
    ica = std.vessels["ICA"].point_at(0.010) - bif
    eca = std.vessels["ECA"].point_at(0.010) - bif
    assert ica[0] > 0 and eca[0] > 0
    assert ica[1] > eca[1]  # ICA lateral of ECA
    assert ica[2] < eca[2]  # ICA posterior of ECA
    x = bif[0] - 0.02
    c_ijv, _, _ = std.ijv_section(x)
    c_cca = std.vessels["CCA"].point_at(std.vessels["CCA"].length - 0.02)
    assert c_ijv[1] > c_cca[1]
    assert std.skin_signed_distance(c_ijv)[0] > std.skin_signed_distance(c_cca)[0]


def test_labels_at_lumens_walls_and_layers(std):
    cca = std.vessels["CCA"]
    c = cca.point_at(0.03)
    r = cca.radius_at(0.03)
    n = std.skin_normal(c)[0]
    pts = np.array([c, c + n * (r + 0.45e-3), c + n * (r + 3e-3)])
    assert list(std.labels_at(pts)[:2]) == [Tissue.CCA, Tissue.WALL]
    skin_pt = c + n * (-std.skin_signed_distance(c)[0] - 0.5e-3)
    assert std.labels_at(skin_pt)[0] == Tissue.SKIN
    assert std.labels_at(c + n * 0.1)[0] == Tissue.OUTSIDE


def test_jugular_vein_compresses_with_force(std):
    assert std.ijv_compression(0.0) == 0.0
    assert std.ijv_compression(2.0) < std.ijv_compression(6.0) < 1.0
    x = 0.04
    c, aw, ah = std.ijv_section(x)
    _, _, ah2 = std.ijv_section(x, std.ijv_compression(8.0))
    assert ah2 < 0.3 * ah
    rng = np.random.default_rng(0)
    pts = c + rng.uniform(-1, 1, (20000, 3)) * np.array([0, 0.012, 0.012])
    open_area = np.sum(std.labels_at(pts, 0.0) == Tissue.IJV)
    shut_area = np.sum(std.labels_at(pts, std.ijv_compression(8.0)) == Tissue.IJV)
    assert shut_area < 0.5 * open_area
    with pytest.raises(ValueError):
        std.ijv_compression(-1.0)


def test_tortuosity_makes_the_ica_tortuous():
    def tortuosity(kind):
        d = Subject.standard().to_dict()
        d["params"].update(ica_tortuosity=kind, ica_tortuosity_amp_mm=7.0, ica_tortuosity_dir_deg=-120.0)
        v = Subject.from_dict(d).anatomy().vessels["ICA"]
        chord = np.linalg.norm(v.point_at(0.045) - v.point_at(0.005))
        return 0.040 / chord
    assert tortuosity("kink") > tortuosity("none") + 0.02
    assert tortuosity("coil") > tortuosity("none") + 0.05


def test_standard_views_touch_the_skin_and_look_at_their_targets(std):
    views = standard_views(std)
    assert set(views) >= {"cca_transverse", "bifurcation_transverse", "ica_longitudinal",
                          "eca_longitudinal", "ijv_transverse"}
    for T in views.values():
        assert abs(std.skin_signed_distance(T[:3, 3])[0]) < 1e-4
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
        assert np.linalg.det(T[:3, :3]) > 0
    T = views["ica_longitudinal"]
    p = std.vessels["ICA"].point_at(0.012)
    local = T[:3, :3].T @ (p - T[:3, 3])
    assert abs(local[0]) < 1e-3 and abs(local[1]) < 2e-3 and 0.005 < local[2] < 0.04


def test_label_grid_lookup_reads_tissue_ids_and_ignores_a_readers_flag():
    """The grid keeps its labels padded so the renderer can read them in place; the bit it
    leaves to that reader never shows in a lookup, and bad labels are refused."""
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 20, (7, 5, 6), dtype=np.uint8)
    g = LabelGrid.from_labels(np.array([0.1, -0.2, 0.3]), 0.01, labels)
    assert g.padded.shape == (9, 7, 8) and g.shape == (7, 5, 6) and np.array_equal(g.labels, labels)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in labels.shape], indexing="ij"), -1).reshape(-1, 3)
    pts = g.origin + idx * g.spacing + rng.uniform(-0.004, 0.004, idx.shape)  # nearest voxel
    off = g.origin + np.array([[-0.02, 0, 0], [0.0, 0.06, 0.0], [0.0, 0.0, 0.09]])
    assert np.array_equal(g.lookup(pts), labels.reshape(-1))
    assert np.array_equal(g.lookup(off, fill=9), [9, 9, 9])
    g.padded |= np.uint8(LabelGrid.flag_bit)  # what a renderer may set, border included
    assert np.array_equal(g.lookup(pts), labels.reshape(-1))
    with pytest.raises(ValueError, match="< 128"):
        LabelGrid.from_labels(g.origin, 0.01, labels | np.uint8(0x80))
    with pytest.raises(ValueError, match="3-D uint8"):
        LabelGrid.from_labels(g.origin, 0.01, labels.astype(np.int16))
    with pytest.raises(ValueError, match="one voxel of border"):
        LabelGrid(g.origin, 0.01, np.zeros((2, 4, 4), dtype=np.uint8))
