"""The force limit is a limit on the patient, and the impedance target cannot wind up.

The total force (face + housing, normal + friction) on the patient stays within f_bar + 1 N on
every path that moves the probe: actions, direct equilibrium steps, resets, the console's
teleoperation backend and patient motion. It is sampled every 10 ms, the sim's force trace rate.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from robot_helpers import NECK, along_beam, angle_deg, rot, skin_pose

from ultrahit.anatomy import Subject
from ultrahit.env import EnvConfig, MotionEvent, MotionSchedule, ScanEnv
from ultrahit.env.backend import EpisodeSpec, SimBackend
from ultrahit.robot import SimRobot
from ultrahit.robot.sim import bound_rotation, rotation_vector

F_BAR = 10.0
LIMIT = F_BAR + 1.0  # N: the bound on the total force on the patient


class PeakForce:
    """Wraps ``robot.step`` to record the peak total force every 10 control ticks."""

    def __init__(self, robot: SimRobot) -> None:
        self.robot, self.peak = robot, 0.0
        self._step = robot.step
        robot.step = self._sampled  # instance attribute: reset() and ScanEnv call this too

    def _sampled(self, n_ticks: int = 1) -> None:
        left = int(n_ticks)
        while left > 0:
            c = min(10, left)
            self._step(c)
            left -= c
            self.peak = max(self.peak, self.robot.total_force())


@pytest.fixture(scope="module")
def scan_env() -> ScanEnv:
    return ScanEnv(EnvConfig(render=False))


# ---- orientation wind-up ----------------------------------------------------------------
def test_bound_rotation_turns_back_along_the_shortest_arc() -> None:
    R_ref = rot((0.2, 0.3, 0.9), 40.0)
    R = R_ref @ rot((1.0, -1.0, 0.5), 130.0)
    B, removed = bound_rotation(R_ref, R, math.radians(5.0))
    assert math.degrees(np.linalg.norm(rotation_vector(R_ref.T @ B))) == pytest.approx(5.0, abs=1e-9)
    assert math.degrees(removed) == pytest.approx(125.0, abs=1e-9)
    axis = rotation_vector(R_ref.T @ B)
    np.testing.assert_allclose(axis / np.linalg.norm(axis), np.array([1.0, -1.0, 0.5]) / 1.5, atol=1e-9)
    same, none = bound_rotation(R_ref, R_ref @ rot((0, 0, 1), 3.0), math.radians(5.0))
    assert none == 0.0 and np.allclose(same, R_ref @ rot((0, 0, 1), 3.0))


def test_blocked_rotation_does_not_wind_the_target_up() -> None:
    # Yawing past joint 7's limit blocks the probe at ~152 deg; 110 actions ask for 220 deg.
    # Before the bound the target ran 110 deg ahead of the probe (and past 180 deg it turns
    # the short way round: the arm swings the other way once it can).
    robot = SimRobot(NECK)
    robot.reset(skin_pose())
    for _ in range(4):
        robot.execute_action("down")
    removed = 0.0
    for _ in range(110):
        removed += robot.execute_action("yaw-").windup_removed_deg
    assert removed > 30.0  # the bound did act
    lead = angle_deg(robot.probe_pose(), robot.target())
    assert lead < 2.0 * math.degrees(math.asin(2.0 / 50.0)) + 2.0 + 0.5  # tau_bar/K_r bound + a step
    before = robot.probe_pose()
    for _ in range(10):  # lift off: no swing toward a far target
        robot.execute_action("up")
    assert robot.contact_force() == 0.0
    assert angle_deg(before, robot.probe_pose()) < 8.0


# ---- total force on the patient -----------------------------------------------------------
def test_total_force_counts_the_housing_and_matches_the_ft_sensor(scan_env: ScanEnv) -> None:
    obs, info = scan_env.reset(Subject.standard(), "good", seed=1)
    assert obs["total_force_n"] == info["total_force_n"]
    assert info["total_force_n"] >= info["contact_force_n"] - 0.3  # friction only adds
    for _ in range(25):  # tilt 50 deg: the housing comes down on the skin
        scan_env.step("roll+")
    for _ in range(15):
        obs, info = scan_env.step("down")
    assert info["total_force_n"] > info["contact_force_n"] + 3.0
    assert info["total_force_n"] <= LIMIT
    # The vectorised sum is MuJoCo's own contact forces of probe geoms on patient geoms.
    r = scan_env.robot
    m, d = r.model, r.data
    ref, c6 = np.zeros(3), np.zeros(6)
    for i in range(d.ncon):
        g1, g2 = d.contact.geom[i]
        on_probe = [m.geom_bodyid[g] == r.scene.probe_body for g in (g1, g2)]
        if on_probe[0] == on_probe[1] or not ({g1, g2} & r.scene.patient_geoms):
            continue
        mujoco.mj_contactForce(m, d, i, c6)
        f = d.contact.frame[i].reshape(3, 3).T @ c6[:3]  # on geom2
        ref += f if on_probe[0] else -f
    np.testing.assert_allclose(r.patient_force(), ref, atol=1e-9)
    # At rest the F/T sensor (tared for the probe's weight) reads the same force.
    scan_env.hold(1000)
    o = scan_env._observe(force_trace=None)[0]
    assert np.linalg.norm(o["force_torque"][:3]) == pytest.approx(o["total_force_n"], abs=0.2)


def test_actions_rolling_the_arm_to_full_reach_keep_the_force(scan_env: ScanEnv) -> None:
    # Rolling the probe 60 deg on the neck drives the arm to full reach, where its structure
    # pinned the probe against the neck at 15.9 N while the spring was capped at 10 N.
    scan_env.reset(Subject.standard(), "good", seed=1)
    peak = PeakForce(scan_env.robot)
    for _ in range(30):
        scan_env.step("roll-")
    for _ in range(10):
        _, info = scan_env.step("down")
    assert peak.peak <= LIMIT
    assert scan_env.robot.reflexes > 0  # it was the reflex that held it
    assert info["total_force_n"] > 4.0  # and the probe still presses


@pytest.mark.parametrize("lift, depth, tilt", [(0.002, 0.03, 0.0), (0.002, 0.04, 0.0), (0.02, 0.08, 0.0),
                                               (0.002, 0.04, 50.0)])
def test_direct_equilibrium_steps_do_not_overshoot(lift: float, depth: float, tilt: float) -> None:
    # A 40 mm step once met the skin at the 0.16 m/s a capped spring reaches: 11.7 N.
    robot = SimRobot(NECK)
    T = skin_pose(lift_m=lift)
    T[:3, :3] = T[:3, :3] @ rot((1.0, 0.0, 0.0), tilt)
    robot.reset(T)
    peak = PeakForce(robot)
    robot.set_equilibrium(along_beam(T, lift + depth))
    robot.step(3000)
    assert peak.peak <= LIMIT
    assert robot.total_force() > F_BAR - 1.0  # it did press to the cap


@pytest.mark.parametrize("depth", [0.02, 0.04])
def test_reset_deep_in_the_neck_does_not_overshoot(depth: float) -> None:
    # The reset once snapped the equilibrium 20-40 mm into the neck: 11.5 N on the way in.
    robot = SimRobot(NECK)
    peak = PeakForce(robot)
    T = skin_pose()
    robot.reset(along_beam(T, depth))
    robot.step(1000)
    assert peak.peak <= LIMIT
    assert robot.total_force() > F_BAR - 1.0
    np.testing.assert_allclose(robot.target(), along_beam(T, depth), atol=1e-9)


def test_teleop_through_the_console_backend_keeps_the_force() -> None:
    backend = SimBackend(EnvConfig(render=False))
    backend.connect()
    spec = EpisodeSpec(Subject.standard(), "good", None, 1)
    backend.adopt(spec, backend.prepare(spec))
    peak = 0.0
    obs = backend.get_observation()
    assert set(obs) >= {"contact_force_n", "total_force_n"}
    for action in ["roll-"] * 30 + ["down"] * 8:
        backend.send_action(action)
        while backend.executing:
            backend.update(10)  # the simulation thread's chunks
            peak = max(peak, backend.get_observation()["total_force_n"])
        backend.update(50)  # the operator thinking: the probe is held
        peak = max(peak, backend.get_observation()["total_force_n"])
    assert peak <= LIMIT
    assert backend.last_info["total_force_n"] == pytest.approx(backend.last_obs["total_force_n"])


@pytest.mark.parametrize("press, duration_s", [(("down",) * 14, 0.5), (("roll-",) * 15 + ("down",) * 10, 1.0)])
def test_patient_moving_into_a_pressed_probe_keeps_the_force(scan_env: ScanEnv, press: tuple[str, ...],
                                                             duration_s: float) -> None:
    # The neck moves 8 mm toward the probe (along the skin normal at 45 deg) and turns 6 deg
    # while the probe presses at the cap, upright or rolled 30 deg: 11.5 N and 11.2 N before
    # the force reflex.
    ev = MotionEvent(stage=1, after_steps=len(press), shift_mm=(0.0, 5.66, 5.66), rotate_deg=(6.0, 0.0, 0.0),
                     duration_s=duration_s)
    scan_env.reset(Subject.standard(), "good", motion=MotionSchedule([ev]), seed=1)
    peak = PeakForce(scan_env.robot)
    for a in press:
        _, info = scan_env.step(a)
    assert info["total_force_n"] > F_BAR - 1.0
    for _ in range(4):
        _, info = scan_env.step("forward")
    assert peak.peak <= LIMIT
    assert not np.allclose(info["T_world_patient"], scan_env._T_wp0)
