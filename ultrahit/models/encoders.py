"""Image encoders shared by every model family: one grayscale frame -> one feature vector.

All encoders are built from scratch (``pretrained=False``): nothing is downloaded at run time.

* ``deit_tiny``: timm ``deit_tiny_patch16_224`` (the paper's encoder, 192-d CLS feature),
  one input channel, ``img_size`` from the config.
* ``resnet18``: torchvision ResNet-18 (512-d pooled feature), first convolution on one channel.
* ``resnet10t``: timm's ResNet-10-T (512-d), the cheapest ImageNet-style ResNet in timm.
* ``resnet_small``: a timm ResNet with one BasicBlock per stage and widths 16/32/64/128
  (128-d, 0.32 M parameters): the ``cpu`` preset's choice. On the shared 2-core machine a
  ResNet-10-T trains at about 13 frames/s at 96 px, this one at about 100 frames/s at 64 px,
  and the ``cpu`` data (a few thousand frames) cannot feed a bigger net anyway.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

ENCODER_KINDS = ("deit_tiny", "resnet18", "resnet10t", "resnet_small")
FEATURE_DIMS = {"deit_tiny": 192, "resnet18": 512, "resnet10t": 512, "resnet_small": 128}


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
        if config.kind == "deit_tiny":
            import timm
            self.net = timm.create_model("deit_tiny_patch16_224", pretrained=False, in_chans=1,
                                         img_size=config.img_size, num_classes=0)
        elif config.kind == "resnet_small":
            from timm.models.resnet import BasicBlock, ResNet
            self.net = ResNet(BasicBlock, [1, 1, 1, 1], channels=(16, 32, 64, 128), in_chans=1,
                              num_classes=0, stem_width=32)
        elif config.kind == "resnet10t":
            import timm
            self.net = timm.create_model("resnet10t", pretrained=False, in_chans=1, num_classes=0)
        else:
            import torchvision
            net = torchvision.models.resnet18(weights=None)
            net.conv1 = nn.Conv2d(1, 64, kernel_size=7, stride=2, padding=3, bias=False)
            net.fc = nn.Identity()
            self.net = net

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        s = self.config.img_size
        if frames.dim() != 4 or frames.shape[1] != 1 or frames.shape[-2:] != (s, s):
            raise ValueError(f"encoder expects frames [N, 1, {s}, {s}], got {list(frames.shape)}")
        # Centre the [0, 1] intensities: from-scratch nets train faster on zero-mean inputs.
        return self.net((frames - 0.5) / 0.25)
