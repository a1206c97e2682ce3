"""The one frame preparation of training and the runtime policies: NumPy, and the same bits as
PyTorch's area resize that training used before (so a deployed policy sees its training pixels)."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ultrahit.models.frames import resize_levels


def _torch_levels(frames: np.ndarray, size: int) -> np.ndarray:
    x = torch.from_numpy(frames).float()[:, None]
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="area")
    return x.round().clamp(0, 255).numpy()


@pytest.mark.parametrize("shape", [(256, 256), (256, 192), (200, 300), (48, 48)])
@pytest.mark.parametrize("size", [32, 48, 64])
def test_resize_levels_equals_torch_area_resize_bit_for_bit(shape, size):
    rng = np.random.default_rng(size)
    frames = rng.integers(0, 256, (60, *shape), dtype=np.uint8)
    frames[:30] = rng.integers(0, 2, (30, *shape), dtype=np.uint8) * 255  # many x.5 averages: ties
    got = resize_levels(frames, size)
    assert got.dtype == np.float32 and got.shape == (60, 1, size, size)
    np.testing.assert_array_equal(got, _torch_levels(frames, size))


def test_resize_levels_refuses_frames_that_are_not_a_stack_of_grey_levels():
    with pytest.raises(ValueError, match=r"frames \[N, H, W\]"):
        resize_levels(np.zeros((4, 4), np.uint8), 2)
    with pytest.raises(ValueError, match="expects uint8 grey levels.*float64"):
        resize_levels(np.zeros((1, 4, 4)), 2)
