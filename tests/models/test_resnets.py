"""The small ResNets are timm's modules: same parameter names, same features, without timm's import."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from torch import nn

from ultrahit.models.resnets import SmallResNet


def _timm_net(stem: str) -> nn.Module:
    """The timm module the ``cpu`` presets were first built from (the reference)."""
    from timm.models.resnet import BasicBlock, ResNet
    if stem == "imagenet":
        return ResNet(BasicBlock, [1, 1, 1, 1], channels=(16, 32, 64, 128), in_chans=1, num_classes=0, stem_width=32)
    net = ResNet(BasicBlock, [1, 1, 1, 1], channels=(16, 32, 64, 128), in_chans=1, num_classes=0)
    net.conv1 = nn.Conv2d(1, 16, kernel_size=3, stride=1, padding=1, bias=False)
    net.bn1 = nn.BatchNorm2d(16)
    net.maxpool = nn.Identity()
    net.layer1[0] = BasicBlock(16, 16)
    return net


@pytest.mark.parametrize("stem", ["imagenet", "cifar"])
def test_a_timm_checkpoint_loads_strictly_and_gives_the_same_features(stem):
    torch.manual_seed(0)
    ref = _timm_net(stem)
    for m in ref.modules():  # batch-norm statistics that are not the identity, so they count
        if isinstance(m, nn.BatchNorm2d):
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_()
            m.running_mean.normal_()
            m.running_var.uniform_(0.5, 2.0)
    ours = SmallResNet(stem)
    ours.load_state_dict(ref.state_dict(), strict=True)
    assert ours.state_dict().keys() == ref.state_dict().keys()
    x = torch.rand(4, 1, 48, 48)
    ref.eval(), ours.eval()
    with torch.no_grad():
        torch.testing.assert_close(ours(x), ref(x), rtol=0, atol=0)
    ref.train(), ours.train()
    torch.testing.assert_close(ours(x), ref(x), rtol=0, atol=0)  # batch statistics too


def test_initialisation_starts_every_block_as_the_identity():
    net = SmallResNet("cifar")
    for name in ("layer1", "layer2", "layer3", "layer4"):
        assert torch.count_nonzero(getattr(net, name)[0].bn2.weight) == 0
    assert net(torch.rand(2, 1, 48, 48)).shape == (2, 128)


def test_an_unknown_stem_names_the_allowed_ones():
    with pytest.raises(ValueError, match="imagenet, cifar"):
        SmallResNet("vit")


def test_the_small_encoders_do_not_import_timm():
    code = ("import sys\nfrom ultrahit.models.encoders import EncoderConfig, ImageEncoder\n"
            "for kind in ('resnet_small', 'resnet_cifar', 'estimated_state'):\n"
            "    ImageEncoder(EncoderConfig(kind, 48))\n"
            "print(sorted(m for m in ('timm', 'torchvision', 'triton') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
