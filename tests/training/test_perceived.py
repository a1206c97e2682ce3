"""Heads trained on a perception's estimates (``--set perceived_by=PERCEPTION``): the heads learn
on the state features that perception reads off each frame, the run records which perception
it was, and it composes with that perception only."""
import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from training_helpers import TINY_HEADS

from ultrahit.cli.main import main
from ultrahit.data.schema import EXPERT_STATE_FEATURES
from ultrahit.policies.expert_rule import mask_other_stage
from ultrahit.policies.learned.run import load_perception_model
from ultrahit.training.compose import compose_run
from ultrahit.training.data import FrameTable
from ultrahit.training.perceived import perceived_table, perception_folder
from ultrahit.training.presets import get_preset
from ultrahit.training.pretrain import get_pretrain_preset, pretrain

TINY = [*TINY_HEADS, "--set", "stage_features=true"]


def test_the_table_holds_the_perceptions_estimates_with_the_measured_features_kept(state_data, state_pretrain):
    exact = FrameTable.load(state_data, 48, inputs="expert_state", stage_masked=True)
    table, rec = perceived_table(exact, state_pretrain, torch.device("cpu"), stage_masked=True, log=lambda m: None)
    assert table.frames.shape == exact.frames.shape and not np.allclose(table.frames, exact.frames)
    # each frame's row is what the runtime's perception builds from that frame's image
    est = load_perception_model(perception_folder(state_pretrain), torch.device("cpu"), torch.float32)
    images = FrameTable.load(state_data, est.img_size)
    want = mask_other_stage(est.batch_features(images.tensor(np.arange(4)), exact.frames[:4]), exact.stage[:4])
    np.testing.assert_allclose(table.frames[:4], want, atol=1e-5)
    for n in ("force", "stage_steps"):  # measured from the robot, never estimated
        i = EXPERT_STATE_FEATURES.index(n)
        np.testing.assert_array_equal(table.frames[:, i], exact.frames[:, i])
    assert rec["perceived_by"].endswith("pretrained_model") and len(rec["perceived_by_fingerprint"]) == 16
    assert (table.label_action is None) == (exact.label_action is None) and np.array_equal(table.gate, exact.gate)


def test_a_perceived_run_records_its_perception_and_composes_with_it_only(state_data, state_pretrain, state_run,
                                                                          tmp_path):
    out = tmp_path / "perceived"
    for model in ("stop", "gate", "corrector"):
        assert main(["train", "--data", str(state_data), "--preset", "state", "--out", str(out), "--model", model,
                     *TINY, "--set", f"perceived_by={state_pretrain}"]) == 0
    meta = json.loads((out / "run.json").read_text())
    assert meta["preset"]["perceived_by"] == str(state_pretrain)
    assert meta["perceived_by_fingerprint"] and meta["perceived_by"].endswith("pretrained_model")
    assert main(["compose", "--heads", str(out), "--perception", str(state_pretrain),
                 "--out", str(tmp_path / "c")]) == 0
    assert json.loads((tmp_path / "c" / "run.json").read_text())["perceived_by_fingerprint"] == \
        meta["perceived_by_fingerprint"]
    # another perception would feed the heads errors they never learned: refused, saying why
    other = tmp_path / "other"
    pretrain([state_data], replace(get_pretrain_preset("tiny"), seed=1), other, log=lambda s: None)
    with pytest.raises(ValueError, match="trained on the estimates of the perception"):
        compose_run(out, other, tmp_path / "c2")


def test_perceived_by_needs_heads_on_the_state_and_a_perception_folder(tmp_path):
    with pytest.raises(ValueError, match="perceived_by feeds heads"):
        get_preset("tiny", {"perceived_by": "x"})
    with pytest.raises(ValueError, match="perceived_by must be"):
        get_preset("state", {"perceived_by": ""})
    with pytest.raises(ValueError, match="no config.json"):
        perception_folder(tmp_path)


def test_the_estimates_are_kept_for_the_next_familys_call_and_made_again_when_anything_differs(
        state_data, state_pretrain, tmp_path):
    exact = FrameTable.load(state_data, 48, inputs="expert_state", stage_masked=True)
    cache, said = tmp_path / "run" / "perceived_state.npz", []
    first, _ = perceived_table(exact, state_pretrain, torch.device("cpu"), True, log=said.append, cache=cache)
    again, _ = perceived_table(exact, state_pretrain, torch.device("cpu"), True, log=said.append, cache=cache)
    assert cache.is_file() and "read from" in said[-1] and np.array_equal(first.frames, again.frames)
    unmasked = FrameTable.load(state_data, 48, inputs="expert_state")
    other, _ = perceived_table(unmasked, state_pretrain, torch.device("cpu"), False, log=said.append, cache=cache)
    assert "estimated from their images" in said[-1] and not np.array_equal(other.frames, first.frames)
