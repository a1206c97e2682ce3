"""DAgger on a composed run (``closed_loop.dagger.perception``): the rollouts are the image
policy's, the aggregate keeps the expert's state (the perception's targets), every round folder
is itself a composed run, and a perception round fine-tunes the previous round's perception."""
import json

import numpy as np
import pytest
from safetensors.numpy import load_file

from ultrahit.closed_loop.dagger.loop import DaggerConfig, get_dagger_preset, run_dagger
from ultrahit.data import DatasetReader
from ultrahit.data.schema import EXPERT_STATE_KEY
from ultrahit.policies import make_policy
from ultrahit.policies.learned.run import hierarchy_policy_for
from ultrahit.policies.learned.state import UltraHiTStatePolicy

WEIGHTS = "perception/pretrained_model/model.safetensors"


def _never_privileged(monkeypatch):
    """Any use of the privileged policy fails the test (tiny DAgger runs its scans in-process)."""
    def refuse(self, *a, **k):
        raise AssertionError("a composed run must never be run by ultrahit-state")
    monkeypatch.setattr(UltraHiTStatePolicy, "reset", refuse)
    monkeypatch.setattr(UltraHiTStatePolicy, "act", refuse)


def test_dagger_on_a_composed_run_rolls_out_the_image_policy_and_fine_tunes_its_perception(
        composed_run, tmp_path, monkeypatch):
    _never_privileged(monkeypatch)
    out = tmp_path / "dagger"
    cfg = get_dagger_preset("tiny", perception_epochs=1)
    state = run_dagger(composed_run, out, cfg, progress=False, log=lambda m: None)
    r1 = state["rounds"]["1"]
    assert r1["rollouts"]["policy"] == "ultrahit" and r1["rollouts"]["frames"] > 0
    assert r1["perception"]["perception"] == "fine-tuned" and r1["perception"]["epochs"] == 1
    # the aggregate records the perception's targets with every rollout frame
    reader = DatasetReader(out / "data")
    assert EXPERT_STATE_KEY in reader.schema.features
    ep = next(e for e in reader.all_episode_rows if e["operator"] == "policy-rollout")
    assert np.isfinite(reader.episode_frames(int(ep["episode_index"]))[EXPERT_STATE_KEY]).any()
    # the round folder is a composed run of the image policy, with a perception of its own
    rd = out / "round-01"
    meta = json.loads((rd / "run.json").read_text())
    assert meta["composed"]["perception"].endswith("round-01/perception-train/pretrained_model")
    assert meta["composed"]["heads"] == json.loads((composed_run / "run.json").read_text())["composed"]["heads"]
    assert hierarchy_policy_for(rd) == "ultrahit"
    assert make_policy("ultrahit", run=rd).models.perception is not None
    before, after = load_file(str(composed_run / WEIGHTS)), load_file(str(rd / WEIGHTS))
    assert before.keys() == after.keys() and any(not np.array_equal(before[k], after[k]) for k in before)
    assert "**Perception**" in (rd / "README.md").read_text()
    # resumed, nothing is redone; with other perception settings it is refused
    again = run_dagger(composed_run, out, cfg, progress=False, log=lambda m: None)
    assert again["rounds"]["1"]["closed_loop"] == r1["closed_loop"]
    with pytest.raises(ValueError, match="perception_epochs"):
        run_dagger(composed_run, out, get_dagger_preset("tiny", perception_epochs=2), progress=False,
                   log=lambda m: None)


def test_perception_rounds_need_a_composed_run_and_their_settings_are_checked(state_run, tmp_path):
    with pytest.raises(ValueError, match="composed run"):
        run_dagger(state_run, tmp_path / "d", get_dagger_preset("tiny", perception_epochs=1), progress=False,
                   log=lambda m: None)
    with pytest.raises(ValueError, match="perception_epochs must be an integer of at least 0"):
        DaggerConfig(perception_epochs=-1)
    with pytest.raises(ValueError, match="perception_lr"):
        DaggerConfig(perception_lr=2.0)
    with pytest.raises(ValueError, match="perception_data"):
        DaggerConfig(perception_data=("data/views",))


def test_without_perception_rounds_the_round_carries_the_perception_over_unchanged(composed_run, tmp_path):
    from ultrahit.closed_loop.dagger.perception import composed_entry, perception_round
    rd = tmp_path / "round-01"
    rec = perception_round(composed_run, rd, tmp_path / "unused", get_dagger_preset("tiny"), log=lambda m: None)
    assert rec["perception"] == "carried over"
    assert (rd / WEIGHTS).read_bytes() == (composed_run / WEIGHTS).read_bytes()
    base = json.loads((composed_run / "run.json").read_text())["composed"]
    comp = composed_entry(composed_run, rd, rec)["composed"]
    assert comp["perception"] == base["perception"] and comp["perception_fingerprint"] == base["perception_fingerprint"]
    assert composed_entry(composed_run, rd, None) == {}


def test_perception_rounds_weigh_the_aggregate_against_the_view_datasets(composed_run):
    from ultrahit.closed_loop.dagger.perception import perception_recipe
    cfg = DaggerConfig(perception_epochs=1, perception_data=("data/views",), perception_shares=(1, 1),
                       perception_epoch_frames=200_000)
    recipe = perception_recipe(composed_run, cfg)
    assert recipe.dataset_shares == (1.0, 1.0) and recipe.epoch_frames == 200_000 and recipe.train_subjects is None
    with pytest.raises(ValueError, match="one share for the aggregate and one for each perception_data"):
        DaggerConfig(perception_epochs=1, perception_data=("data/views",), perception_shares=(1.0,))
    with pytest.raises(ValueError, match="perception_shares is read only by perception rounds"):
        DaggerConfig(perception_shares=(1.0,))
    with pytest.raises(ValueError, match="perception_epoch_frames must be a positive integer"):
        DaggerConfig(perception_epochs=1, perception_epoch_frames=0)


def test_a_perception_only_round_fine_tunes_the_perception_and_carries_every_head_over(composed_run, tmp_path):
    out = tmp_path / "dagger"
    # (no val subjects: the rounds are checked afterwards, by scripts/val_closed_loop.py)
    cfg = get_dagger_preset("tiny", perception_epochs=1, stages=(), refit_stop=False, val_subjects=0)
    state = run_dagger(composed_run, out, cfg, progress=False, log=lambda m: None)
    r1 = state["rounds"]["1"]
    assert r1["perception"]["perception"] == "fine-tuned"
    assert "not checked" in (out / "learning_curve.md").read_text() and (out / "learning_curve.png").is_file()
    assert "no gate or corrector fine-tuned" in (out / "round-01" / "README.md").read_text()
    rd = out / "round-01"
    heads = sorted(p.parent.parent.name for p in composed_run.glob("*/pretrained_model/model.safetensors")
                   if p.parent.parent.name != "perception")
    assert heads and any(h.startswith("gate_") for h in heads) and "stop" in heads
    for h in heads:  # the heads stay the ones trained on the exact state, weight for weight
        assert (rd / h / "pretrained_model/model.safetensors").read_bytes() == \
            (composed_run / h / "pretrained_model/model.safetensors").read_bytes(), h
        assert h == "stop" or r1["models"].get(h, "carried over") == "carried over", h
    assert (rd / WEIGHTS).read_bytes() != (composed_run / WEIGHTS).read_bytes()
    assert make_policy("ultrahit", run=rd).models.perception is not None


def test_a_round_that_would_change_nothing_is_refused():
    with pytest.raises(ValueError, match="would change nothing"):
        DaggerConfig(stages=(), refit_stop=False)
    with pytest.raises(ValueError, match="subset of"):
        DaggerConfig(stages=(3,))
    assert DaggerConfig(stages=(), refit_stop=False, perception_epochs=1).stages == ()


def test_heads_trained_on_estimates_go_on_learning_on_each_rounds_own_perception(
        state_data, state_pretrain, tmp_path, monkeypatch):
    from training_helpers import TINY_HEADS

    from ultrahit.cli.main import main
    from ultrahit.models.io import weights_fingerprint
    from ultrahit.training.compose import compose_run

    heads = tmp_path / "perceived"
    for model in ("stop", "gate", "corrector"):
        assert main(["train", "--data", str(state_data), "--preset", "state", "--out", str(heads), "--model", model,
                     *TINY_HEADS, "--set", "stage_features=true", "--set", f"perceived_by={state_pretrain}"]) == 0
    with pytest.raises(ValueError, match="run only beside it"):  # the heads alone cannot scan
        run_dagger(heads, tmp_path / "d0", get_dagger_preset("tiny"), progress=False, log=lambda m: None)
    base = compose_run(heads, state_pretrain, tmp_path / "composed")
    _never_privileged(monkeypatch)
    said: list[str] = []
    run_dagger(base, tmp_path / "d", get_dagger_preset("tiny", perception_epochs=1), progress=False, log=said.append)
    rd = tmp_path / "d" / "round-01"
    meta = json.loads((rd / "run.json").read_text())
    own = weights_fingerprint(rd / "perception" / "pretrained_model")
    # the round's heads learned on the round's fine-tuned perception, and say so
    assert own != json.loads((base / "run.json").read_text())["perceived_by_fingerprint"]
    assert meta["perceived_by_fingerprint"] == own
    assert meta["preset"]["perceived_by"] == meta["perceived_by"]
    assert meta["perceived_by"].endswith("round-01/perception/pretrained_model")
    assert (rd / "perceived_state.npz").is_file()
    assert any("estimated from their images" in m for m in said)
    gate = "gate_s1_T5/pretrained_model/model.safetensors"
    assert (rd / gate).read_bytes() != (base / gate).read_bytes()
    # the round's heads compose with the round's perception, not with the one they started on
    compose_run(rd, rd / "perception", tmp_path / "again")
    with pytest.raises(ValueError, match="trained on the estimates of the perception"):
        compose_run(rd, state_pretrain, tmp_path / "stale")
