"""B-mode ultrasound simulation: probe description, tissue-fixed speckle and the renderer."""

from .probe import ProbeSpec
from .renderer import Frame, UltrasoundRenderer
from .speckle import ScattererTexture, SpeckleConfig

__all__ = ["Frame", "ProbeSpec", "ScattererTexture", "SpeckleConfig", "UltrasoundRenderer"]
