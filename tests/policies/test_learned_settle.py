"""The settle search before the stage-2 stop (``settle_max_steps``): it climbs P(stop) over
single probe motions, always undoes a rejected trial, keeps to its budget, and the policy only
stops once it is done."""
import numpy as np
import pytest

from ultrahit.core.actions import get_action
from ultrahit.env.scan_env import pose_to_vec
from ultrahit.policies.learned.policy import UltraHiTPolicy
from ultrahit.policies.learned.settle import SETTLE_MOTIONS, Settle

# each settle motion as one step on one axis of (forward, right, roll, pitch, yaw)
_AXIS = {"forward": (0, 1), "back": (0, -1), "right": (1, 1), "left": (1, -1), "roll+": (2, 1), "roll-": (2, -1),
         "pitch+": (3, 1), "pitch-": (3, -1), "yaw+": (4, 1), "yaw-": (4, -1)}


def _move(pos: np.ndarray, motion: str) -> np.ndarray:
    axis, sign = _AXIS[motion]
    out = pos.copy()
    out[axis] += sign
    return out


def _climb(settle: Settle, prob, start: np.ndarray) -> tuple[np.ndarray, list[str]]:
    pos, seq = start.copy(), []
    settle.begin(prob(pos))
    while (m := settle.next_motion(prob(pos))) is not None:
        pos = _move(pos, m)
        seq.append(m)
        assert len(seq) < 200
    return pos, seq


def test_settle_climbs_to_the_best_neighbouring_view():
    target = np.array([0, 2, 0, 0, -1])
    prob = lambda pos: float(np.exp(-0.3 * np.sum((pos - target) ** 2)))  # noqa: E731
    pos, seq = _climb(Settle(max_steps=40), prob, np.zeros(5, int))
    assert np.array_equal(pos, target)
    assert seq.count("right") - seq.count("left") == 2 and seq.count("yaw-") - seq.count("yaw+") == 1


def test_settle_ends_where_it_began_when_no_motion_helps_and_keeps_its_budget():
    pos, seq = _climb(Settle(max_steps=3), lambda pos: 0.5, np.zeros(5, int))
    assert seq == ["yaw+", "yaw-", "yaw-", "yaw+"]  # the third motion's undo is taken past the budget
    assert np.array_equal(pos, np.zeros(5, int))
    pos, seq = _climb(Settle(max_steps=100), lambda pos: 0.5, np.zeros(5, int))
    assert len(seq) == 2 * len(SETTLE_MOTIONS) and np.array_equal(pos, np.zeros(5, int))  # every motion tried once


def test_settle_margin_ignores_small_rises():
    prob = lambda pos: 0.5 + 0.01 * pos[4]  # noqa: E731
    pos, _ = _climb(Settle(max_steps=40, margin=0.05), prob, np.zeros(5, int))
    assert np.array_equal(pos, np.zeros(5, int))
    pos, _ = _climb(Settle(max_steps=6, margin=0.0), prob, np.zeros(5, int))
    assert pos[4] == 6  # a kept motion is tried again at once
    with pytest.raises(ValueError, match="max_steps"):
        Settle(max_steps=0)


def test_the_policy_settles_before_its_stage2_stop(sim_run, monkeypatch):
    img = np.zeros((256, 256), np.uint8)
    ft = np.array([0, 0, -4.0, 0, 0, 0], np.float32)  # in the force band: no guard
    policy = UltraHiTPolicy(run=sim_run, settle_max_steps=10, gate_threshold=1.0, stop_consecutive_s2=1,
                            revisit_after_s=None)
    monkeypatch.setattr(policy, "stop_prob", lambda: 0.0)
    policy.act({"image": img, "force_torque": ft, "pose": pose_to_vec(np.eye(4)), "time": 0.0})
    policy.override_last("stop")  # stage 2
    # P(stop) by yaw position: the stop fires at 0, the best view is one yaw+ further
    pos = [0]
    monkeypatch.setattr(policy, "stop_prob", lambda: {0: 0.6, 1: 0.8, 2: 0.7}.get(pos[0], 0.1))
    seq = []
    for i in range(30):
        d = policy.act({"image": img, "force_torque": ft, "pose": pose_to_vec(np.eye(4)), "time": 1.0 + i})
        seq.append(d.action)
        if d.action == "stop":
            assert d.extras.get("settle") and "settle" in d.note
            break
        assert d.extras.get("settle")
        pos[0] += {"yaw+": 1, "yaw-": -1}.get(d.action, 0)
        assert get_action(d.action).name in _AXIS
    assert policy.finished and pos[0] == 1
    assert seq[:3] == ["yaw+", "yaw+", "yaw-"]  # kept, tried again (worse), undone


def test_settle_is_off_by_default_and_a_bad_value_is_a_clear_error(sim_run, monkeypatch):
    img = np.zeros((256, 256), np.uint8)
    ft = np.array([0, 0, -4.0, 0, 0, 0], np.float32)
    policy = UltraHiTPolicy(run=sim_run, gate_threshold=1.0, stop_consecutive_s2=1)
    assert policy.config.settle_max_steps is None
    assert "settle_max_steps" not in policy.config.decision_options()  # Table I folders made before it resume
    assert UltraHiTPolicy(run=sim_run, settle_max_steps=5).config.decision_options()["settle_max_steps"] == 5
    monkeypatch.setattr(policy, "stop_prob", lambda: 0.0)
    policy.act({"image": img, "force_torque": ft, "pose": pose_to_vec(np.eye(4)), "time": 0.0})
    policy.override_last("stop")
    monkeypatch.setattr(policy, "stop_prob", lambda: 0.9)
    d = policy.act({"image": img, "force_torque": ft, "pose": pose_to_vec(np.eye(4)), "time": 1.0})
    assert d.action == "stop" and "settle" not in d.extras
    for bad in (0, 101, 2.5, True):
        with pytest.raises(ValueError, match="settle_max_steps"):
            UltraHiTPolicy(run=sim_run, settle_max_steps=bad)
    with pytest.raises(ValueError, match="settle_margin"):
        UltraHiTPolicy(run=sim_run, settle_margin=1.5)
