"""Image encoders: the CIFAR-stem ResNet keeps a usable map at small input sizes."""
import pytest
import torch

from ultrahit.models import EncoderConfig, ImageEncoder, StopConfig, StopModel

torch.set_num_threads(1)  # 1 thread: far faster on the shared, oversubscribed cores


@pytest.mark.parametrize("size, side", [(48, 6), (64, 8)])
def test_resnet_cifar_downsamples_8x_where_resnet_small_leaves_2x2(size, side):
    torch.manual_seed(0)
    x = torch.rand(2, 1, size, size)
    cifar, small = ImageEncoder(EncoderConfig("resnet_cifar", size)), ImageEncoder(EncoderConfig("resnet_small", size))
    assert cifar.net.forward_features(x).shape == (2, 128, side, side)
    assert small.net.forward_features(x).shape[-1] == 2
    assert cifar(x).shape == (2, cifar.out_dim) == (2, 128)
    # about resnet_small's size: the cost is in the resolution, not in parameters
    n = sum(p.numel() for p in cifar.parameters())
    assert 0.25e6 < n < 0.35e6


def test_resnet_cifar_serves_the_stop_model():
    torch.manual_seed(0)
    m = StopModel(StopConfig(EncoderConfig("resnet_cifar", 48))).eval()
    assert m(torch.rand(3, 1, 48, 48), torch.tensor([1, 2, 1])).shape == (3, 2)
