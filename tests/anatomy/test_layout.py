"""The neck's layout at the scan site (standard neck anatomy), in the frame of the probe over the
carotid: the IJV beside the CCA (lateral, not stacked on top of it), inside the sheath deep to
the sternocleidomastoid; the thyroid lobe anteromedial to the CCA with the trachea medial to it.
"""
import numpy as np
import pytest

from ultrahit.anatomy import Population, Subject, Tissue, transverse_view
from ultrahit.anatomy.anatomy import Anatomy

SUBJECTS = ["standard", "S0000", "S0013", "S0021"]


@pytest.fixture(scope="module", params=SUBJECTS)
def anat(request):
    s = Subject.standard() if request.param == "standard" else Population().subject(request.param)
    return Anatomy(s.params)


def _in_probe(anat, T, p):
    """Point ``p`` in the probe frame of pose ``T``: (elevation, lateral, depth)."""
    return T[:3, :3].T @ (p - T[:3, 3])


def test_ijv_lies_beside_the_cca_in_the_transverse_view(anat):
    cca = anat.vessels["CCA"]
    for back in (0.035, 0.020):
        c = cca.point_at(cca.length - back)
        T = transverse_view(anat, c)
        ijv, _, ah = anat.ijv_section(c[0])
        q = _in_probe(anat, T, ijv) - _in_probe(anat, T, c)
        # Image lateral (probe y) beats depth: the vein is to the side, not on top; on the
        # right anterolateral neck image -y is the patient's lateral side.
        assert abs(q[1]) > 8e-3 and abs(q[1]) > 2.5 * abs(q[2])
        assert q[1] < 0
        # Its top (superficial wall) is level with or above the CCA's top.
        assert q[2] - ah < cca.radius_at(cca.length - back) + 1e-3


def test_ijv_lumen_lies_deep_to_the_scm_never_inside_the_muscle(anat):
    rng = np.random.default_rng(1)
    x_bif = anat.bifurcation[0]
    for x in np.linspace(0.0, x_bif, 6):
        c, aw, ah = anat.ijv_section(x)
        pts = c + rng.uniform(-1, 1, (4000, 3)) * np.array([0.0, aw, aw])
        inside = anat.labels_at(pts) == Tissue.IJV
        static = anat.grid.lookup(pts[inside])  # the tissue the vein's lumen displaces
        assert inside.sum() > 200
        assert np.mean(static == Tissue.MUSCLE) == 0.0, f"IJV inside the SCM at x = {x * 1e3:.0f} mm"
        assert np.all((static != Tissue.BONE) & (static != Tissue.AIR) & (static != Tissue.SKIN))


def test_thyroid_is_anteromedial_to_the_cca_with_the_trachea_medial_to_it(anat):
    x = 0.030
    cca = anat.vessels["CCA"]
    s = float(np.interp(x, cca.centerline[:, 0], cca.s))
    c = cca.point_at(s)
    T = transverse_view(anat, c)
    # Label slice in the image plane (probe y, z), 50 x 45 mm.
    ys, zs = np.meshgrid(np.arange(-0.025, 0.025, 4e-4), np.arange(0.0, 0.045, 4e-4), indexing="ij")
    pts = T[:3, 3] + ys.reshape(-1, 1) * T[:3, 1] + zs.reshape(-1, 1) * T[:3, 2]
    lab = anat.labels_at(pts).reshape(ys.shape)
    cc = _in_probe(anat, T, c)
    thy, air = lab == Tissue.THYROID, lab == Tissue.AIR
    assert thy.sum() > 300
    ty, tz = ys[thy].mean(), zs[thy].mean()
    # Medial = image +y on the right anterolateral neck; anterior = shallower.
    assert ty > cca.radius_at(s) + 3e-3 + cc[1]
    assert tz < cc[2] + 2e-3
    if air.any():
        assert ys[air].mean() > ty  # trachea medial to the lobe


def test_vessel_tree_layout_is_valid_for_the_standard_subject():
    anat = Subject.standard().anatomy()
    from ultrahit.anatomy.validity import find_collisions
    assert find_collisions(anat.params) == []
