"""The return to the best view (``revisit_after_s``): the pose arithmetic, the way back in the
real simulated robot, and the policy's stage-2 behaviour around its deadline."""
import numpy as np
import pytest

from ultrahit.anatomy import Population
from ultrahit.closed_loop.stop_replay import _NoStage2Stop
from ultrahit.core.actions import get_action
from ultrahit.env import EnvConfig, ScanEnv
from ultrahit.env.scan_env import pose_to_vec
from ultrahit.policies.learned.policy import UltraHiTPolicy
from ultrahit.policies.learned.revisit import ARRIVED_STEPS, Revisit, steps_to, vec_to_pose


@pytest.fixture(scope="module")
def run(sim_run):
    return sim_run


def _pose(rng):
    q = rng.normal(size=4)
    T = vec_to_pose(np.r_[rng.normal(size=3) * 0.1, q])
    return T


def test_pose_vectors_round_trip_and_one_motion_is_one_step_on_its_own_axis():
    rng = np.random.default_rng(0)
    T = _pose(rng)
    assert np.allclose(vec_to_pose(pose_to_vec(T)), T, atol=1e-9)
    for name, axis, sign in (("forward", 0, 1), ("left", 1, -1), ("roll+", 2, 1), ("pitch-", 3, -1), ("yaw+", 4, 1)):
        err = steps_to(T, T @ get_action(name).delta())
        want = np.zeros(5)
        want[axis] = sign
        assert np.allclose(err, want, atol=1e-9), name


def test_revisit_steers_the_simulated_probe_back_to_the_best_pose_it_saw():
    env = ScanEnv(EnvConfig(render=False))
    obs, _ = env.reset(Population().subject("S0004"), seed=0)
    best = obs["pose"].copy()
    rv = Revisit(after_s=10.0)
    rv.note(0.9, best)
    motions = ["forward"] * 4 + ["right"] * 3 + ["yaw+"] * 5 + ["pitch-"] * 2 + ["roll+"] * 2
    for i, a in enumerate(motions):
        obs, _ = env.step(a)
        rv.note(0.1 + 0.01 * i, obs["pose"])  # worse views: the best stays the first
    assert not rv.due(5.0) and rv.due(10.0) and rv.due(None)  # once due, it stays due
    back = []
    while (m := rv.next_motion(obs["pose"])) is not None:
        obs, _ = env.step(m)
        back.append(m)
    assert len(back) == len(motions)  # each motion undone once: no dithering
    assert np.abs(steps_to(vec_to_pose(obs["pose"]), vec_to_pose(best))).max() < ARRIVED_STEPS


def test_the_policy_returns_to_its_best_stage2_view_after_the_deadline_and_stops_there(run, monkeypatch):
    img = np.zeros((256, 256), np.uint8)
    ft = np.array([0, 0, -4.0, 0, 0, 0], np.float32)  # in the force band: no guard
    T0 = vec_to_pose(np.array([0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0]))
    policy = UltraHiTPolicy(run=run, revisit_after_s=3.5, gate_threshold=1.0, stop_consecutive_s2=1)
    monkeypatch.setattr(policy, "stop_prob", lambda: 0.0)
    policy.act({"image": img, "force_torque": ft, "pose": pose_to_vec(T0), "time": 100.0})
    policy.override_last("stop")  # stage 2 begins at scan time 0 (the clock counts from the first frame)
    T, probs, seq = T0, [0.1, 0.25, 0.05, 0.02], []
    for i, p in enumerate(probs):  # routine +Yaw; the best view is the second
        monkeypatch.setattr(policy, "stop_prob", lambda p=p: p)
        d = policy.act({"image": img, "force_torque": ft, "pose": pose_to_vec(T), "time": 100.0 + i})
        seq.append(d.action)
        T = T @ get_action(d.action).delta()
    assert seq == ["yaw+"] * 4
    notes = []
    for i in range(6):  # past the deadline (scan time 4 s): back 3 yaw steps to the best view, then stop
        d = policy.act({"image": img, "force_torque": ft, "pose": pose_to_vec(T), "time": 104.0 + i})
        notes.append((d.action, d.extras.get("revisit")))
        if d.action == "stop":
            break
        T = T @ get_action(d.action).delta()
    assert notes == [("yaw-", True)] * 3 + [("stop", True)]
    assert policy.finished


def test_revisit_off_and_in_stop_traces_never_leaves_the_policys_own_decisions(run, monkeypatch):
    assert _NoStage2Stop(run=run, device="cpu").config.revisit_after_s is None  # a trace runs to the timeout
    img = np.zeros((256, 256), np.uint8)
    ft = np.array([0, 0, -4.0, 0, 0, 0], np.float32)
    policy = UltraHiTPolicy(run=run, revisit_after_s=None, gate_threshold=1.0)
    monkeypatch.setattr(policy, "stop_prob", lambda: 0.0)
    policy.act({"image": img, "force_torque": ft, "pose": pose_to_vec(np.eye(4)), "time": 0.0})
    policy.override_last("stop")
    for t in (200.0, 400.0):
        d = policy.act({"image": img, "force_torque": ft, "pose": pose_to_vec(np.eye(4)), "time": t})
        assert d.action == "yaw+" and "revisit" not in d.extras
    with pytest.raises(ValueError, match="revisit_after_s"):
        UltraHiTPolicy(run=run, revisit_after_s=0.0)
