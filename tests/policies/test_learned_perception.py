"""A composed run (state heads + perception): the image policy decides on the state features it
estimates from the frame, with the force from the F/T sensor and the stage and step count from
its own decisions, and it scans without ever reading the simulator's state."""
import numpy as np
import pytest
import torch

from ultrahit.anatomy import Subject
from ultrahit.data.schema import EXPERT_STATE_FEATURES
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.models import load_pretrained
from ultrahit.models.encoders import BINARY_ESTIMATES
from ultrahit.policies import make_policy
from ultrahit.policies.learned.perception import StatePerception
from ultrahit.policies.learned.policy import UltraHiTPolicy
from ultrahit.policies.learned.run import RunFolderError, load_perception
from ultrahit.rollout.scan import run_scan

IDX = {f: i for i, f in enumerate(EXPERT_STATE_FEATURES)}


def _frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (256, 256), dtype=np.uint8)


def load_perception_of(pretrain_dir):
    """The torch-backed perception of a pre-training folder, as a run folder holds it."""
    run = pretrain_dir.parent / "as_run"
    if not (run / "perception").exists():
        run.mkdir(exist_ok=True)
        (run / "perception").symlink_to(pretrain_dir)
    return load_perception(run, torch.device("cpu"), torch.float32)


def test_a_perception_is_any_function_from_frames_to_estimates():
    """The estimator is a plain function (torch module or ONNX Runtime session alike)."""
    names = [f"state:{f}" for f in EXPERT_STATE_FEATURES if f not in ("force", "stage_steps", "s2_focus_known")]
    p = StatePerception(lambda x: np.tile(np.arange(len(names), dtype=np.float32), (len(x), 1)), names, 16,
                        BINARY_ESTIMATES)
    f = p.features(_frame(1), force_n=None, stage=1, stage_steps=3)
    assert f[IDX["s1_lateral"]] == names.index("state:s1_lateral")
    with pytest.raises(ValueError, match="lacks state:s1_lateral"):
        StatePerception(lambda x: x, [n for n in names if n != "state:s1_lateral"], 16, BINARY_ESTIMATES)


def test_features_are_the_estimates_with_force_stage_and_steps_measured(state_pretrain):
    model = load_pretrained(state_pretrain / "pretrained_model")
    p = load_perception_of(state_pretrain)
    img = _frame(0)
    raw = p.estimates(img)
    names = list(model.config.target_names)
    f1 = p.features(img, force_n=4.25, stage=1, stage_steps=30)
    for feat in ("s1_lateral", "s2_dx", "s2_yaw"):
        assert f1[IDX[feat]] == pytest.approx(raw[names.index(f"state:{feat}")], abs=1e-5)
    for feat in ("s1_reached", "s2_stop_ready"):  # 0/1 targets: probabilities
        assert f"state:{feat}" in BINARY_ESTIMATES
        assert f1[IDX[feat]] == pytest.approx(1 / (1 + np.exp(-raw[names.index(f"state:{feat}")])), abs=1e-5)
    assert f1[IDX["force"]] == pytest.approx(0.0)  # the force band's middle (2.0 .. 6.5 N)
    assert f1[IDX["stage_steps"]] == pytest.approx(30 / 150) and f1[IDX["s2_focus_known"]] == 0.0
    f2 = p.features(img, force_n=6.5, stage=2, stage_steps=1)
    assert f2[IDX["force"]] == pytest.approx(1.0) and f2[IDX["s2_focus_known"]] == 1.0
    assert p.features(img, None, 1, 1)[IDX["force"]] == 0.0  # no sensor: the band's middle


def test_the_image_policy_scans_a_composed_run_without_the_simulators_state(composed_run):
    pol = make_policy("ultrahit", run=str(composed_run))
    assert not pol.privileged and pol.models.perception is not None
    env = ScanEnv(EnvConfig(max_scan_time_s=8.0))
    seen: list = []
    res = run_scan(env, pol, Subject.standard(), seed=2,
                   on_step=lambda o, i, d: seen.append((d.extras["stage"], pol._stage_steps)))
    assert res.steps > 0 and res.policy == "ultrahit"
    assert [s for _, s in seen[:3]] == [1, 2, 3]  # its own step count, one per decision
    # The same frames and forces give the same decisions: nothing else (no info) is read.
    pol.reset()
    d1 = [pol.act({"image": _frame(s), "force_torque": [0, 0, -4.0, 0, 0, 0]}, None).action for s in range(4)]
    pol.reset()
    d2 = [pol.act({"image": _frame(s), "force_torque": [0, 0, -4.0, 0, 0, 0]}, {"anatomy": "ignored"}).action
          for s in range(4)]
    assert d1 == d2


def test_a_perception_folder_beside_image_heads_is_refused(sim_run, state_pretrain, tmp_path):
    import shutil
    run = tmp_path / "mixed"
    shutil.copytree(sim_run, run)
    shutil.copytree(state_pretrain / "pretrained_model", run / "perception" / "pretrained_model")
    with pytest.raises(RunFolderError, match="perception feeds only heads trained on the expert's state"):
        UltraHiTPolicy(run=str(run))


def test_heads_trained_on_stage_masked_features_are_fed_them_masked(composed_run, tmp_path):
    """A run trained with ``stage_features`` never sees the other stage's estimates, which its
    perception was not trained to give on this stage's frames."""
    import json
    import shutil

    from ultrahit.policies.expert_rule import OTHER_STAGE_FEATURES
    run = tmp_path / "masked"
    shutil.copytree(composed_run, run)
    meta = json.loads((run / "run.json").read_text())
    meta["preset"]["stage_features"] = True
    (run / "run.json").write_text(json.dumps(meta))
    obs = {"image": _frame(3), "force_torque": [0, 0, -4.0, 0, 0, 0]}
    seen = {}
    for name, folder in (("plain", composed_run), ("masked", run)):
        pol = make_policy("ultrahit", run=str(folder))
        pol.act(obs, None)
        key = next(iter(pol.models.encoder_sizes))
        seen[name] = pol.history.features(key, newest_only=True)[0]
    other = [IDX[n] for n in OTHER_STAGE_FEATURES[1]]
    own = [j for j in range(len(EXPERT_STATE_FEATURES)) if j not in other]
    assert not seen["masked"][other].any() and seen["plain"][other].any()
    assert np.allclose(seen["masked"][own], seen["plain"][own])
    meta["preset"]["stage_features"] = "yes"
    (run / "run.json").write_text(json.dumps(meta))
    with pytest.raises(RunFolderError, match="stage_features must be true or false"):
        make_policy("ultrahit", run=str(run))


def _first_features(pol, seed: int = 2) -> np.ndarray:
    """The features ``pol`` decided on at the first decision of a short scan of the standard subject."""
    key = next(iter(pol.models.encoder_sizes))
    rows: list = []
    run_scan(ScanEnv(EnvConfig(max_scan_time_s=3.0)), pol, Subject.standard(), seed=seed,
             on_step=lambda o, i, d: rows.append(pol.history.features(key, newest_only=True)[0].copy()))
    return rows[0]


def test_the_state_policy_with_every_feature_perceived_decides_as_the_image_policy(composed_run):
    """The attribution diagnostic's baseline: every estimate from the image is the image policy."""
    from ultrahit.policies.learned.state import UltraHiTStatePolicy
    seen = {}
    for name, pol in (("image", make_policy("ultrahit", run=str(composed_run), evaluate_all=True)),
                      ("perceived", UltraHiTStatePolicy(run=str(composed_run), perceived=["all"], evaluate_all=True))):
        rows: list = []
        run_scan(ScanEnv(EnvConfig(max_scan_time_s=8.0)), pol, Subject.standard(), seed=2,
                 on_step=lambda o, i, d, rows=rows: rows.append((d.action, d.extras["gate_prob"])))
        seen[name] = rows
    assert seen["image"] and seen["perceived"] == seen["image"]


def test_perceived_features_come_from_the_image_and_the_rest_from_the_simulator(composed_run):
    from ultrahit.policies.expert_rule import OTHER_STAGE_FEATURES
    from ultrahit.policies.learned.state import UltraHiTStatePolicy
    exact = _first_features(UltraHiTStatePolicy(run=str(composed_run)))
    image = _first_features(make_policy("ultrahit", run=str(composed_run)))
    own = _first_features(UltraHiTStatePolicy(run=str(composed_run), perceived=["own-stage"]))
    other = [IDX[n] for n in OTHER_STAGE_FEATURES[1]]  # the first decision is in stage 1
    mine = [IDX[n] for n in OTHER_STAGE_FEATURES[2]]
    assert np.allclose(own[mine], image[mine]) and np.allclose(own[other], exact[other])
    assert not np.allclose(image[mine], exact[mine])  # the diagnostic swaps something
    # "all but one": that one stays exact.
    but = _first_features(UltraHiTStatePolicy(run=str(composed_run), perceived=["all", "-s1_lateral"]))
    assert but[IDX["s1_lateral"]] == pytest.approx(exact[IDX["s1_lateral"]])
    assert but[IDX["s1_roll"]] == pytest.approx(image[IDX["s1_roll"]])


def test_perceived_refuses_unknown_or_measured_features_and_runs_without_a_perception(composed_run, state_run):
    from ultrahit.policies.learned.state import UltraHiTStatePolicy, perceived_masks
    with pytest.raises(ValueError, match="unknown feature or group 'lateral'.*allowed: all, stage1"):
        perceived_masks(["lateral"])
    with pytest.raises(ValueError, match="force is measured by the robot"):
        perceived_masks(["all", "-force"])
    with pytest.raises(ValueError, match="a list of features or groups, not a string"):
        UltraHiTStatePolicy(run=str(composed_run), perceived="all")
    with pytest.raises(RunFolderError, match="perceived needs a run whose heads read a perception"):
        UltraHiTStatePolicy(run=str(state_run), perceived=["all"])
    m = perceived_masks(["stage2"])
    assert m[1][IDX["s2_dx"]] and m[2][IDX["s2_dx"]] and not m[1][IDX["s1_lateral"]]
