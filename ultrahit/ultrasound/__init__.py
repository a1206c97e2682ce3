"""B-mode ultrasound simulation: probe description, tissue-fixed speckle, wall layers, the renderer
and a uniform phantom."""

from .phantom import UniformPhantom
from .probe import ProbeSpec
from .renderer import Frame, UltrasoundRenderer
from .speckle import ScattererTexture, SpeckleConfig
from .walls import WallLayers

__all__ = ["Frame", "ProbeSpec", "ScattererTexture", "SpeckleConfig", "UltrasoundRenderer", "UniformPhantom",
           "WallLayers"]
