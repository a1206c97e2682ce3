"""Linear-array probe description (:class:`ProbeSpec`) and its image-formation presets.

The default is a GE 9L-like linear probe for carotid work: 8 MHz centre
frequency, 40 mm footprint, 40 mm display depth, ~1.5 mm elevational slice. Everything the
renderer needs to know about the transducer, the beamformer and the scanner's display settings
(TGC, gain, dynamic range) lives here so a user can change one object to model another probe.

Geometry follows docs/ARCHITECTURE.md: probe frame origin at the face centre, ``z`` into tissue,
``y`` along the array (image columns), ``x`` elevational. Image row 0 is the face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["ProbeSpec"]

# Speed of sound assumed by the beamformer (m/s); fixes the wavelength used for the PSF.
SPEED_OF_SOUND_M_S = 1540.0


@dataclass(frozen=True)
class ProbeSpec:
    """Transducer geometry, beam and display settings of a linear probe.

    All lengths whose name ends in ``_mm`` are millimetres (they are what a probe datasheet
    lists); the renderer converts them to metres.

    Attributes:
        name: Preset name, shown in galleries.
        center_freq_mhz: Centre frequency (MHz). Sets attenuation (dB/cm/MHz x f) and the
            default axial resolution. Default 8.0 (GE 9L: 2.5-9 MHz, carotid presets ~8 MHz).
        fractional_bandwidth: -6 dB pulse bandwidth as a fraction of the centre frequency.
            Sets the axial PSF length. Default 0.5 (axial FWHM ~0.19 mm at 8 MHz).
        footprint_mm: Active array length along probe ``y`` (mm). Default 40.
        depth_mm: Display depth (mm). Default 40.
        slice_thickness_mm: Elevational (probe ``x``) beam width, full width (mm). Default 1.5.
        n_elevation_planes: Planes sampled across the slice thickness; more planes give a
            smoother partial-volume effect at higher cost. Default 3.
        n_lines: Beam lines across the footprint (one per array position). Default 128.
        axial_samples: Samples per beam line over ``depth_mm``. Default 256.
        label_axial_decimation: Tissue labels are looked up every this many axial samples and
            repeated (they come from a 0.3 mm voxel grid, so sampling them at the 0.16 mm echo
            sample spacing adds cost, not detail). Must divide ``axial_samples``. Default 2.
        image_size: Output ``(H, W)`` in pixels; rows are depth, columns are lateral. Default
            (256, 256).
        lateral_fwhm_mm: Lateral PSF full width at half maximum (mm) at the focus. Default 0.5
            (about 1.5 wavelengths x f-number 2 at 8 MHz).
        focus_depth_mm: Transmit focus depth (mm), where the lateral PSF is narrowest. Default
            20 (carotid presets put the focus at the artery, ~15-25 mm deep).
        lateral_dof_mm: Distance from the focus (mm) over which the lateral FWHM grows by a
            factor sqrt(2): ``fwhm(z) = lateral_fwhm_mm * sqrt(1 + ((z - focus) / dof)^2)``
            (single transmit focus with dynamic receive focusing). Default 12: ~1.0 mm at the
            face and at 40 mm. None keeps the lateral resolution the same at every depth.
        dynamic_range_db: Displayed dynamic range (dB) of the log compression. Default 55.
        gain_db: Overall receive gain (dB); 0 puts soft tissue of echogenicity 1 (with the
            TGC matching its attenuation) at grey level 120. Default 0.
        tgc_db_per_cm: Time-gain compensation slope (dB per cm of depth) applied on top of
            ``tgc_curve_db``. Default None: compensate the nominal soft-tissue round-trip
            attenuation, ``2 * tgc_assumed_atten_db_cm_mhz * center_freq_mhz``.
        tgc_assumed_atten_db_cm_mhz: Attenuation the scanner's TGC preset assumes when
            ``tgc_db_per_cm`` is None (dB/cm/MHz). Default 0.75 (neck soft tissue and muscle).
        tgc_curve_db: The sonographer's TGC sliders: gains (dB) at equally spaced depths from the
            face to ``depth_mm``, linearly interpolated. Default eight zeros.
        noise_db: Electronic noise level (dB) relative to the mean echo of unit-echogenicity
            tissue at the face, before TGC (so it rises with depth as the TGC gain does). It is
            what remains in shadows and in lines without contact. Default -72 (about -24 dB
            at 4 cm depth with the default TGC).
        specular_gain: Amplitude of a specular echo per unit reflection coefficient, relative to
            the mean speckle amplitude of unit-echogenicity tissue. Default 150 (a wall/lumen
            interface, R ~ 0.04, then shows ~15 dB above the surrounding speckle at normal
            incidence).
        specular_exponent: Angle dependence ``cos(theta) ** specular_exponent`` of the specular
            echo, theta between the beam and the interface normal. Default 4.
        coupling_gap_mm: Largest gap (mm) between an element and the skin that the gel still
            bridges; beyond it a line receives no echo. Default 0.6.
        conform_mm_per_n: How far (mm per newton of force) the soft neck conforms to the flat
            face: elements up to ``coupling_gap_mm + conform_mm_per_n * force`` outside the
            skin still couple, so a pressed probe images over its whole footprint on the
            curved neck. Default 1.5 (a 40 mm face on a 56 mm radius neck, sagitta 3.5 mm,
            couples fully from ~2.5 N).
        max_conform_mm: Cap of the conformance (mm). Default 6.
        contact_force_ref_n: Force scale (N) of the coupling quality, ``1 - exp(-f / ref)``.
            Default 1.0.
        min_coupling: Coupling quality of a line that touches the skin with zero force.
            Default 0.15.
        indentation_decay_mm: Depth (mm) over which the tissue displacement caused by pressing
            the probe in decays (exponentially). Default 15.
    """

    name: str = "9L-carotid"
    center_freq_mhz: float = 8.0
    fractional_bandwidth: float = 0.5
    footprint_mm: float = 40.0
    depth_mm: float = 40.0
    slice_thickness_mm: float = 1.5
    n_elevation_planes: int = 3
    n_lines: int = 128
    axial_samples: int = 256
    label_axial_decimation: int = 2
    image_size: tuple[int, int] = (256, 256)
    lateral_fwhm_mm: float = 0.5
    focus_depth_mm: float = 20.0
    lateral_dof_mm: float | None = 12.0
    dynamic_range_db: float = 55.0
    gain_db: float = 0.0
    tgc_db_per_cm: float | None = None
    tgc_assumed_atten_db_cm_mhz: float = 0.75
    tgc_curve_db: tuple[float, ...] = field(default=(0.0,) * 8)
    noise_db: float = -72.0
    specular_gain: float = 150.0
    specular_exponent: float = 4.0
    coupling_gap_mm: float = 0.6
    conform_mm_per_n: float = 1.5
    max_conform_mm: float = 6.0
    contact_force_ref_n: float = 1.0
    min_coupling: float = 0.15
    indentation_decay_mm: float = 15.0

    def __post_init__(self) -> None:
        positive = {
            "center_freq_mhz": self.center_freq_mhz,
            "fractional_bandwidth": self.fractional_bandwidth,
            "footprint_mm": self.footprint_mm,
            "depth_mm": self.depth_mm,
            "slice_thickness_mm": self.slice_thickness_mm,
            "lateral_fwhm_mm": self.lateral_fwhm_mm,
            "lateral_dof_mm": 1.0 if self.lateral_dof_mm is None else self.lateral_dof_mm,
            "dynamic_range_db": self.dynamic_range_db,
            "coupling_gap_mm": self.coupling_gap_mm,
            "contact_force_ref_n": self.contact_force_ref_n,
            "conform_mm_per_n": self.conform_mm_per_n,
            "max_conform_mm": self.max_conform_mm,
            "indentation_decay_mm": self.indentation_decay_mm,
        }
        for key, value in positive.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"ProbeSpec.{key} must be a finite number > 0, got {value!r}")
        finite = {
            "gain_db": self.gain_db,
            "tgc_db_per_cm": 0.0 if self.tgc_db_per_cm is None else self.tgc_db_per_cm,
            "tgc_assumed_atten_db_cm_mhz": self.tgc_assumed_atten_db_cm_mhz,
            "noise_db": self.noise_db,
            "specular_gain": self.specular_gain,
            "specular_exponent": self.specular_exponent,
            "focus_depth_mm": self.focus_depth_mm,
        }
        for key, value in finite.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"ProbeSpec.{key} must be a finite number, got {value!r}")
        if self.specular_gain < 0 or self.specular_exponent < 0:
            raise ValueError("ProbeSpec.specular_gain and specular_exponent must be >= 0")
        if not 0.0 <= self.min_coupling <= 1.0:
            raise ValueError(f"ProbeSpec.min_coupling must be in [0, 1], got {self.min_coupling!r}")
        counts = {
            "n_elevation_planes": (self.n_elevation_planes, 1, 15),
            "n_lines": (self.n_lines, 8, 1024),
            "axial_samples": (self.axial_samples, 16, 4096),
        }
        for key, (value, lo, hi) in counts.items():
            if not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
                raise ValueError(f"ProbeSpec.{key} must be an integer in [{lo}, {hi}], got {value!r}")
        dec = self.label_axial_decimation
        if not isinstance(dec, (int, np.integer)) or dec < 1 or self.axial_samples % dec:
            raise ValueError(
                f"ProbeSpec.label_axial_decimation must be a positive divisor of axial_samples "
                f"({self.axial_samples}), got {dec!r}"
            )
        size = self.image_size
        if (
            not isinstance(size, tuple)
            or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and 8 <= v <= 4096 for v in size)
        ):
            raise ValueError(f"ProbeSpec.image_size must be a tuple (H, W) of ints in [8, 4096], got {size!r}")
        curve = self.tgc_curve_db
        if not isinstance(curve, tuple) or len(curve) < 1 or not all(math.isfinite(v) for v in curve):
            raise ValueError(f"ProbeSpec.tgc_curve_db must be a non-empty tuple of finite dB values, got {curve!r}")

    # ----------------------------------------------------------------- presets
    @classmethod
    def ge_9l(cls) -> "ProbeSpec":
        """GE 9L-like carotid preset (the default)."""
        return cls()

    @classmethod
    def fast(cls) -> "ProbeSpec":
        """Cheaper preset for large-batch simulation: 64 lines x 128 samples, 128x128 image."""
        return cls(name="9L-fast", n_lines=64, axial_samples=128, label_axial_decimation=1, image_size=(128, 128))

    @classmethod
    def high_res(cls) -> "ProbeSpec":
        """Finer sampling for figures: 256 lines, 5 planes, 512x512 image."""
        return cls(name="9L-highres", n_lines=256, n_elevation_planes=5, axial_samples=512,
                   label_axial_decimation=4, image_size=(512, 512))

    @classmethod
    def preset(cls, name: str) -> "ProbeSpec":
        """Look a preset up by name: ``'ge_9l'``, ``'fast'`` or ``'high_res'``."""
        presets = {"ge_9l": cls.ge_9l, "fast": cls.fast, "high_res": cls.high_res}
        if name not in presets:
            raise ValueError(f"unknown probe preset {name!r}; choose one of {sorted(presets)}")
        return presets[name]()

    def with_(self, **changes: object) -> "ProbeSpec":
        """Copy with some fields changed (validated like a new spec)."""
        return replace(self, **changes)

    # -------------------------------------------------------- derived geometry
    @property
    def footprint_m(self) -> float:
        """Array length in metres."""
        return self.footprint_mm * 1e-3

    @property
    def depth_m(self) -> float:
        """Display depth in metres."""
        return self.depth_mm * 1e-3

    @property
    def wavelength_m(self) -> float:
        """Wavelength at the centre frequency (m)."""
        return SPEED_OF_SOUND_M_S / (self.center_freq_mhz * 1e6)

    @property
    def axial_fwhm_m(self) -> float:
        """Axial PSF envelope FWHM (m): half the pulse length, c / (2 * bandwidth)."""
        return SPEED_OF_SOUND_M_S / (2.0 * self.fractional_bandwidth * self.center_freq_mhz * 1e6)

    def lateral_fwhm_at_m(self, z_m: np.ndarray) -> np.ndarray:
        """Lateral PSF FWHM (m) at depths ``z_m`` (m): narrowest at ``focus_depth_mm``."""
        z = np.asarray(z_m, dtype=float)
        w0 = self.lateral_fwhm_mm * 1e-3
        if self.lateral_dof_mm is None:
            return np.full_like(z, w0)
        return w0 * np.sqrt(1.0 + ((z - self.focus_depth_mm * 1e-3) / (self.lateral_dof_mm * 1e-3)) ** 2)

    def line_y_m(self) -> np.ndarray:
        """Probe-frame ``y`` of each beam line (m), line 0 at the ``-y`` edge of the footprint.

        Lines sit at the centres of ``n_lines`` equal cells, so column 0 of the image is at
        ``y = -footprint/2`` as ARCHITECTURE.md fixes.
        """
        pitch = self.footprint_m / self.n_lines
        return (np.arange(self.n_lines) + 0.5) * pitch - self.footprint_m / 2.0

    def sample_z_m(self) -> np.ndarray:
        """Probe-frame ``z`` (depth) of each axial sample (m), cell centres from the face."""
        dz = self.depth_m / self.axial_samples
        return (np.arange(self.axial_samples) + 0.5) * dz

    def elevation_x_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Elevational plane offsets (m) and their beam-profile weights (sum of squares 1).

        The planes span the slice thickness (full width); the weights are a Gaussian
        elevation profile whose FWHM equals ``slice_thickness_mm``, so the outer planes
        contribute less, as for a focused elevation lens.
        """
        n = self.n_elevation_planes
        thick = self.slice_thickness_mm * 1e-3
        if n == 1:
            return np.zeros(1), np.ones(1)
        x = np.linspace(-thick / 2.0, thick / 2.0, n) * (n - 1) / n
        sigma = thick / (2.0 * math.sqrt(2.0 * math.log(2.0)))
        w = np.exp(-0.5 * (x / sigma) ** 2)
        return x, w / np.sqrt(np.sum(w**2))

    def tgc_gain_db(self) -> np.ndarray:
        """Total receive gain (dB) at each axial sample: gain + TGC slope + TGC sliders."""
        z_cm = self.sample_z_m() * 100.0
        slope = self.tgc_db_per_cm
        if slope is None:
            slope = 2.0 * self.tgc_assumed_atten_db_cm_mhz * self.center_freq_mhz
        curve = np.asarray(self.tgc_curve_db, dtype=float)
        if curve.size == 1:
            sliders = np.full_like(z_cm, curve[0])
        else:
            knots = np.linspace(0.0, self.depth_mm / 10.0, curve.size)
            sliders = np.interp(z_cm, knots, curve)
        return self.gain_db + slope * z_cm + sliders
