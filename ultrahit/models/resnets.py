"""The two small ResNets of the ``cpu`` presets, in plain PyTorch.

``resnet_small`` (an ImageNet stem: 7x7 stride-2 convolution to 64 channels and a max-pool) and
``resnet_cifar`` (a CIFAR stem: 3x3 stride-1 convolution to 16 channels, no max-pool), each with
one basic block per stage at widths 16/32/64/128 and a global average pool (128-d feature).

They are timm's ``ResNet(BasicBlock, [1, 1, 1, 1], channels=(16, 32, 64, 128), in_chans=1,
num_classes=0)`` module for module, with the same parameter names, so every checkpoint trained
on timm's loads unchanged and computes the same features (a test compares the two). They are
written out here because importing ``timm.models`` imports every timm architecture, torchvision
and ``torch._dynamo`` with triton: about 190 MB of resident memory in each process that only
needs these eight convolutions, which the console's 1.5 GiB budget cannot spare. The larger
encoders (``deit_tiny``, ``resnet10t``) still come from timm.
"""
from __future__ import annotations

import torch
from torch import nn

WIDTHS = (16, 32, 64, 128)  #: channels of the four stages


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (a 1x1 projection where the shape changes)."""

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, kernel_size=3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.act1 = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.act2 = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, kernel_size=1, stride=stride, bias=False),
                                            nn.BatchNorm2d(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        x = self.act1(self.bn1(self.conv1(x)))
        x = self.bn2(self.conv2(x))
        return self.act2(x + shortcut)


class SmallResNet(nn.Module):
    """``[N, 1, S, S]`` -> ``[N, 128]``: a stem, four one-block stages, global average pooling.

    Args:
        stem: ``"imagenet"`` (7x7 stride 2 to 64 channels, then a 3x3 stride-2 max-pool: the
            frame is downsampled 32x) or ``"cifar"`` (3x3 stride 1 to 16 channels, no pool: 8x).
    """

    def __init__(self, stem: str = "imagenet") -> None:
        super().__init__()
        if stem == "imagenet":
            stem_width = 64
            self.conv1 = nn.Conv2d(1, stem_width, kernel_size=7, stride=2, padding=3, bias=False)
            self.maxpool: nn.Module = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        elif stem == "cifar":
            stem_width = WIDTHS[0]
            self.conv1 = nn.Conv2d(1, stem_width, kernel_size=3, stride=1, padding=1, bias=False)
            self.maxpool = nn.Identity()
        else:
            raise ValueError(f"unknown stem {stem!r}; allowed: imagenet, cifar")
        self.bn1 = nn.BatchNorm2d(stem_width)
        self.act1 = nn.ReLU(inplace=True)
        inplanes = stem_width
        for i, planes in enumerate(WIDTHS):
            self.add_module(f"layer{i + 1}", nn.Sequential(BasicBlock(inplanes, planes, 1 if i == 0 else 2)))
            inplanes = planes
        self.num_features = inplanes
        self._init_weights()

    def _init_weights(self) -> None:
        # timm's ResNet initialisation: He-normal convolutions (fan-out), and each block's last
        # batch norm starting at zero so that every block begins as the identity.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """The last stage's feature map ``[N, 128, S / 32, S / 32]`` (cifar stem: ``S / 8``)."""
        x = self.maxpool(self.act1(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_features(x).mean(dim=(2, 3))
