"""Tissue labels and their acoustic properties.

Values follow published soft-tissue acoustics (fat Z 1.38 MRayl, alpha ~0.6 dB/cm/MHz; muscle Z 1.70,
alpha 1.3-3.3; blood Z ~1.61, nearly anechoic lumen; vessel walls bright). Echogenicity is the
mean backscatter amplitude relative to generic soft tissue (1.0); it sets speckle brightness,
while impedance jumps produce the specular (coherent) echoes at interfaces.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class Tissue(IntEnum):
    """Label ids, stable across releases (stored in datasets and label maps)."""

    OUTSIDE = 0  # gel / air outside the skin
    SKIN = 1
    FAT = 2
    MUSCLE = 3  # sternocleidomastoid and strap muscles
    SOFT = 4  # connective tissue, carotid sheath surroundings
    THYROID = 5
    BONE = 6  # vertebral bodies and transverse processes
    AIR = 7  # trachea
    WALL = 8  # any vessel wall (intima-media + adventitia)
    CCA = 9  # lumen of the common carotid artery and the bulb
    ICA = 10
    ECA = 11
    IJV = 12  # internal jugular vein lumen


#: Lumens of the carotid tree (arteries); the IJV is a vein and is kept apart on purpose.
ARTERY_LUMENS = (Tissue.CCA, Tissue.ICA, Tissue.ECA)
LUMENS = (Tissue.CCA, Tissue.ICA, Tissue.ECA, Tissue.IJV)


@dataclass(frozen=True)
class TissueProps:
    """Acoustic and display properties of one tissue label."""

    name: str
    echogenicity: float  # mean scatter amplitude relative to soft tissue
    impedance_mrayl: float
    attenuation_db_cm_mhz: float
    color: tuple[int, int, int]  # RGB for label overlays


TISSUE_PROPS: dict[Tissue, TissueProps] = {
    # Outside the skin nothing couples acoustically: zero echo; attenuation is irrelevant
    # because uncoupled beam lines are blanked by the renderer.
    Tissue.OUTSIDE: TissueProps("outside", 0.0, 0.0004, 0.0, (0, 0, 0)),
    Tissue.SKIN: TissueProps("skin", 1.5, 1.60, 1.5, (255, 205, 160)),
    Tissue.FAT: TissueProps("fat", 0.45, 1.38, 0.6, (250, 240, 120)),
    Tissue.MUSCLE: TissueProps("muscle", 0.75, 1.70, 1.3, (200, 70, 70)),
    Tissue.SOFT: TissueProps("soft tissue", 1.0, 1.63, 0.8, (150, 110, 90)),
    # Thyroid: homogeneous and clearly brighter than the strap muscles and the SCM, as on a
    # clinical scan: 2.4 is +7.6 dB over soft tissue and +10 dB over muscle in mean scatter
    # amplitude (a few dB less leaves the lobe hard to tell from muscle);
    # scripts/measure_thyroid_echo.py measures it.
    Tissue.THYROID: TissueProps("thyroid", 2.4, 1.65, 0.9, (120, 190, 120)),
    Tissue.BONE: TissueProps("bone", 2.5, 7.80, 15.0, (235, 235, 235)),
    Tissue.AIR: TissueProps("air", 0.1, 0.0004, 40.0, (60, 60, 200)),
    Tissue.WALL: TissueProps("vessel wall", 2.2, 1.75, 1.0, (255, 255, 255)),
    Tissue.CCA: TissueProps("CCA lumen", 0.02, 1.61, 0.18, (230, 30, 30)),
    Tissue.ICA: TissueProps("ICA lumen", 0.02, 1.61, 0.18, (255, 140, 0)),
    Tissue.ECA: TissueProps("ECA lumen", 0.02, 1.61, 0.18, (200, 0, 200)),
    Tissue.IJV: TissueProps("IJV lumen", 0.015, 1.61, 0.18, (40, 90, 255)),
}


def label_palette() -> "list[tuple[int, int, int]]":
    """RGB colour for each label id in order (index = label value)."""
    return [TISSUE_PROPS[t].color for t in Tissue]
