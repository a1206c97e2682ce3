"""The feature encoder of Table I's cosine-similarity column: a run's Stop Model encoder, the
perception of a composed run (whose heads read no image), and a clear error for a run whose
Stop Model reads the simulator's state."""
import numpy as np
import pytest

from ultrahit.evaluation.features import load_run_encoder


def test_a_composed_runs_frames_are_encoded_by_its_perception(composed_run):
    enc = load_run_encoder(composed_run)
    assert enc.name.startswith("perception:")
    f = enc.encode(np.random.default_rng(0).integers(0, 255, (3, 256, 256), dtype=np.uint8))
    assert f.shape == (3, 128) and np.isfinite(f).all()


def test_a_state_run_is_no_image_encoder(state_run):
    with pytest.raises(ValueError, match="reads the simulator's state"):
        load_run_encoder(state_run)
