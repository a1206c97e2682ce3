"""B-mode image formation: :class:`UltrasoundRenderer` turns a probe pose and force into a
:class:`Frame` (uint8 image, per-pixel tissue labels, envelope, contact share).

Pipeline per frame, all on ``(K, S, L)`` = (elevation plane, axial sample,
beam line) arrays with buffers allocated once:

1. Contact: each element's coupling from the skin signed distance at its position (the neck
   conforms to the flat face more with more force); pressing in (penetration of the pose, or
   ``indentation_m``) pushes the tissue ahead of the face, the push decaying with depth, so
   deep structures come closer to the face. Force also sets the coupling quality (low force:
   darker, noisier) and the jugular vein's compression.
2. Labels of every sample from the anatomy (static voxel grid + cached compressible jugular vein,
   flattened by ``anatomy.ijv_compression(force)``), over several elevational planes.
   The media of the arterial walls gets its own internal label (:mod:`.walls`: the
   intima-media double line).
3. Scatterers fixed to the tissue (:class:`ScattererTexture`, never repeating inside an
   image), weighted by each plane's echogenicity and the elevation beam profile and summed
   coherently -> partial volume (one compiled pass).
4. Specular echoes at impedance jumps (angle dependent), cumulative attenuation and interface
   transmission loss down each line (shadowing below bone/air, enhancement below lumens).
5. Separable PSF (complex baseband of an axial Gabor pulse = Gaussian envelope; lateral
   Gaussian, narrowest at the transmit focus and wider toward the face and the depth, filtered
   in depth bands) with ``cv2.sepFilter2D``; electronic noise; envelope ``|IQ|``; TGC; log
   compression to the dynamic range; resize to ``image_size``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Mapping

import cv2
import numpy as np

from .acoustics import AcousticTables, EchoModel, aligned_empty
from .beam import BeamGrid
from .labelvolume import LabelVolume
from .probe import ProbeSpec
from .speckle import ScattererTexture, SpeckleConfig
from .walls import MEDIA_LABEL, WallLayers, mark_media

__all__ = ["Frame", "UltrasoundRenderer"]

# Grey level of unit-echogenicity tissue at zero gain (the log-compression reference).
_TISSUE_GREY = 120.0
# Electronic-noise frames pre-generated and cycled (noise flickers; it is not a fixed pattern).
_NOISE_BANK = 8
_POSE_TOL = 1e-4
# Beam/skin-normal cosine floor: a beam grazing the skin would otherwise give huge distances.
_MIN_INCIDENCE_COS = 0.5
# Step along the beam used to measure the beam/skin incidence from the signed distance (m).
_SLOPE_STEP_M = 1e-3
# Beam/skin-normal cosine below which a line cannot couple (face turned away from the skin).
_MIN_FACING_COS = 0.2
# Largest tissue displacement modelled (m); a pose deeper in the body is not a physical press.
_MAX_INDENTATION_M = 0.02
# ultrahit.anatomy.Tissue.WALL (numeric: the anatomy package is imported lazily).
_WALL_LABEL = 8
# Depth bands of the depth-dependent lateral PSF.
_LATERAL_BANDS = 16


@dataclass
class Frame:
    """One rendered B-mode frame.

    Attributes:
        image: ``uint8 (H, W)`` B-mode image; row 0 is the probe face, column 0 is probe
            ``y = -footprint/2``.
        labels: ``uint8 (H, W)`` tissue id (``ultrahit.anatomy.Tissue``) per pixel, centre
            elevation plane, in the same (deformed) geometry as the image.
        envelope: ``float32 (axial_samples, n_lines)`` echo envelope after TGC and before log
            compression, in units of the mean envelope of unit-echogenicity speckle.
        contact_fraction: Share of beam lines coupled to the skin (geometric coupling >= 0.5:
            the element within reach of the skin and the face looking into it), 0..1.
        line_coupling: ``float32 (n_lines,)`` amplitude coupling of each line (geometry x force
            quality), 0..1.
        ijv_compression: Jugular-vein compression used for this frame (0 when not in contact).
        force_n: Probe force (N) the frame was rendered with.
    """

    image: np.ndarray
    labels: np.ndarray
    envelope: np.ndarray
    contact_fraction: float
    line_coupling: np.ndarray
    ijv_compression: float
    force_n: float


def _tissue_props() -> Mapping[Any, Any]:
    from ultrahit.anatomy import TISSUE_PROPS  # deferred: keeps the probe/speckle modules standalone

    return TISSUE_PROPS


def _gaussian_kernel(sigma_px: float) -> np.ndarray:
    """Normalised (sum of squares 1) Gaussian taps; speckle power is then preserved."""
    sigma_px = max(sigma_px, 0.35)
    half = max(1, int(math.ceil(3.0 * sigma_px)))
    t = np.arange(-half, half + 1, dtype=np.float64)
    k = np.exp(-0.5 * (t / sigma_px) ** 2)
    return (k / np.sqrt(np.sum(k**2))).astype(np.float32)


class UltrasoundRenderer:
    """Fast B-mode simulator for one subject's anatomy and one probe.

    Builds a private padded copy of the anatomy's label grid (~55 MB for the standard neck) and
    per-frame buffers, so ``render`` allocates almost nothing; an instance is not thread-safe
    (use one per thread).

    Args:
        anatomy: An ``ultrahit.anatomy.Anatomy`` (needs ``grid``, ``labels_at``,
            ``skin_signed_distance``, ``ijv_compression``, ``ijv_section``, ``vessels``).
        probe: Probe and display settings.
        seed: Seed of the scatterer texture and the noise; equal seeds and equal call sequences
            give identical frames (the electronic noise cycles through a small bank from frame
            to frame, so it flickers like a real scanner's while staying reproducible).
        speckle: Scatterer-texture settings.
        tissue_props: Label -> ``TissueProps`` table; default ``ultrahit.anatomy.TISSUE_PROPS``.
        wall_layers: Intima-media layering of the arterial walls (:class:`WallLayers`).
    """

    def __init__(
        self,
        anatomy: Any,
        probe: ProbeSpec = ProbeSpec(),
        seed: int = 0,
        speckle: SpeckleConfig = SpeckleConfig(),
        tissue_props: Mapping[Any, Any] | None = None,
        wall_layers: WallLayers = WallLayers(),
    ) -> None:
        if not isinstance(probe, ProbeSpec):
            raise ValueError(f"probe must be a ProbeSpec, got {type(probe).__name__}")
        for attr in ("grid", "labels_at", "skin_signed_distance", "ijv_compression", "ijv_section", "vessels"):
            if not hasattr(anatomy, attr):
                raise ValueError(f"anatomy lacks '{attr}'; pass an ultrahit.anatomy.Anatomy")
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.anatomy = anatomy
        self.probe = probe
        self.seed = int(seed)
        self.beam = BeamGrid(probe)
        self.label_beam = BeamGrid(probe, probe.label_axial_decimation)
        self.volume = LabelVolume(anatomy)
        self.texture = ScattererTexture(speckle, seed=self.seed)
        props = tissue_props if tissue_props is not None else _tissue_props()
        self.wall_layers = wall_layers
        wall_atten = next((float(p.attenuation_db_cm_mhz) for t, p in props.items() if int(t) == _WALL_LABEL), 1.0)
        media = {MEDIA_LABEL: (wall_layers.media_echogenicity, wall_layers.media_impedance_mrayl, wall_atten)}
        self.tables = AcousticTables(props, probe, extra_labels=media)
        # Output label maps name the media as the wall it belongs to.
        self._out_lut = np.arange(256, dtype=np.uint8)
        self._out_lut[MEDIA_LABEL] = _WALL_LABEL
        self.echo_model = EchoModel(self.tables, probe)

        k, s, l = self.beam.shape
        dz = probe.depth_m / s
        dy = probe.footprint_m / l
        fwhm = 2.0 * math.sqrt(2.0 * math.log(2.0))
        self._kx = _gaussian_kernel(probe.lateral_fwhm_mm * 1e-3 / fwhm / dy)  # along lines, at the focus
        self._ky = _gaussian_kernel(probe.axial_fwhm_m / fwhm / dz)  # along depth
        # The lateral PSF widens away from the focus. Lateral filtering acts on each row alone,
        # so depth bands of rows with their own kernel are exact and cost one pass in all;
        # 16 bands keep the width step between neighbours under ~10 %.
        edges = np.linspace(0, s, min(_LATERAL_BANDS, s) + 1).round().astype(int)
        if probe.lateral_dof_mm is None:
            edges = np.array([0, s])
        self._lateral_bands = []
        for r0, r1 in zip(edges[:-1], edges[1:]):
            width = float(probe.lateral_fwhm_at_m(self.beam.z[r0:r1].mean()))
            # (1, N) row kernels for cv2.filter2D: cheaper than a separable pass with a 1-tap column.
            self._lateral_bands.append((int(r0), int(r1), _gaussian_kernel(width / fwhm / dy).reshape(1, -1)))
        self._ky_col = self._ky.reshape(-1, 1)
        self._element_y = self.beam.y[:, None]  # element positions along the array
        decay_m = probe.indentation_decay_mm * 1e-3
        self._decay = np.exp(-self.beam.z / decay_m).astype(np.float32)
        self._decay_lab = np.exp(-self.label_beam.z / decay_m).astype(np.float32)
        self._tgc = (10.0 ** (probe.tgc_gain_db() / 20.0)).astype(np.float32)[:, None]
        # Echogenicity tables per elevation plane, with the beam-profile weight and the
        # texture's int8 step folded in.
        w = self.beam.weights * self.texture.scale
        self._luts = (w[:, None] * self.tables.echo[None, :]).astype(np.float32)

        # Per-frame buffers.
        self._labels = aligned_empty((k, s, l), np.uint8)
        self._labels_dec = aligned_empty(self.label_beam.shape, np.uint8)
        self._disp_lab = aligned_empty(self.label_beam.shape[1:], np.float32)
        self._iq = aligned_empty((s, l), np.complex64)
        self._tex_c = aligned_empty((s, l), np.complex64)
        self._iq_f = aligned_empty((s, l, 2), np.float32)
        self._amp = aligned_empty((s, l), np.float32)
        self._disp = aligned_empty((s, l), np.float32)
        self._env = aligned_empty((s, l), np.float32)
        self._logv = aligned_empty((s, l), np.float32)
        self._sq = aligned_empty((s, l), np.float32)
        self._lat = aligned_empty((s, l, 2), np.float32)
        self._frame_count = 0
        #: Wall-clock milliseconds of each pipeline stage in the last render (for bench/).
        self.stage_ms: dict[str, float] = {}

        self._ref = self._calibrate()
        rng = np.random.default_rng([self.seed, 1])
        noise = aligned_empty((_NOISE_BANK, s, l, 2), np.float32)
        noise[...] = rng.standard_normal((_NOISE_BANK, s, l, 2), dtype=np.float32)
        for i in range(_NOISE_BANK):
            noise[i] = cv2.sepFilter2D(noise[i], -1, self._kx, self._ky, borderType=cv2.BORDER_REFLECT_101)
        rms = float(np.sqrt(np.mean(np.sum(noise**2, axis=-1))))
        # Electronic noise enters before the TGC amplifier, so deep noise is amplified with it.
        # The 1/ref in the receive gain puts the envelope in units of the mean envelope of
        # unit-echogenicity speckle.
        self._tgc /= np.float32(self._ref)
        noise *= np.float32(10.0 ** (probe.noise_db / 20.0) / rms)
        noise *= self._tgc[None, :, :, None] * np.float32(self._ref)
        self._noise = noise
        # Log compression: grey = a * ln(env) + b, with env = 1 at _TISSUE_GREY; envelopes
        # below `floor` map to grey 0 (clamping first keeps convertScaleAbs' abs() harmless).
        self._log_a = float(255.0 / probe.dynamic_range_db * 20.0 / math.log(10.0))
        self._log_b = float(_TISSUE_GREY)
        self._floor = np.float32(math.exp(-self._log_b / self._log_a))

    # ------------------------------------------------------------ calibration
    def _calibrate(self) -> float:
        """Mean speckle envelope of unit echogenicity after the PSF (the display reference)."""
        rng = np.random.default_rng([self.seed, 2])
        # Unit echogenicity everywhere: every label weighs the plane's beam-profile weight.
        unit = np.repeat((self.beam.weights * self.texture.scale).astype(np.float32)[:, None], 256, axis=1)
        zeros = np.zeros(self.beam.shape, dtype=np.uint8)
        means = []
        for _ in range(4):
            q, r = np.linalg.qr(rng.standard_normal((3, 3)))
            rot = q * np.sign(np.diag(r))
            if np.linalg.det(rot) < 0:
                rot[:, 0] = -rot[:, 0]
            self.texture.scatter(self.beam, rot, rng.uniform(-0.05, 0.05, 3), None, zeros, unit, self._iq, self._tex_c)
            filt = cv2.sepFilter2D(self._iq.view(np.float32).reshape(self._iq_f.shape), -1, self._kx, self._ky)
            means.append(float(np.mean(np.sqrt(np.sum(filt.astype(np.float64) ** 2, axis=-1)))))
        return float(np.mean(means))

    # -------------------------------------------------------------- validation
    @staticmethod
    def _check_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        try:
            a = np.asarray(T, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"T_patient_probe must be a 4x4 numeric matrix, got {type(T).__name__}") from None
        if a.shape != (4, 4):
            raise ValueError(f"T_patient_probe must be a 4x4 homogeneous matrix, got shape {a.shape}")
        v = a.ravel().tolist()
        # Scalar Python checks: a handful of numpy calls on a 4x4 would cost more than the frame's
        # whole contact stage.
        if not math.isfinite(sum(v)):
            raise ValueError("T_patient_probe must be finite (got NaN or inf)")
        if max(abs(v[12]), abs(v[13]), abs(v[14]), abs(v[15] - 1.0)) > _POSE_TOL:
            raise ValueError(f"T_patient_probe bottom row must be [0, 0, 0, 1], got {v[12:]}")
        c0, c1, c2 = (v[0], v[4], v[8]), (v[1], v[5], v[9]), (v[2], v[6], v[10])
        dot = lambda p, q: p[0] * q[0] + p[1] * q[1] + p[2] * q[2]  # noqa: E731
        err = max(abs(dot(c0, c0) - 1.0), abs(dot(c1, c1) - 1.0), abs(dot(c2, c2) - 1.0),
                  abs(dot(c0, c1)), abs(dot(c0, c2)), abs(dot(c1, c2)))
        cross = (c0[1] * c1[2] - c0[2] * c1[1], c0[2] * c1[0] - c0[0] * c1[2], c0[0] * c1[1] - c0[1] * c1[0])
        if err > 1e-3 or dot(cross, c2) < 0.0:
            raise ValueError("T_patient_probe rotation must be a proper rotation (orthonormal, det +1)")
        return a[:3, :3], a[:3, 3].copy()

    @staticmethod
    def _check_force(force_n: float, indentation_m: float | None) -> tuple[float, float | None]:
        try:
            f = float(force_n)
        except (TypeError, ValueError):
            raise ValueError(f"force_n must be a number of newtons >= 0, got {force_n!r}") from None
        if not math.isfinite(f) or f < 0:
            raise ValueError(f"force_n must be finite and >= 0 N, got {force_n!r}")
        if indentation_m is None:
            return f, None
        try:
            d = float(indentation_m)
        except (TypeError, ValueError):
            raise ValueError(f"indentation_m must be None or a number of metres, got {indentation_m!r}") from None
        if not math.isfinite(d) or not 0.0 <= d <= 0.03:
            raise ValueError(f"indentation_m must be None or in [0, 0.03] m, got {indentation_m!r}")
        return f, d

    # ----------------------------------------------------------------- contact
    def _contact(
        self, rot: np.ndarray, t: np.ndarray, force: float, indentation: float | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-line coupling (0..1, geometry only), tissue displacement (m) and the face origin.

        ``sd`` is each element's distance outside the skin, measured along the beam (the skin
        normal's signed distance divided by the cosine between beam and normal). The skin is
        brought to the face of every coupled line: a pressed-in element (``sd < 0``) pushes the
        tissue by ``-sd`` into the depth; an element a little outside (``sd > 0``) lifts it, as
        the soft neck conforms to the flat face. Force sets how far the neck conforms: elements
        up to ``coupling_gap_mm + conform_mm_per_n * force`` (capped) outside still couple.
        ``indentation`` moves the face along the beam until its centre is that deep below the
        undeformed skin.
        """
        p = self.probe
        beam_dir = rot[:, 2]
        if indentation is not None:
            # Move the face along the beam until its centre is `indentation` inside the skin.
            sd_c = float(self.anatomy.skin_signed_distance(t[None, :])[0])
            t = t + (sd_c + indentation) * beam_dir
        elements = t[None, :] + self._element_y * rot[:, 1][None, :]
        # One anatomy call: the elements and points 1 mm further along the beam. The difference
        # is -cos(beam, skin normal), turning the normal distance into a distance along the beam.
        probe_pts = np.concatenate([elements, elements + _SLOPE_STEP_M * beam_dir[None, :]])
        sd2 = np.asarray(self.anatomy.skin_signed_distance(probe_pts), dtype=float)
        n = len(elements)
        sd_e = sd2[:n]
        cos_raw = (sd_e - sd2[n:]) / _SLOPE_STEP_M
        sd = sd_e / np.maximum(cos_raw, _MIN_INCIDENCE_COS)
        gap_tol = p.coupling_gap_mm * 1e-3
        reach = gap_tol + min(p.conform_mm_per_n * force, p.max_conform_mm) * 1e-3
        coupling = np.clip((reach - sd) / gap_tol, 0.0, 1.0)
        # A face that does not look into the skin (beam grazing it or pointing away) is not
        # coupled, wherever the element sits.
        coupling *= np.clip((cos_raw - _MIN_FACING_COS) / _MIN_FACING_COS, 0.0, 1.0)
        ind = np.where(coupling > 0.0, np.minimum(-sd, _MAX_INDENTATION_M), 0.0)
        return coupling, ind, t

    def _lookup_labels(
        self, rot: np.ndarray, t: np.ndarray, disp_lab: np.ndarray | None, compression: float
    ) -> np.ndarray:
        """Labels ``(K, S, L)``: looked up on the decimated label grid (where the arterial
        media is marked too), repeated along depth."""
        dec = self.label_beam.axial_decimation
        sample_m = self.probe.depth_m / self.probe.axial_samples * dec
        if dec == 1:
            out = self.volume.lookup(self.label_beam, rot, t, disp_lab, compression, self._labels)
            return mark_media(out, self.wall_layers, sample_m)
        small = self.volume.lookup(self.label_beam, rot, t, disp_lab, compression, self._labels_dec)
        mark_media(small, self.wall_layers, sample_m)
        k, s, l = self._labels.shape
        np.copyto(self._labels.reshape(k, s // dec, dec, l), small[:, :, None, :])
        return self._labels

    # ------------------------------------------------------------------ render
    def restart(self) -> None:
        """Start the noise cycle over, as for a new renderer with this seed.

        An episode's frames then depend only on the seed and the poses rendered since, never on
        how many frames earlier episodes on this instance drew (``ScanEnv.reset`` calls it)."""
        self._frame_count = 0

    def render(self, T_patient_probe: np.ndarray, force_n: float = 3.0, indentation_m: float | None = None) -> Frame:
        """Render the B-mode frame seen from probe pose ``T_patient_probe`` (4x4, metres).

        Args:
            T_patient_probe: Probe pose in the patient frame (ARCHITECTURE.md probe frame).
            force_n: Probe force along the beam (N, >= 0): coupling quality and jugular-vein
                compression.
            indentation_m: Depth (m) of the face centre below the undeformed skin. ``None``
                takes it from the pose itself (a pose inside the skin is pressed in); a value
                moves the face along the beam to that depth, e.g. to press a pose that sits on
                the skin ``indentation_m`` deep.

        Raises:
            ValueError: for a non-4x4, non-finite or non-rigid pose, a negative or non-finite
                force, or an indentation outside ``[0, 0.03]`` m.
        """
        t0 = time.perf_counter()
        rot, t = self._check_pose(T_patient_probe)
        force, indentation = self._check_force(force_n, indentation_m)
        probe = self.probe
        coupling, ind, t = self._contact(rot, t, force, indentation)
        contact_fraction = float(np.mean(coupling >= 0.5))
        quality = probe.min_coupling + (1.0 - probe.min_coupling) * (1.0 - math.exp(-force / probe.contact_force_ref_n))
        line_amp = (coupling * quality).astype(np.float32)
        in_contact = bool(np.any(coupling > 0.0))
        compression = float(self.anatomy.ijv_compression(force)) if in_contact else 0.0

        disp = disp_lab = None
        if np.any(ind != 0.0):
            # Rank-1 outer products through BLAS: much faster than numpy broadcasting here.
            ind32 = ind.astype(np.float32)[None, :]
            disp = np.dot(self._decay[:, None], ind32, out=self._disp)
            disp_lab = np.dot(self._decay_lab[:, None], ind32, out=self._disp_lab)

        t1 = time.perf_counter()
        labels = self._lookup_labels(rot, t, disp_lab, compression)
        t2 = time.perf_counter()
        # Tissue-fixed scatterers, weighted by echogenicity and summed coherently over the
        # elevation planes (partial volume) in one compiled pass; the centre plane's raw
        # scatterers also modulate the specular echoes.
        self.texture.scatter(self.beam, rot, t, disp, labels, self._luts, self._iq, self._tex_c)
        iq = self._iq
        centre = labels[self.beam.centre]
        t4 = time.perf_counter()
        gain, spec = self.echo_model.compute(centre)
        # Specular echoes are coherent; a little tissue texture keeps walls from looking drawn.
        iq += spec
        cv2.multiply(self._tex_c.view(np.float32).reshape(self._iq_f.shape), cv2.merge([spec, spec]),
                     dst=self._tex_c.view(np.float32).reshape(self._iq_f.shape), scale=0.3)
        iq += self._tex_c
        # Round-trip tissue gain x line coupling x TGC (TGC commutes with the PSF up to its
        # slow depth variation, so it is applied here, once).
        np.multiply(self._tgc, line_amp[None, :], out=self._amp)
        cv2.multiply(self._amp, gain, dst=self._amp)
        iq *= self._amp
        t5 = time.perf_counter()

        iq_f = iq.view(np.float32).reshape(self._iq_f.shape)
        for r0, r1, kx in self._lateral_bands:  # lateral PSF of each depth band (symmetric taps)
            cv2.filter2D(iq_f[r0:r1], -1, kx, dst=self._lat[r0:r1], borderType=cv2.BORDER_REFLECT_101)
        cv2.filter2D(self._lat, -1, self._ky_col, dst=self._iq_f, borderType=cv2.BORDER_REFLECT_101)
        cv2.add(self._iq_f, self._noise[self._frame_count % _NOISE_BANK], dst=self._iq_f)
        self._frame_count += 1
        t6 = time.perf_counter()

        # |IQ| with numpy's correctly rounded float32 ops (cv2.magnitude's last bit depends
        # on buffer alignment); the envelope is then bit-identical between processes.
        re, im = self._iq_f[..., 0], self._iq_f[..., 1]
        env = np.multiply(re, re, out=self._env)
        env += np.multiply(im, im, out=self._sq)
        np.sqrt(env, out=env)
        np.maximum(env, self._floor, out=self._logv)
        cv2.log(self._logv, dst=self._logv)
        small = cv2.convertScaleAbs(self._logv, alpha=self._log_a, beta=self._log_b)
        h, w = probe.image_size
        image = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        label_img = cv2.resize(cv2.LUT(centre, self._out_lut), (w, h), interpolation=cv2.INTER_NEAREST)
        t7 = time.perf_counter()
        st = self.stage_ms
        st["contact"] = (t1 - t0) * 1e3
        st["labels"] = (t2 - t1) * 1e3
        st["speckle"] = (t4 - t2) * 1e3
        st["acoustics"] = (t5 - t4) * 1e3
        st["psf_noise"] = (t6 - t5) * 1e3
        st["display"] = (t7 - t6) * 1e3
        return Frame(
            image=image,
            labels=label_img,
            envelope=env.copy(),
            contact_fraction=contact_fraction,
            line_coupling=line_amp,
            ijv_compression=compression,
            force_n=force,
        )
