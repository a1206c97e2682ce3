"""Fixtures shared by several test modules."""
import pytest

from ultrahit.anatomy import Subject, standard_views


@pytest.fixture(scope="session")
def anat():
    """The standard subject's anatomy (voxelised once per test run)."""
    return Subject.standard().anatomy()


@pytest.fixture(scope="session")
def views(anat):
    """Named standard probe poses of the standard subject."""
    return standard_views(anat)


@pytest.fixture(scope="session")
def learn_data(tmp_path_factory):
    """A small synthetic expert dataset for the learning-stack tests (tests/training_helpers.py)."""
    from training_helpers import synthetic_dataset
    return synthetic_dataset(tmp_path_factory.mktemp("train") / "ds", size=32, frames_per_stage=8)


@pytest.fixture(scope="session")
def tiny_run(learn_data, tmp_path_factory):
    """One `ultrahit train --preset tiny` run, shared by the training and offline-evaluation tests."""
    from ultrahit.cli.main import main
    out = tmp_path_factory.mktemp("runs") / "tiny"
    assert main(["train", "--data", str(learn_data), "--preset", "tiny", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def sim_data(tmp_path_factory):
    """A synthetic dataset at the simulator's 256 px (tests/training_helpers.py)."""
    from training_helpers import sim_size_dataset
    return sim_size_dataset(tmp_path_factory.mktemp("learned") / "ds")


@pytest.fixture(scope="session")
def state_data(tmp_path_factory):
    """The 256 px synthetic dataset with the expert's state (``label.expert_state``) per frame."""
    from training_helpers import sim_size_dataset
    return sim_size_dataset(tmp_path_factory.mktemp("state") / "ds", expert_state=True)


@pytest.fixture(scope="session")
def state_run(state_data, tmp_path_factory):
    """A tiny `ultrahit train --preset state` run (the decision ceiling's models on the expert's
    state features), trained family by family as a user would."""
    from ultrahit.cli.main import main
    out = tmp_path_factory.mktemp("runs") / "state"
    from training_helpers import TINY_HEADS as tiny
    for model in ("stop", "gate", "corrector"):
        assert main(["train", "--data", str(state_data), "--preset", "state", "--out", str(out),
                     "--model", model, *tiny]) == 0
    return out


@pytest.fixture(scope="session")
def sim_run(sim_data, tmp_path_factory):
    """`ultrahit train --preset tiny` on 256 px frames, so the run can drive the simulated probe
    (the learned-policy and DAgger tests share it)."""
    from ultrahit.cli.main import main
    out = tmp_path_factory.mktemp("runs") / "tiny256"
    assert main(["train", "--data", str(sim_data), "--preset", "tiny", "--out", str(out), "--epochs-scale", "0.5"]) == 0
    return out


@pytest.fixture(scope="session")
def state_pretrain(state_data, tmp_path_factory):
    """A tiny `ultrahit pretrain` (resnet_cifar + head estimating the privileged targets)."""
    from ultrahit.training.pretrain import get_pretrain_preset, pretrain
    out = tmp_path_factory.mktemp("pretrain") / "enc"
    pretrain([state_data], get_pretrain_preset("tiny"), out, log=lambda s: None)
    return out


@pytest.fixture(scope="session")
def composed_run(state_run, state_pretrain, tmp_path_factory):
    """`ultrahit compose`: the state run's heads fed the tiny pre-training's estimates."""
    from ultrahit.cli.main import main
    out = tmp_path_factory.mktemp("runs") / "composed"
    assert main(["compose", "--heads", str(state_run), "--perception", str(state_pretrain), "--out", str(out)]) == 0
    return out
