"""Parametric anatomy of the right side of the neck and the population of simulated subjects."""
from .anatomy import Anatomy
from .cache import ANATOMY_CACHE, AnatomyCache, AnatomyCacheConfig
from .geometry import CarotidTree, NeckShape, Vessel
from .params import PARAM_SPECS, SubjectParams
from .sampling import sample_params, standard_params
from .subject import SPLITS, Population, Subject
from .tissues import ARTERY_LUMENS, LUMENS, TISSUE_PROPS, Tissue, TissueProps, label_palette
from .validity import Collision, check_anatomy, find_collisions
from .views import longitudinal_view, pose_from_axes, standard_views, transverse_view
from .volume import LabelGrid

__all__ = [
    "Anatomy", "ANATOMY_CACHE", "AnatomyCache", "AnatomyCacheConfig", "CarotidTree", "NeckShape", "Vessel",
    "PARAM_SPECS", "SubjectParams",
    "sample_params", "standard_params", "SPLITS", "Population", "Subject", "ARTERY_LUMENS",
    "LUMENS", "TISSUE_PROPS", "Tissue", "TissueProps", "label_palette", "longitudinal_view",
    "pose_from_axes", "standard_views", "transverse_view", "LabelGrid", "Collision", "check_anatomy",
    "find_collisions",
]
