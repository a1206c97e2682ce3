"""The learned models of the UltraHiT hierarchy (PyTorch; every model trained from scratch).

* :class:`CausalTransformerPolicy` (+ :class:`PolicyConfig`): Corrective Gate and Adaptive
  Corrector, one code path; ``seq_len = 1`` is the single-frame variant.
* :class:`StopModel` (+ :class:`StopConfig`): ResNet + linear, stage-conditioned.
* :class:`E2EModel` (+ :class:`E2EConfig`): the UltraBot-style single-frame baseline.
* :func:`save_pretrained` / :func:`load_pretrained`: LeRobot-style ``pretrained_model`` folders.

Every model exposes ``encode(frames) -> features`` and ``forward_features(features, ...)`` so a
runtime policy encodes each new frame once and re-runs only the small heads.
"""
from .e2e import E2E_STOP_CLASS, E2EConfig, E2EModel
from .encoders import ENCODER_KINDS, EncoderConfig, ImageEncoder
from .io import CheckpointError, load_pretrained, read_config, save_pretrained
from .stop import StopConfig, StopModel
from .transformer import NUM_ACTIONS, CausalTransformerPolicy, PolicyConfig

__all__ = [
    "E2E_STOP_CLASS", "ENCODER_KINDS", "NUM_ACTIONS", "CausalTransformerPolicy", "CheckpointError",
    "E2EConfig", "E2EModel", "EncoderConfig", "ImageEncoder", "PolicyConfig", "StopConfig", "StopModel",
    "load_pretrained", "read_config", "save_pretrained",
]
