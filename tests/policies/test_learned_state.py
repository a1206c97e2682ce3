"""The privileged decision-ceiling policy ``ultrahit-state``: a run of ``--preset state`` trains
the hierarchy on the expert's state features, the policy drives a real scan from the simulator's
state (and refuses to act without it), and neither kind of policy runs the other kind's run."""
import numpy as np
import pytest

from ultrahit.anatomy import Subject
from ultrahit.cli.main import main
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.policies import make_policy
from ultrahit.policies.learned.policy import UltraHiTPolicy
from ultrahit.policies.learned.run import RunFolderError
from ultrahit.policies.learned.state import UltraHiTStatePolicy
from ultrahit.rollout.scan import run_scan
from ultrahit.training import FrameTable

TINY = ["--set", "stop.epochs=1", "--set", "heads.epochs=1"]


def test_a_state_table_holds_the_expert_state_features_and_decodes_no_image(state_data):
    t = FrameTable.load(state_data, 48, inputs="expert_state")
    assert t.frames.dtype == np.float32 and t.frames.ndim == 2
    assert t.tensor(np.arange(3)).shape == (3, t.frames.shape[1])
    with pytest.raises(ValueError, match="inputs must be one of"):
        FrameTable.load(state_data, 48, inputs="depth")


def test_stage_features_zero_the_other_stages_columns_and_need_a_state_preset(state_data):
    from ultrahit.data.schema import EXPERT_STATE_FEATURES
    from ultrahit.policies.expert_rule import OTHER_STAGE_FEATURES
    from ultrahit.training import get_preset
    full = FrameTable.load(state_data, 48, inputs="expert_state")
    t = FrameTable.load(state_data, 48, inputs="expert_state", stage_masked=True)
    for s in (1, 2):
        cols = [EXPERT_STATE_FEATURES.index(n) for n in OTHER_STAGE_FEATURES[s]]
        own = [j for j in range(len(EXPERT_STATE_FEATURES)) if j not in cols]
        assert not t.frames[t.stage == s][:, cols].any()
        assert np.array_equal(t.frames[t.stage == s][:, own], full.frames[full.stage == s][:, own])
    with pytest.raises(ValueError, match="stage_masked applies"):
        FrameTable.load(state_data, 48, stage_masked=True)
    assert get_preset("state", {"stage_features": True}).stage_features
    with pytest.raises(ValueError, match="stage_features masks the expert's state"):
        get_preset("cpu", {"stage_features": True})


def test_a_dataset_without_the_expert_state_is_refused_with_what_to_do(sim_data, tmp_path, capsys):
    assert main(["train", "--data", str(sim_data), "--preset", "state", "--out", str(tmp_path / "r"),
                 "--model", "stop", *TINY]) == 2
    assert "label.expert_state" in capsys.readouterr().err


def test_the_state_policy_scans_the_standard_subject_from_the_simulators_state(state_run):
    env = ScanEnv(EnvConfig(max_scan_time_s=15.0))
    pol = make_policy("ultrahit-state", run=str(state_run))
    assert pol.privileged
    res = run_scan(env, pol, Subject.standard(), seed=3)
    assert res.steps > 0 and res.policy == "ultrahit-state"
    assert pol.history.encoded_frames == {k: 0 for k in pol.history.encoded_frames}  # nothing was encoded


def test_state_noise_changes_the_features_it_decides_on_and_repeats_with_its_seed(state_run):
    env = ScanEnv(EnvConfig(max_scan_time_s=8.0))
    subject = Subject.standard()
    runs = []
    for noise in (None, {"s1_lateral_mm": 5.0}, {"s1_lateral_mm": 5.0}):
        pol = UltraHiTStatePolicy(run=str(state_run), state_noise=noise, evaluate_all=True)
        seen: list = []
        run_scan(env, pol, subject, seed=1, on_step=lambda o, i, d, seen=seen: seen.append(d.extras["gate_prob"]))
        runs.append(seen)
    assert runs[1] == runs[2]
    assert runs[0] != runs[1]
    with pytest.raises(ValueError, match="unknown state variables"):
        UltraHiTStatePolicy(run=str(state_run), state_noise={"lateral": 1.0})


def test_the_state_policy_needs_the_anatomy_and_the_info(state_run):
    pol = UltraHiTStatePolicy(run=str(state_run))
    with pytest.raises(ValueError, match="context\\['anatomy'\\]"):
        pol.reset({"seed": 0})
    pol.reset({"anatomy": Subject.standard().anatomy()})
    with pytest.raises(ValueError, match="needs the simulator's info"):
        pol.act({"image": np.zeros((256, 256), np.uint8)}, None)
    pol.reset()  # idle between scans (the console's pool): it holds no subject's anatomy
    assert pol.reader is None
    with pytest.raises(ValueError, match="call reset\\(context\\) with the anatomy"):
        pol.act({"image": np.zeros((256, 256), np.uint8)}, {})


def test_neither_policy_runs_the_other_kind_of_run(state_run, sim_run):
    with pytest.raises(RunFolderError, match="only the privileged ultrahit-state"):
        UltraHiTPolicy(run=str(state_run))
    with pytest.raises(RunFolderError, match="trained on images"):
        UltraHiTStatePolicy(run=str(sim_run))


def test_a_state_runs_card_says_it_reads_the_simulators_state(state_run):
    card = (state_run / "README.md").read_text()
    assert "Privileged decision ceiling" in card and "never scan a patient" in card
    assert "tiny test preset" not in card and "features cached once per frame" not in card


def test_a_stage_masked_state_run_decides_on_its_own_stages_features(state_run, tmp_path):
    import json
    import shutil

    from ultrahit.data.schema import EXPERT_STATE_FEATURES
    from ultrahit.policies.expert_rule import OTHER_STAGE_FEATURES
    run = tmp_path / "masked"
    shutil.copytree(state_run, run)
    meta = json.loads((run / "run.json").read_text())
    meta["preset"]["stage_features"] = True
    (run / "run.json").write_text(json.dumps(meta))
    pol = UltraHiTStatePolicy(run=str(run))
    key = next(iter(pol.models.encoder_sizes))
    rows: list = []
    run_scan(ScanEnv(EnvConfig(max_scan_time_s=6.0)), pol, Subject.standard(), seed=1,
             on_step=lambda o, i, d: rows.append((pol.stage, pol.history.features(key, newest_only=True)[0])))
    assert rows
    for stage, f in rows:
        assert not f[[EXPERT_STATE_FEATURES.index(n) for n in OTHER_STAGE_FEATURES[stage]]].any()


def test_training_with_stage_features_records_them_and_a_resume_keeps_them(state_data, tmp_path, capsys):
    import json
    out = tmp_path / "masked"
    args = ["train", "--data", str(state_data), "--preset", "state", "--out", str(out), "--model", "stop",
            "--set", "stop.epochs=1", "--set", "stage_features=true"]
    assert main(args) == 0
    assert json.loads((out / "run.json").read_text())["preset"]["stage_features"] is True
    assert main(["train", "--data", str(state_data), "--preset", "state", "--out", str(out), "--model", "stop",
                 "--set", "stop.epochs=1", "--resume"]) == 2  # the recorded preset differs from the one given
    assert "stage_features" in capsys.readouterr().err
