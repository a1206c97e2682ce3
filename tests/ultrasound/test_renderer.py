"""Behaviour of the B-mode renderer that the environment, the policies and users rely on:
speckle physics, tissue-fixed speckle, contact, jugular compression, geometry conventions,
determinism and input validation. All on the real (standard) anatomy.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from ultrahit.anatomy import Subject, Tissue
from ultrahit.ultrasound import Frame, ProbeSpec, ScattererTexture, SpeckleConfig, UltrasoundRenderer
from ultrahit.ultrasound.beam import BeamGrid
from ultrahit.ultrasound.gallery import GALLERY_VIEWS, bifurcation_two_lumens_pose, label_overlay, render_gallery
from ultrahit.ultrasound.phantom import UniformPhantom, off_centre_autocorrelation, phantom_pose

RAYLEIGH_MEAN_OVER_STD = float(np.sqrt(np.pi / (4.0 - np.pi)))  # 1.913


@pytest.fixture(scope="module")
def renderer(anat):
    return UltrasoundRenderer(anat, ProbeSpec(), seed=3)


def moved(T: np.ndarray, d_probe) -> np.ndarray:
    """Pose translated by ``d_probe`` (m) expressed in the probe frame."""
    out = T.copy()
    out[:3, 3] += T[:3, :3] @ np.asarray(d_probe, dtype=float)
    return out


def rotated_about_x(T: np.ndarray, angle: float) -> np.ndarray:
    """Pose rolled by ``angle`` (rad) about the probe's elevation axis (tilts the array)."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ R
    return out


def homogeneous_region(r: UltrasoundRenderer, frame: Frame) -> np.ndarray:
    """Native-grid mask of soft tissue away from interfaces with a flat deterministic amplitude.

    All elevation planes must be soft tissue (no partial volume), 6 samples from any other
    label (no specular echo), and the round-trip gain x TGC x coupling within 12 % of its median
    (no shadow / enhancement gradient), so what remains is speckle.
    """
    soft = np.all(r._labels == Tissue.SOFT, axis=0)
    mask = binary_erosion(soft, iterations=6)
    amp = r.echo_model.gain * r._tgc * frame.line_coupling[None, :]
    med = np.median(amp[mask])
    return mask & (np.abs(amp / med - 1.0) < 0.12)


def region_corr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    x, y = a[mask] - a[mask].mean(), b[mask] - b[mask].mean()
    return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))


# ----------------------------------------------------------------------------- physics
def test_fully_developed_speckle_is_rayleigh(renderer, views):
    """Envelope mean/std over homogeneous tissue is the Rayleigh 1.91 (fully developed speckle)."""
    ratios = []
    for dx in (-6e-3, -3e-3, 0.0, 3e-3, 6e-3):  # independent speckle realisations (elevation steps)
        f = renderer.render(moved(views["cca_transverse"], [dx, 0, 0]), force_n=3.0)
        m = homogeneous_region(renderer, f)
        assert m.sum() > 1000, "too few homogeneous samples for a statistic"
        env = f.envelope[m]
        ratios.append(env.mean() / env.std())
    assert abs(np.mean(ratios) - RAYLEIGH_MEAN_OVER_STD) < 0.15, ratios


def test_lumens_are_anechoic_and_walls_bright(renderer, views):
    f = renderer.render(views["cca_transverse"], force_n=3.0)
    img = f.image.astype(float)
    tissue = np.median(img[f.labels == Tissue.SOFT])
    lumen_core = binary_erosion(f.labels == Tissue.CCA, iterations=3)
    lumen = img[lumen_core].mean()
    wall = np.median(img[f.labels == Tissue.WALL])
    assert lumen_core.sum() > 200
    assert lumen < 0.25 * tissue, (lumen, tissue)
    assert wall > tissue, (wall, tissue)


def test_bone_casts_an_acoustic_shadow(renderer, views):
    """Below the first bone sample of a line the echo is gone (attenuation + reflection)."""
    f = renderer.render(views["cca_transverse"], force_n=3.0)
    lab = renderer._labels[renderer.beam.centre]
    env = f.envelope
    below, beside = [], []
    for j in range(lab.shape[1]):
        hits = np.flatnonzero(lab[:, j] == Tissue.BONE)
        if hits.size >= 8 and hits[0] + 20 < lab.shape[0]:
            below.append(env[hits[0] + 12 :, j].mean())
    soft = lab == Tissue.SOFT
    beside.append(env[soft].mean())
    assert below, "the standard CCA view should show a transverse process"
    assert np.median(below) < 0.1 * np.mean(beside)  # >= 20 dB darker: down to the noise floor


def test_posterior_enhancement_below_the_artery(renderer, views):
    """Tissue below the low-attenuation lumen is brighter than tissue beside it at equal depth."""
    renderer.render(views["cca_transverse"], force_n=3.0)
    lab = renderer._labels[renderer.beam.centre]
    lumen_cols = np.flatnonzero((lab == Tissue.CCA).any(axis=0))
    lumen_rows = np.flatnonzero((lab == Tissue.CCA).any(axis=1))
    rows = slice(lumen_rows.max() + 12, lumen_rows.max() + 40)
    core = lumen_cols[len(lumen_cols) // 4 : -len(lumen_cols) // 4]
    gain = renderer.echo_model.gain
    # Lines that miss the vessel but pass through soft tissue only, same depth band.
    others = [j for j in range(lab.shape[1]) if j not in set(lumen_cols)
              and np.all(np.isin(lab[: rows.stop, j], [Tissue.SKIN, Tissue.FAT, Tissue.MUSCLE, Tissue.SOFT]))]
    assert len(core) > 3 and len(others) > 3
    assert gain[rows][:, core].mean() > 1.5 * gain[rows][:, others].mean()


# -------------------------------------------------------------- speckle fixed to tissue
def test_speckle_moves_with_the_tissue_and_decorrelates_in_elevation(renderer, views):
    T0 = views["cca_transverse"]
    f0 = renderer.render(T0, force_n=3.0)
    m0 = homogeneous_region(renderer, f0)
    for d in ([0, 1e-4, 0], [0, 0, 1e-4], [1e-4, 0, 0]):  # 0.1 mm lateral, axial, elevational
        f1 = renderer.render(moved(T0, d), force_n=3.0)
        m = m0 & homogeneous_region(renderer, f1)
        assert region_corr(f0.envelope, f1.envelope, m) > 0.8, d
    slice_m = ProbeSpec().slice_thickness_mm * 1e-3
    f2 = renderer.render(moved(T0, [3 * slice_m, 0, 0]), force_n=3.0)
    m = m0 & homogeneous_region(renderer, f2)
    assert abs(region_corr(f0.envelope, f2.envelope, m)) < 0.3


def _phantom_peaks(speckle: SpeckleConfig, n_poses: int = 4) -> list[float]:
    """Largest off-centre envelope autocorrelation of phantom frames at random poses."""
    probe = ProbeSpec()
    pitch = (probe.depth_m / probe.axial_samples, probe.footprint_m / probe.n_lines)
    r = UltrasoundRenderer(UniformPhantom(), probe, seed=1, speckle=speckle)
    rng = np.random.default_rng(4)
    peaks = []
    for _ in range(n_poses):
        T = phantom_pose(rng.uniform(0, 2 * np.pi), rng.uniform(-0.3, 0.3), tuple(rng.uniform(-0.01, 0.01, 2)))
        f = r.render(T, force_n=3.0)
        assert f.contact_fraction == 1.0
        env = f.envelope[16:]  # below the skin echo: uniform tissue only
        assert abs(env.mean() / env.std() - RAYLEIGH_MEAN_OVER_STD) < 0.1
        peaks.append(off_centre_autocorrelation(env, pitch)[0])
    return peaks


def test_speckle_never_repeats_inside_an_image():
    """In uniform tissue the envelope correlates with itself nowhere but at zero lag:
    the hashed cells hide the 6.4 mm tile; the plain periodic tile shows it."""
    assert max(_phantom_peaks(SpeckleConfig())) < 0.1
    assert max(_phantom_peaks(SpeckleConfig(hashed_cells=False))) > 0.3


def test_autocorrelation_peak_finds_a_repeat_and_ignores_noise():
    rng = np.random.default_rng(0)
    noise = rng.standard_normal((128, 128))
    assert off_centre_autocorrelation(noise, (1e-4, 1e-4))[0] < 0.1
    tiled = np.tile(rng.standard_normal((128, 32)), (1, 4))  # repeats every 32 columns = 3.2 mm
    peak, lag = off_centre_autocorrelation(tiled, (1e-4, 1e-4))
    assert peak > 0.9 and lag[0] == 0.0
    periods = abs(lag[1]) / 3.2e-3  # any multiple of the period is a repeat
    assert periods >= 0.99 and abs(periods - round(periods)) < 1e-6
    with pytest.raises(ValueError, match="2-D"):
        off_centre_autocorrelation(np.zeros(10), (1e-4, 1e-4))


def _lateral_corr(env: np.ndarray, rows: slice, lag: int = 2) -> float:
    x = env[rows].astype(float)
    x = x - x.mean(axis=1, keepdims=True)
    a, b = x[:, :-lag], x[:, lag:]
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_lateral_resolution_is_finest_at_the_focus():
    """Speckle is laterally widest near the face and deep, narrowest at the transmit focus
    (20 mm): its correlation 0.6 mm across the lines is highest away from the focus."""
    probe = ProbeSpec()
    assert probe.lateral_fwhm_at_m(np.array([0.02]))[0] == pytest.approx(probe.lateral_fwhm_mm * 1e-3)
    env = UltrasoundRenderer(UniformPhantom(), probe, seed=0).render(phantom_pose(0.3), force_n=3.0).envelope
    s = probe.axial_samples
    face, focus, deep = (_lateral_corr(env, slice(int(s * a), int(s * b))) for a, b in
                         ((0.06, 0.19), (0.44, 0.56), (0.87, 1.0)))
    assert face > focus + 0.1 and deep > focus + 0.15, (face, focus, deep)
    flat = UltrasoundRenderer(UniformPhantom(), probe.with_(lateral_dof_mm=None), seed=0).render(
        phantom_pose(0.3), force_n=3.0).envelope
    assert abs(_lateral_corr(flat, slice(int(s * 0.87), s))
               - _lateral_corr(flat, slice(int(s * 0.44), int(s * 0.56)))) < 0.1


def test_far_wall_shows_the_intima_media_double_line(renderer, views):
    """Down the centre line of the CCA's far wall: bright (lumen-intima), dark (media),
    bright (media-adventitia); the same wall without layers has no dark band."""
    from ultrahit.ultrasound.walls import WallLayers

    def far_wall_profile(r: UltrasoundRenderer) -> np.ndarray:
        """Envelope (dB) below the lumen, averaged over the lines through the lumen's middle
        third, each aligned at its last lumen sample (speckle averages out, layers stay)."""
        f = r.render(views["cca_transverse"], force_n=3.0)
        lab = r._labels[r.beam.centre]
        assert f.labels.max() <= Tissue.IJV  # the media is reported as WALL
        cols = np.flatnonzero((lab == Tissue.CCA).any(axis=0))
        third = cols[len(cols) // 3 : 2 * len(cols) // 3]
        rows = [int(np.flatnonzero(lab[:, j] == Tissue.CCA).max()) for j in third]
        stack = np.stack([f.envelope[i + 1 : i + 7, j] for i, j in zip(rows, third)])
        return 20 * np.log10(stack.mean(axis=0) + 1e-9)

    def dip_db(p: np.ndarray) -> float:
        """Depth (dB) of the darkest sample below the lower of the bright samples around it."""
        return max(min(p[:i].max(), p[i + 1 :].max()) - p[i] for i in range(1, len(p) - 1))

    layered = far_wall_profile(renderer)
    plain = far_wall_profile(UltrasoundRenderer(renderer.anatomy, ProbeSpec(), seed=3,
                                                wall_layers=WallLayers(enabled=False)))
    assert dip_db(layered[:5]) > 6.0, layered
    assert dip_db(layered[:5]) > dip_db(plain[:5]) + 3.0, (plain, layered)


def test_fused_scatter_sum_matches_lookup_and_weighting(renderer, views):
    """The compiled gather + elevation sum equals the lookup followed by numpy weighting."""
    T = views["bifurcation_transverse"]
    renderer.render(T, force_n=3.0)  # fills the labels of this pose
    beam, tex = renderer.beam, renderer.texture
    q = np.empty(beam.shape, dtype=np.uint16)
    tex.lookup(beam, T[:3, :3], T[:3, 3], None, q)
    pairs = q.view(np.int8).reshape(beam.shape + (2,)).astype(np.float32)
    w = renderer._luts[np.arange(beam.shape[0])[:, None, None], renderer._labels]
    ref = ((pairs[..., 0] + 1j * pairs[..., 1]) * w).sum(axis=0)
    iq = np.empty(beam.shape[1:], np.complex64)
    raw = np.empty(beam.shape[1:], np.complex64)
    tex.scatter(beam, T[:3, :3], T[:3, 3], None, renderer._labels, renderer._luts, iq, raw)
    assert np.allclose(iq, ref, rtol=1e-5, atol=1e-6)
    c = pairs[beam.centre]
    assert np.array_equal(raw, ((c[..., 0] + 1j * c[..., 1]) * np.float32(tex.scale)).astype(np.complex64))


def test_fast_texture_lookup_matches_reference_sampling(views):
    tex = ScattererTexture(SpeckleConfig(), seed=11)
    beam = BeamGrid(ProbeSpec.fast())
    T = views["bifurcation_transverse"]
    out = np.empty(beam.shape, dtype=np.uint16)
    tex.lookup(beam, T[:3, :3], T[:3, 3], None, out)
    q = out.view(np.int8).reshape(beam.shape + (2,)).astype(np.float32)
    fast = (q[..., 0] + 1j * q[..., 1]) * tex.scale
    k, i, j = np.meshgrid(np.arange(beam.shape[0]), np.arange(beam.shape[1]), np.arange(beam.shape[2]), indexing="ij")
    p_probe = np.stack([beam.x[k], beam.y[j], beam.z[i]], axis=-1).reshape(-1, 3)
    ref = tex.sample(p_probe @ T[:3, :3].T + T[:3, 3]).reshape(beam.shape)
    # Fixed-point and float rounding may differ on a voxel boundary, nowhere else.
    assert np.mean(np.isclose(fast, ref)) > 0.999
    assert abs(np.mean(np.abs(ref) ** 2) - 1.0) < 0.1  # unit mean power


def test_label_volume_agrees_with_anatomy_including_compressed_vein(anat, renderer, views):
    vol = renderer.volume
    rng = np.random.default_rng(0)
    T = views["ijv_transverse"]
    for c in (0.0, 0.5, 0.9):
        out = np.empty(renderer.beam.shape, dtype=np.uint8)
        vol.lookup(renderer.beam, T[:3, :3], T[:3, 3], None, c, out)
        beam = renderer.beam
        n = 4000
        k, i, j = (rng.integers(0, beam.shape[0], n), rng.integers(0, beam.shape[1], n),
                   rng.integers(0, beam.shape[2], n))
        p = np.stack([beam.x[k], beam.y[j], beam.z[i]], axis=-1) @ T[:3, :3].T + T[:3, 3]
        # The renderer answers for the nearest voxel centre, as LabelGrid.lookup does.
        g = anat.grid
        centres = g.origin + np.rint((p - g.origin) / g.spacing) * g.spacing
        ref = anat.labels_at(centres, ijv_compression=round(c * 32) / 32)
        assert np.mean(out[k, i, j] == ref) > 0.995, c
        assert np.any(ref == Tissue.IJV) or c > 0.8


# --------------------------------------------------------------------- contact & force
def test_no_contact_gives_a_dark_image(renderer, views):
    f = renderer.render(moved(views["cca_transverse"], [0, 0, -0.015]), force_n=0.0)
    assert f.contact_fraction == 0.0
    assert f.ijv_compression == 0.0
    assert f.image.mean() < 8.0
    on = renderer.render(views["cca_transverse"], force_n=3.0)
    assert on.contact_fraction == 1.0 and on.image.mean() > 60.0
    # Face on the skin but turned away from it (beam into the air): no coupling either.
    away = views["cca_transverse"].copy()
    away[:3, 1:3] *= -1.0
    f = renderer.render(away, force_n=3.0)
    assert f.contact_fraction == 0.0 and f.image.mean() < 8.0


def test_tilted_probe_gives_a_partial_image(renderer, views):
    f = renderer.render(rotated_about_x(views["cca_transverse"], np.radians(25)), force_n=3.0)
    assert 0.1 < f.contact_fraction < 0.9
    cols = f.image.mean(axis=0)
    assert cols.max() > 60.0 and cols.min() < 8.0  # one side imaged, the other dark


def test_low_force_is_darker_and_noisier(renderer, views):
    T = views["cca_transverse"]
    hi = renderer.render(T, force_n=4.0)
    lo = renderer.render(T, force_n=0.1)
    soft_hi = hi.image[hi.labels == Tissue.SOFT].mean()
    soft_lo = lo.image[lo.labels == Tissue.SOFT].mean()
    assert soft_lo < soft_hi - 15.0
    assert lo.contact_fraction < hi.contact_fraction  # the neck conforms less without force


def test_jugular_vein_area_shrinks_with_force(renderer, views):
    T = views["ijv_transverse"]
    areas = [int(np.sum(renderer.render(T, force_n=f).labels == Tissue.IJV)) for f in (0.5, 3.0, 9.0)]
    assert areas[0] > 500
    assert areas[0] > areas[1] > areas[2]
    assert areas[2] < 0.4 * areas[0]


def test_pressing_in_pulls_deep_structures_up(renderer, views):
    """Indentation compresses tissue toward the probe: the artery appears shallower."""
    T = views["cca_transverse"]

    def top_row(frame: Frame) -> int:
        return int(np.flatnonzero((frame.labels == Tissue.CCA).any(axis=1)).min())

    flat = renderer.render(T, force_n=3.0, indentation_m=0.0)
    pressed = renderer.render(T, force_n=3.0, indentation_m=0.004)
    assert top_row(pressed) < top_row(flat) - 10


# ------------------------------------------------------------------ geometry & output
def test_image_geometry_follows_the_probe_frame(anat, renderer, views):
    """Row 0 is the face (skin on top), rows grow with depth; the centre column samples the
    anatomy straight down the beam; column 0 is probe -y."""
    T = views["cca_transverse"]
    p = renderer.probe
    f = renderer.render(T, force_n=3.0)
    assert f.image.shape == p.image_size and f.image.dtype == np.uint8
    assert f.labels.shape == p.image_size and f.labels.dtype == np.uint8
    assert f.envelope.shape == (p.axial_samples, p.n_lines) and f.envelope.dtype == np.float32
    assert np.all(f.labels[2:4] == Tissue.SKIN)  # skin under the face (row 0 may hit a boundary voxel)
    h, w = p.image_size
    z = (np.arange(h) + 0.5) * p.depth_m / h
    beam_pts = T[:3, 3] + z[:, None] * T[:3, 2]
    ref = anat.labels_at(beam_pts, ijv_compression=f.ijv_compression)
    col = f.labels[:, w // 2 - 1 : w // 2 + 1]
    assert np.mean((col == ref[:, None]).any(axis=1)) > 0.95
    # Lateral orientation: column index grows with probe +y from -footprint/2.
    cca = anat.vessels["CCA"]
    x_view = T[:3, 3][0]
    centre = cca.centerline[np.argmin(np.abs(cca.centerline[:, 0] - x_view))]
    for shift in (0.0, 0.005):
        Ts = moved(T, [0, shift, 0])
        fs = renderer.render(Ts, force_n=3.0)
        y_c = float((centre - Ts[:3, 3]) @ Ts[:3, 1])
        expected_col = (y_c + p.footprint_m / 2) / p.footprint_m * w
        cols = np.flatnonzero((fs.labels == Tissue.CCA).any(axis=0))
        assert abs(cols.mean() - expected_col) < 4.0, (shift, cols.mean(), expected_col)


def test_rendering_is_deterministic_for_a_seed(anat, views):
    T = views["bifurcation_transverse"]
    a = UltrasoundRenderer(anat, ProbeSpec.fast(), seed=5).render(T, force_n=2.0)
    b = UltrasoundRenderer(anat, ProbeSpec.fast(), seed=5).render(T, force_n=2.0)
    c = UltrasoundRenderer(anat, ProbeSpec.fast(), seed=6).render(T, force_n=2.0)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.labels, b.labels)
    assert not np.array_equal(a.image, c.image)
    assert np.array_equal(a.labels, c.labels)  # the anatomy does not depend on the seed
    assert a.image.shape == ProbeSpec.fast().image_size


class _PrivateGrid:
    """The same anatomy with its labels in a plain, unpadded grid: the renderer must copy them."""

    def __init__(self, anat):
        from types import SimpleNamespace
        g = anat.grid
        self._anat = anat
        self.grid = SimpleNamespace(origin=g.origin, spacing=g.spacing, labels=g.labels & np.uint8(0x7F))

    def __getattr__(self, name):
        return getattr(self._anat, name)


def test_renderers_share_the_anatomys_grid_and_render_as_with_a_copy(anat, views):
    """Every renderer of a subject (the console's, a trial batch's, one per render seed) reads
    the anatomy's one label grid in place instead of a ~50 MB copy each, leaves the anatomy's
    own labels as they were, and renders exactly what a renderer on a private copy renders."""
    rng = np.random.default_rng(1)
    g = anat.grid
    pts = g.origin + rng.uniform(-5, np.array(g.labels.shape) + 5, (20000, 3)) * g.spacing
    before = anat.labels_at(pts, ijv_compression=0.4)
    a, b = UltrasoundRenderer(anat, ProbeSpec.fast(), seed=5), UltrasoundRenderer(anat, ProbeSpec.fast(), seed=6)
    assert a.volume.shares_grid and np.shares_memory(a.volume.padded, g.padded)
    assert np.shares_memory(b.volume.padded, g.padded)
    private = UltrasoundRenderer(_PrivateGrid(anat), ProbeSpec.fast(), seed=5)
    assert not private.volume.shares_grid and not np.shares_memory(private.volume.padded, g.padded)
    assert np.array_equal(private.volume.padded, a.volume.padded)  # the same border and flags
    for name in ("ijv_transverse", "bifurcation_transverse", "ica_longitudinal"):
        for force in (1.0, 6.0):  # the flagged jugular voxels answer for the vein's compression
            fa, fp = a.render(views[name], force_n=force), private.render(views[name], force_n=force)
            assert np.array_equal(fa.image, fp.image) and np.array_equal(fa.labels, fp.labels), (name, force)
    assert np.array_equal(anat.labels_at(pts, ijv_compression=0.4), before)
    assert g.labels.max() >= 0x80 and anat.grid.lookup(pts).max() < 0x80  # flags set, never read as tissue


_FRAME_DIGEST = """
import hashlib
from ultrahit.anatomy import Subject, standard_views
from ultrahit.ultrasound import ProbeSpec, UltrasoundRenderer
anat = Subject.standard().anatomy()
frame = UltrasoundRenderer(anat, ProbeSpec(), seed=2).render(standard_views(anat)["ica_longitudinal"], force_n=3.0)
print(hashlib.sha256(frame.envelope.tobytes()).hexdigest(), hashlib.sha256(frame.image.tobytes()).hexdigest())
"""


def test_envelope_and_image_are_bit_identical_between_processes():
    """Two processes whose heaps place numpy's buffers differently (glibc's mmap threshold) give
    the same envelope and image bytes (cv2.magnitude used to differ in the last bit)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[2])
    digests = []
    for threshold in (None, "4000000000"):
        env = dict(os.environ, PYTHONPATH=root)
        env.pop("MALLOC_MMAP_THRESHOLD_", None)
        if threshold:
            env["MALLOC_MMAP_THRESHOLD_"] = threshold  # big arrays on the brk heap: other alignment
        out = subprocess.run([sys.executable, "-c", _FRAME_DIGEST], cwd=root, env=env, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        digests.append(out.stdout.split())
    assert digests[0] == digests[1]


def test_aligned_buffers_start_on_64_bytes():
    from ultrahit.ultrasound.acoustics import aligned_empty

    for shape, dtype in (((7,), np.uint8), ((256, 128), np.float32), ((3, 5, 2), np.complex64)):
        a = aligned_empty(shape, dtype)
        assert a.shape == shape and a.dtype == dtype and a.flags.c_contiguous and a.ctypes.data % 64 == 0


def test_every_standard_view_is_in_contact_and_shows_its_vessel(renderer, views):
    expect = {
        "cca_transverse": Tissue.CCA,
        "bifurcation_transverse": Tissue.ICA,
        "ica_longitudinal": Tissue.ICA,
        "eca_longitudinal": Tissue.ECA,
        "ijv_transverse": Tissue.IJV,
    }
    for name, tissue in expect.items():
        # 3 N, a light scanning pressure (the expert works at 4-6 N): since the CCA runs around
        # the neck, the longitudinal footprint spans more skin curvature and needs 3 N for full
        # contact (0.88 at 2 N).
        f = renderer.render(views[name], force_n=3.0)
        assert f.contact_fraction > 0.9, name
        inside = binary_erosion(f.labels == tissue, iterations=2)
        assert inside.sum() > 200, name
        assert f.image[inside].mean() < 0.3 * np.median(f.image[f.labels == Tissue.SOFT]), name


@pytest.mark.parametrize("preset", ["ge_9l", "fast", "high_res"])
def test_presets_render_at_their_image_size(anat, views, preset):
    probe = ProbeSpec.preset(preset)
    f = UltrasoundRenderer(anat, probe).render(views["cca_transverse"], force_n=3.0)
    assert f.image.shape == probe.image_size and f.labels.shape == probe.image_size
    assert f.contact_fraction == 1.0 and 40.0 < f.image.mean() < 200.0


def test_gain_and_tgc_brighten_the_display(anat, views):
    T = views["cca_transverse"]
    base = UltrasoundRenderer(anat, ProbeSpec.fast(), seed=1).render(T, force_n=3.0)
    louder = UltrasoundRenderer(anat, ProbeSpec.fast().with_(gain_db=6.0), seed=1).render(T, force_n=3.0)
    soft = (base.labels == Tissue.SOFT) & (base.image > 5) & (base.image < 230)
    step = 6.0 * 255.0 / ProbeSpec().dynamic_range_db  # 6 dB in grey levels
    assert abs((louder.image[soft].astype(float) - base.image[soft]).mean() - step) < 3.0
    no_tgc = UltrasoundRenderer(anat, ProbeSpec.fast().with_(tgc_db_per_cm=0.0), seed=1).render(T, force_n=3.0)
    h = base.image.shape[0]
    deep = slice(3 * h // 4, h)
    assert no_tgc.image[deep].mean() < base.image[deep].mean() - 20.0  # deep tissue fades without TGC


def test_bifurcation_gallery_pose_shows_two_lumens(anat, renderer):
    f = renderer.render(bifurcation_two_lumens_pose(anat), force_n=3.0)
    assert (f.labels == Tissue.ICA).sum() > 300 and (f.labels == Tissue.ECA).sum() > 150


def test_gallery_writes_readable_pngs(tmp_path, views):
    import cv2

    subset = (GALLERY_VIEWS[0], GALLERY_VIEWS[-1])
    paths = render_gallery(Subject.standard(), tmp_path / "gallery", probe=ProbeSpec.fast(), views=subset)
    names = sorted(p.name for p in paths)
    assert names == sorted([f"{v.key}.png" for v in subset] + ["top_view.png", "gallery.png"])
    for p in paths:
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 200 and img.std() > 10
    with pytest.raises(ValueError, match="at least one"):
        render_gallery(Subject.standard(), tmp_path / "none", views=())


def test_label_overlay_tints_by_tissue_colour():
    from ultrahit.anatomy import TISSUE_PROPS

    img = np.full((4, 4), 100, dtype=np.uint8)
    lab = np.zeros((4, 4), dtype=np.uint8)
    lab[0, 0] = Tissue.CCA
    frame = Frame(img, lab, np.zeros((4, 4), np.float32), 1.0, np.ones(4, np.float32), 0.0, 3.0)
    rgb = label_overlay(frame, TISSUE_PROPS, alpha=0.5)
    expected = 0.5 * 100 + 0.5 * np.asarray(TISSUE_PROPS[Tissue.CCA].color)
    assert np.allclose(rgb[0, 0], expected, atol=1)
    assert np.allclose(rgb[1, 1], 0.5 * 100 + 0.5 * np.asarray(TISSUE_PROPS[Tissue.OUTSIDE].color), atol=1)


# ------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "pose",
    [np.eye(3), np.eye(4)[:3], np.full((4, 4), np.nan), np.diag([1.0, 1.0, 2.0, 1.0]),
     np.diag([1.0, 1.0, -1.0, 1.0]), "pose"],
)
def test_bad_pose_is_rejected(renderer, pose):
    with pytest.raises(ValueError, match="T_patient_probe"):
        renderer.render(pose)


@pytest.mark.parametrize("force", [-0.1, float("nan"), float("inf"), "3N"])
def test_bad_force_is_rejected(renderer, views, force):
    with pytest.raises(ValueError, match="force_n"):
        renderer.render(views["cca_transverse"], force_n=force)


def test_bad_indentation_and_config_are_rejected(anat, renderer, views):
    with pytest.raises(ValueError, match="indentation_m"):
        renderer.render(views["cca_transverse"], indentation_m=-0.001)
    with pytest.raises(ValueError, match="n_lines"):
        ProbeSpec(n_lines=3)
    with pytest.raises(ValueError, match="depth_mm"):
        ProbeSpec(depth_mm=0.0)
    with pytest.raises(ValueError, match="image_size"):
        ProbeSpec(image_size=(256,))
    with pytest.raises(ValueError, match="preset"):
        ProbeSpec.preset("9L-turbo")
    with pytest.raises(ValueError, match="power of two"):
        SpeckleConfig(size=100)
    with pytest.raises(ValueError, match="hashed_cells"):
        SpeckleConfig(hashed_cells="yes")
    with pytest.raises(ValueError, match="lateral_dof_mm"):
        ProbeSpec(lateral_dof_mm=0.0)
    from ultrahit.ultrasound import UniformPhantom, WallLayers

    with pytest.raises(ValueError, match="media_mm"):
        WallLayers(media_mm=-0.1)
    with pytest.raises(ValueError, match="spacing_m"):
        UniformPhantom(spacing_m=0.0)
    with pytest.raises(ValueError, match="anatomy"):
        UltrasoundRenderer(object())
