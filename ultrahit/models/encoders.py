"""Image encoders shared by every model family: one grayscale frame -> one feature vector.

All encoders are built from scratch (``pretrained=False``): nothing is downloaded at run time.

* ``deit_tiny``: timm ``deit_tiny_patch16_224`` (the paper's encoder, 192-d CLS feature),
  one input channel, ``img_size`` from the config.
* ``resnet18``: torchvision ResNet-18 (512-d pooled feature), first convolution on one channel.
* ``resnet10t``: timm's ResNet-10-T (512-d), the cheapest ImageNet-style ResNet in timm.
* ``resnet_small``: a ResNet with one basic block per stage and widths 16/32/64/128 (128-d,
  0.32 M parameters; timm's module, written out in :mod:`.resnets`): the ``cpu`` preset's
  choice. On the shared 2-core machine a ResNet-10-T trains at about 13 frames/s at 96 px, this
  one at about 100 frames/s at 64 px, and the ``cpu`` data (a few thousand frames) cannot feed
  a bigger net anyway.
* ``resnet_cifar``: ``resnet_small``'s stages and widths (128-d) behind a CIFAR-style stem, one
  3x3 stride-1 convolution to 16 channels and no max-pool, so the network downsamples 8x, not
  32x: a 48 px frame ends in a 6x6 map (64 px: 8x8) where the ImageNet stem leaves 2x2, too
  coarse to place a vessel a few millimetres off the centre line. It costs more per frame
  (the first stage runs at full resolution); ``bench/bench_encoders.py`` measures by how much.
* ``estimated_state``: a ``resnet_cifar`` pre-trained by ``ultrahit pretrain``, read through the
  multi-task head it was pre-trained with: per frame, its estimates of the privileged targets
  (:data:`ESTIMATE_NAMES`: the expert's state features, the view scores, the success test and
  the stage; 0/1 targets as probabilities). The heads that read it see a small, supervised,
  named bottleneck in place of 128 free features, the same quantities the decision-ceiling
  heads are fed exactly. It is an image encoder like the others (the image is all it reads),
  and is only ever initialised from a pre-training (``stop.init_encoder``).
* ``expert_state``: not an image encoder. Its input is the privileged expert's state features
  (``EXPERT_STATE_FEATURES``, read off the simulator) and it passes them through unchanged. The
  decision-ceiling runs (``--preset state``) train the hierarchy's heads on it to measure how
  well they decide when perception is perfect; only the privileged ``ultrahit-state`` policy
  runs them, never a policy that could scan a patient.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..data.schema import EXPERT_STATE_FEATURES
from .resnets import SmallResNet

STATE_KIND = "expert_state"  #: the privileged pass-through "encoder" of the decision-ceiling runs
ESTIMATE_KIND = "estimated_state"  #: a pre-trained encoder read through its privileged-target head
#: The privileged targets a pre-trained encoder's head estimates, one column each: the expert's
#: state features less ``s2_focus_known`` (the stage in disguise), the two view scores, the
#: success test of each stage and the stage.
STATE_TARGET_NAMES = tuple(f for f in EXPERT_STATE_FEATURES if f != "s2_focus_known")
ESTIMATE_NAMES = (*(f"state:{n}" for n in STATE_TARGET_NAMES), "view_score:stage1", "view_score:stage2",
                  "success:stage1", "success:stage2", "stage:2")
#: The 0/1 targets among them (trained as logits; an ``estimated_state`` encoder gives probabilities).
BINARY_ESTIMATES = ("state:s1_reached", "state:s2_reached", "state:s2_stop_ready", "success:stage1",
                    "success:stage2", "stage:2")
ENCODER_KINDS = ("deit_tiny", "resnet18", "resnet10t", "resnet_small", "resnet_cifar", ESTIMATE_KIND, STATE_KIND)
FEATURE_DIMS = {"deit_tiny": 192, "resnet18": 512, "resnet10t": 512, "resnet_small": 128, "resnet_cifar": 128,
                ESTIMATE_KIND: len(ESTIMATE_NAMES), STATE_KIND: len(EXPERT_STATE_FEATURES)}
#: Kinds ``ultrahit pretrain`` cannot train: the transformer, and the two whose output is fixed
#: to the targets themselves.
NON_TRAINABLE_KINDS = ("deit_tiny", ESTIMATE_KIND, STATE_KIND)


@dataclass(frozen=True)
class EncoderConfig:
    """Which image encoder, at which input size.

    Attributes:
        kind: one of :data:`ENCODER_KINDS`.
        img_size: square input side in pixels (frames are resized to it before encoding).
    """

    kind: str = "deit_tiny"
    img_size: int = 224

    def __post_init__(self) -> None:
        if self.kind not in ENCODER_KINDS:
            raise ValueError(f"unknown encoder {self.kind!r}; allowed: {', '.join(ENCODER_KINDS)}")
        if self.kind == "deit_tiny" and self.img_size % 16:
            raise ValueError(f"deit_tiny needs img_size divisible by 16 (patch 16), got {self.img_size}")
        if not 32 <= self.img_size <= 512:
            raise ValueError(f"img_size must be in [32, 512], got {self.img_size}")

    @property
    def out_dim(self) -> int:
        """Width of the feature vector the encoder returns."""
        return FEATURE_DIMS[self.kind]


class ImageEncoder(nn.Module):
    """``[N, 1, S, S]`` float frames in [0, 1] -> ``[N, out_dim]`` features."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.out_dim = config.out_dim
        if config.kind == STATE_KIND:
            self.net = nn.Identity()
        elif config.kind == "deit_tiny":
            import timm
            self.net = timm.create_model("deit_tiny_patch16_224", pretrained=False, in_chans=1,
                                         img_size=config.img_size, num_classes=0)
        elif config.kind == "resnet_small":
            self.net = SmallResNet("imagenet")
        elif config.kind == "resnet_cifar":
            self.net = SmallResNet("cifar")
        elif config.kind == ESTIMATE_KIND:
            self.net = SmallResNet("cifar")
            self.head = nn.Linear(FEATURE_DIMS["resnet_cifar"], len(ESTIMATE_NAMES))
            binary = torch.tensor([n in BINARY_ESTIMATES for n in ESTIMATE_NAMES])
            self.register_buffer("binary", binary, persistent=False)
        elif config.kind == "resnet10t":
            import timm
            self.net = timm.create_model("resnet10t", pretrained=False, in_chans=1, num_classes=0)
        else:
            import torchvision
            net = torchvision.models.resnet18(weights=None)
            net.conv1 = nn.Conv2d(1, 64, kernel_size=7, stride=2, padding=3, bias=False)
            net.fc = nn.Identity()
            self.net = net

    @property
    def privileged(self) -> bool:
        """True for the ``expert_state`` pass-through, whose input is the simulator's state."""
        return self.config.kind == STATE_KIND

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if self.privileged:
            if frames.dim() != 2 or frames.shape[1] != self.out_dim:
                raise ValueError(f"the expert_state encoder takes state features [N, {self.out_dim}], "
                                 f"got {list(frames.shape)}")
            return frames
        s = self.config.img_size
        if frames.dim() != 4 or frames.shape[1] != 1 or frames.shape[-2:] != (s, s):
            raise ValueError(f"encoder expects frames [N, 1, {s}, {s}], got {list(frames.shape)}")
        # Centre the [0, 1] intensities: from-scratch nets train faster on zero-mean inputs.
        f = self.net((frames - 0.5) / 0.25)
        if self.config.kind != ESTIMATE_KIND:
            return f
        y = self.head(f)
        return torch.where(self.binary, torch.sigmoid(y), y)

