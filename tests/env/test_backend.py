"""The RobotBackend interface and its simulated implementation (no servers)."""
from __future__ import annotations

import numpy as np
import pytest

from ultrahit.anatomy import Subject
from ultrahit.env.backend import EpisodeSpec, RobotBackend, SimBackend


@pytest.fixture(scope="module")
def backend():
    b = SimBackend()
    b.connect()
    spec = EpisodeSpec(Subject.standard(), "good", None, 0)
    b.adopt(spec, b.prepare(spec))
    return b


def _run(b, ticks):
    out = None
    for _ in range(ticks):
        r = b.update(1)
        out = r or out
    return out


def test_is_a_robot_backend(backend):
    assert isinstance(backend, RobotBackend)
    assert backend.is_connected and backend.control_period_s == pytest.approx(0.001)
    obs = backend.get_observation()
    assert obs["pose"].shape == (7,) and obs["force_torque"].shape == (6,) and obs["q"].shape == (7,)
    assert obs["stage"] == 1


def test_send_action_runs_one_decision_over_updates(backend):
    t0 = backend.world_poses()["target"][:3, 3].copy()
    assert backend.send_action("forward") is None and backend.executing
    with pytest.raises(RuntimeError, match="still executing"):
        backend.send_action("back")
    res = _run(backend, 700)
    assert res is not None and res.action == "forward" and not backend.executing
    assert res.obs["image"].shape == (256, 256)
    t1 = backend.world_poses()["target"][:3, 3]
    assert 0.0005 < np.linalg.norm(t1 - t0) < 0.003
    with pytest.raises(ValueError, match="unknown action"):
        backend.send_action("sideways")


def test_hold_freezes_motion(backend):
    backend.send_action("forward")
    _run(backend, 50)
    backend.hold()
    frozen = backend.world_poses()["target"].copy()
    _run(backend, 300)
    np.testing.assert_allclose(backend.world_poses()["target"], frozen)
    _run(backend, 400)  # let the decision period finish


def test_estop_hold_softens_and_abort_ends(backend):
    backend.send_action("forward")
    _run(backend, 100)
    backend.hold(stiffness_scale=0.3)
    backend.abort("emergency stop")
    assert backend.stiffness_scale() == pytest.approx(0.3)
    assert not backend.executing and backend.episode_done
    with pytest.raises(RuntimeError, match="over"):
        backend.send_action("forward")
    backend.restore_stiffness()
    summary = backend.episode_summary()  # the paper metrics exist for an aborted episode too
    # two decisions completed; the third was cut by the stop
    assert summary is not None and summary["steps"] == 2 and summary["final_ica"] is False
    with pytest.raises(ValueError):
        backend.hold(stiffness_scale=float("nan"))


def test_prepare_touches_no_live_state(backend):
    before = backend.world_poses()["probe"].copy()
    env, obs, _ = backend.prepare(EpisodeSpec(Subject.standard("F"), "poor", None, 2))
    assert env is not backend.env and obs["stage"] == 1
    np.testing.assert_allclose(backend.world_poses()["probe"], before)
    with pytest.raises(ValueError):
        backend.prepare(EpisodeSpec(Subject.standard(), "sideways", None, 0))
