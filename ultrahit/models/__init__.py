"""The learned models of the UltraHiT hierarchy (PyTorch; every model trained from scratch).

* :class:`CausalTransformerPolicy` (+ :class:`PolicyConfig`): Corrective Gate and Adaptive
  Corrector, one code path; ``seq_len = 1`` is the single-frame variant.
* :class:`StopModel` (+ :class:`StopConfig`): ResNet + linear, stage-conditioned.
* :class:`E2EModel` (+ :class:`E2EConfig`): the UltraBot-style single-frame baseline.
* :class:`MultiTaskEncoder` (+ :class:`MultiTaskConfig`): an encoder pre-trained on privileged
  targets (``ultrahit pretrain``), which a Stop Model can start from.
* :func:`save_pretrained` / :func:`load_pretrained`: LeRobot-style ``pretrained_model`` folders.
* :mod:`.families`: the table of model families (names, run folders, train functions, runtime
  kinds) and of the learned policies built on them.

Every model exposes ``encode(frames) -> features`` and ``forward_features(features, ...)`` so a
runtime policy encodes each new frame once and re-runs only the small heads.

The names are loaded on first use (PEP 562): the family table (:mod:`.families`) is read by the
CLI's parser and the policy registry, which must not import torch.
"""
from __future__ import annotations

from ..core.lazy import lazy_names

_HOME = {"E2E_STOP_CLASS": "e2e", "E2EConfig": "e2e", "E2EModel": "e2e",
         "ENCODER_KINDS": "encoders", "EncoderConfig": "encoders", "ImageEncoder": "encoders",
         "CheckpointError": "io", "load_pretrained": "io", "read_config": "io", "save_pretrained": "io",
         "MultiTaskConfig": "pretrain", "MultiTaskEncoder": "pretrain",
         "StopConfig": "stop", "StopModel": "stop",
         "NUM_ACTIONS": "transformer", "CausalTransformerPolicy": "transformer", "PolicyConfig": "transformer"}

__all__ = sorted(_HOME)
__getattr__, __dir__ = lazy_names(__name__, globals(), _HOME)
