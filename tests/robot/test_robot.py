"""Simulated robot: model agreement, impedance control, contact, safety limits, determinism."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from robot_helpers import F_BAR, FORCE_TOL, NECK, along_beam, angle_deg, rot, skin_pose  # noqa: E402

from ultrahit.robot import (
    CartesianImpedanceController,
    ImpedanceConfig,
    PandaModel,
    SceneConfig,
    SimConfig,
    SimRobot,
    WorkspaceBox,
    build_scene,
    default_T_world_patient,
    get_action,
    orientation_error,
)
from ultrahit.robot.arm import PANDA_READY_Q, PANDA_TORQUE_LIMITS


@pytest.fixture()
def robot() -> SimRobot:
    return SimRobot(NECK)


# ---- models ---------------------------------------------------------------------------
def test_pinocchio_and_mujoco_dynamics_agree() -> None:
    scene = build_scene(NECK)
    m, d = scene.model, mujoco.MjData(scene.model)
    kin = PandaModel(armature=scene.config.joint_armature)
    rng = np.random.default_rng(7)
    qs = [PANDA_READY_Q] + [rng.uniform(kin.lower, kin.upper) for _ in range(5)]
    for q in qs:
        v = rng.normal(size=7)
        d.qpos[:7], d.qvel[:7] = q, 0.0
        mujoco.mj_forward(m, d)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M)  # includes armature
        np.testing.assert_allclose(kin.mass_matrix(q), M, atol=1e-9)
        np.testing.assert_allclose(kin.gravity(q), d.qfrc_bias, atol=1e-9)
        T_site = np.eye(4)
        T_site[:3, :3] = d.site_xmat[scene.probe_tip_site].reshape(3, 3)
        T_site[:3, 3] = d.site_xpos[scene.probe_tip_site]
        np.testing.assert_allclose(kin.tip_pose(q), T_site, atol=1e-12)
        d.qvel[:7] = v
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(kin.nonlinear_effects(q, v), d.qfrc_bias, atol=1e-9)
        Jp, Jr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacSite(m, d, Jp, Jr, scene.probe_tip_site)
        np.testing.assert_allclose(kin.jacobian(q), np.vstack([Jp, Jr]), atol=1e-12)


def test_scene_probe_sensor_and_limits() -> None:
    scene = build_scene(NECK)
    m = scene.model
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], PANDA_TORQUE_LIMITS)
    np.testing.assert_allclose(m.jnt_range[:, 1], [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
    # transducer face: ~40 mm along probe y, ~10 mm along probe x, ending at the probe_tip plane
    tip = m.body("probe_tip").pos  # probe_tip in the probe body frame (axes aligned with it)
    assert m.site_bodyid[scene.probe_tip_site] == m.body("probe_tip").id
    face = [g for g in scene.face_geoms]
    r = m.geom_size[face[0], 0]
    ys, zs = m.geom_pos[face, 1], m.geom_pos[face, 2]
    assert (ys.max() - ys.min() + 2 * r) == pytest.approx(0.040, abs=1e-9)
    assert 2 * r == pytest.approx(0.010)
    assert np.allclose(zs + r, tip[2]) and np.allclose(m.geom_pos[face, 0], 0.0)
    assert m.nsensor == 2 and scene.tool_mass_kg > 0.1
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    pat = m.body("patient")
    assert pat.mocapid[0] == scene.patient_mocap
    np.testing.assert_allclose(d.mocap_pos[scene.patient_mocap], default_T_world_patient()[:3, 3])


@pytest.mark.parametrize("caps", [[], [((0, 0, 0), (0.1, 0, 0), -0.06)], [((0, 0), (0.1, 0, 0), 0.06)],
                                  [((0, 0, np.nan), (0.1, 0, 0), 0.06)], [(0.1, 0.06)]])
def test_scene_rejects_bad_capsules(caps: list) -> None:
    with pytest.raises(ValueError):
        build_scene(caps)


# ---- controller -----------------------------------------------------------------------
def test_control_law_matches_the_paper_equation() -> None:
    kin = PandaModel()
    cfg = ImpedanceConfig(max_torque_rate_nm=math.inf, safe_force_n=math.inf, safe_torque_nm=math.inf)
    ctl = CartesianImpedanceController(kin, cfg)
    rng = np.random.default_rng(3)
    q = PANDA_READY_Q + rng.normal(scale=0.2, size=7)
    dq = rng.normal(scale=0.3, size=7)
    q_null = PANDA_READY_Q + rng.normal(scale=0.1, size=7)
    T_d = kin.tip_pose(q)
    T_d[:3, 3] += [0.01, -0.02, 0.005]
    T_d[:3, :3] = T_d[:3, :3] @ rot((1, 2, 3), 5.0)
    ctl.reset(q, T_d)
    ctl.set_nullspace_posture(q_null)
    tau = ctl.compute(q, dq)
    # reference: tau = J^T(-K x~ - D J dq) + (I - J^T J^+T)(K_n (q_n - q) - D_n dq) + C dq + g
    J = kin.jacobian(q)
    T = kin.tip_pose(q)
    e = np.concatenate([T[:3, 3] - T_d[:3, 3], orientation_error(T[:3, :3], T_d[:3, :3])])
    K = np.diag([1000.0] * 3 + [50.0] * 3)
    D = np.diag([2 * math.sqrt(1000.0)] * 3 + [0.7 * math.sqrt(50.0)] * 3)
    N = np.eye(7) - J.T @ np.linalg.pinv(J).T
    ref = J.T @ (-K @ e - D @ J @ dq) + N @ (2.0 * (q_null - q) - 2 * math.sqrt(2.0) * dq) \
        + kin.nonlinear_effects(q, dq)
    np.testing.assert_allclose(tau, np.clip(ref, -PANDA_TORQUE_LIMITS, PANDA_TORQUE_LIMITS), atol=1e-9)
    # on the real robot (add_gravity=False) libfranka adds g itself
    real = CartesianImpedanceController(kin, ImpedanceConfig(max_torque_rate_nm=math.inf, safe_force_n=math.inf,
                                                             safe_torque_nm=math.inf, add_gravity=False))
    real.reset(q, T_d)
    real.set_nullspace_posture(q_null)
    np.testing.assert_allclose(real.compute(q, dq), tau - kin.gravity(q), atol=1e-9)


def test_orientation_error_is_franka_quaternion_error() -> None:
    R_d = rot((0.3, -0.5, 0.8), 40.0)
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    R = rot(tuple(axis), 30.0) @ R_d  # current = desired turned by +30 deg about axis (world)
    np.testing.assert_allclose(orientation_error(R, R_d), math.sin(math.radians(15.0)) * axis, atol=1e-12)
    # shortest arc: 350 deg one way is 10 deg the other
    R = rot(tuple(axis), 350.0) @ R_d
    np.testing.assert_allclose(orientation_error(R, R_d), -math.sin(math.radians(5.0)) * axis, atol=1e-12)


def test_spring_force_capped_and_torque_rate_limited() -> None:
    kin = PandaModel()
    ctl = CartesianImpedanceController(kin)
    q = PANDA_READY_Q.copy()
    T = kin.tip_pose(q)
    ctl.reset(q, T)
    far = T.copy()
    far[:3, 3] += [0.0, 0.0, -0.10]  # 100 mm: K x~ would be 100 N
    ctl.set_target(far)
    ctl.snap_to_target()
    g = kin.gravity(q)
    prev = ctl.compute(q, np.zeros(7))
    np.testing.assert_array_less(np.abs(prev - g), 1.0 + 1e-9)  # first tick: at most 1 N m from rest
    assert ctl.force_limited
    w = ctl.wrench
    assert np.linalg.norm(w[:3]) == pytest.approx(F_BAR)  # k = f_bar / |x~|
    np.testing.assert_allclose(w[:3] / F_BAR, [0, 0, -1], atol=1e-9)
    for _ in range(50):
        tau = ctl.compute(q, np.zeros(7))
        np.testing.assert_array_less(np.abs(tau - prev), 1.0 + 1e-9)
        prev = tau


def test_bad_controller_settings_raise() -> None:
    for kw in ({"translational_stiffness": -1.0}, {"safe_force_n": 0.0}, {"filter_factor": 0.0},
               {"rotational_damping_ratio": math.nan}):
        with pytest.raises(ValueError):
            ImpedanceConfig(**kw)
    ctl = CartesianImpedanceController(PandaModel())
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ctl.set_stiffness_scale(1.5)


# ---- closed loop ----------------------------------------------------------------------
def test_free_space_settles_on_commanded_pose(robot: SimRobot) -> None:
    T = skin_pose(lift_m=0.03)
    robot.reset(T)
    assert np.linalg.norm(robot.probe_pose()[:3, 3] - T[:3, 3]) < 1e-4
    goal = T.copy()
    goal[:3, 3] += [0.02, -0.01, 0.01]
    goal[:3, :3] = T[:3, :3] @ rot((1, 2, 3), 10.0)
    robot.set_equilibrium(goal)
    robot.step(2500)
    P = robot.probe_pose()
    assert np.linalg.norm(P[:3, 3] - goal[:3, 3]) < 0.2e-3  # 0.2 mm
    assert angle_deg(P, goal) < 0.2
    assert robot.contact_force() == 0.0


def test_equilibrium_deep_in_neck_keeps_force_at_cap(robot: SimRobot) -> None:
    T = skin_pose(lift_m=0.002)
    robot.reset(T)
    robot.set_equilibrium(along_beam(T, 0.032))  # 30 mm into the neck
    robot.step(2500)
    forces = []
    for _ in range(10):
        robot.step(50)
        forces.append(robot.contact_force())
    assert max(forces) <= F_BAR + FORCE_TOL
    assert min(forces) >= F_BAR - FORCE_TOL  # and it does press: the cap, not the skin, limits it
    assert robot.controller.force_limited
    ft = robot.ft_reading()
    assert ft[2] < -0.8 * F_BAR  # the patient pushes the probe back along -z (out of the tissue)
    assert np.linalg.norm(ft[:3]) == pytest.approx(forces[-1], rel=0.2)


def test_contact_is_soft_like_a_neck(robot: SimRobot) -> None:
    T = skin_pose()
    robot.reset(T)
    readings = []
    for eq_depth in (0.006, 0.010):
        robot.set_equilibrium(along_beam(T, eq_depth))
        robot.step(1500)
        indent = (robot.probe_pose()[:3, 3] - T[:3, 3]) @ T[:3, 2]
        readings.append((indent, robot.contact_force()))
    (d1, f1), (d2, f2) = readings
    assert 1.5e-3 < d1 < 5e-3 and 2.0 < f1 < 6.0  # a few newtons press a few millimetres
    assert 1500.0 < (f2 - f1) / (d2 - d1) < 3000.0  # 1.5..3 N/mm


def test_a_neck_of_overlapping_capsules_is_felt_once() -> None:
    # Real subjects' necks are chains of capsules that overlap at every joint. The skin must
    # press like the single straight capsule, wherever the probe is along the neck (without
    # one contact per face sphere the joints pressed up to 1.8x as hard).
    from ultrahit.anatomy.geometry import NeckShape

    chain = NeckShape(radius=0.06, curvature=0.0).capsules(8)
    robots = [SimRobot(NECK), SimRobot(chain)]
    for x_p in (0.02, 0.035, 0.047, 0.06, 0.075, 0.09):
        T = skin_pose(x_p)
        forces = []
        for r in robots:
            r.reset(T)
            r.set_equilibrium(along_beam(T, 0.004))
            r.step(1500)
            forces.append(r.contact_force())
            assert r.data.ncon <= 9  # one contact per face sphere, none doubled
        assert forces[1] == pytest.approx(forces[0], rel=0.02), x_p


def test_actions_move_the_probe_in_its_own_frame(robot: SimRobot) -> None:
    robot.reset(skin_pose(lift_m=0.03))
    robot.step(300)
    T0 = robot.probe_pose()
    log = robot.execute_action("forward")
    rel = np.linalg.inv(T0) @ robot.probe_pose()
    assert 0.9e-3 < rel[0, 3] < 1.05e-3 and np.linalg.norm(rel[1:3, 3]) < 0.05e-3
    assert log.t.shape == log.force_n.shape and log.t.size == 67 and log.max_force_n == 0.0
    T1 = robot.probe_pose()
    robot.execute_action("yaw+", period_s=1.334)
    rel = np.linalg.inv(T1) @ robot.probe_pose()
    yaw = math.degrees(math.atan2(rel[1, 0], rel[0, 0]))
    assert 1.8 < yaw < 2.05 and np.linalg.norm(rel[:3, 3]) < 0.1e-3


def test_pressing_down_and_anti_windup(robot: SimRobot) -> None:
    robot.reset(skin_pose())
    forces = [robot.execute_action("down").force_n[-1] for _ in range(4)]
    assert all(b > a + 0.3 for a, b in zip(forces, forces[1:]))  # each 1 mm adds force
    for _ in range(20):  # far past the cap: the equilibrium would run away without anti-windup
        log = robot.execute_action("down")
    assert log.force_n.max() <= F_BAR + FORCE_TOL
    lead = np.linalg.norm(robot.target()[:3, 3] - robot.probe_pose()[:3, 3])
    assert lead < F_BAR / 1000.0 + 1.5e-3
    capped = robot.contact_force()
    robot.execute_action("up")
    assert robot.contact_force() < capped - 0.5  # "up" acts at once


def test_patient_motion_moves_the_neck(robot: SimRobot) -> None:
    T = skin_pose()
    robot.reset(T)
    robot.set_equilibrium(along_beam(T, 0.006))
    robot.step(1000)
    f0 = robot.contact_force()
    T_wp = default_T_world_patient()
    T_wp[:3, 3] += -0.003 * T[:3, 2]  # neck shifts 3 mm toward the probe
    robot.set_patient_pose(T_wp)
    robot.step(1000)
    assert robot.contact_force() > f0 + 1.0
    np.testing.assert_allclose(robot.T_world_patient, T_wp)
    T_wp[:3, 3] += 0.05 * T[:3, 2]  # and away: contact is lost
    robot.set_patient_pose(T_wp)
    robot.step(500)
    assert robot.contact_force() == 0.0


def test_workspace_box_clips_commands() -> None:
    robot = SimRobot(NECK)
    T = skin_pose(lift_m=0.02)
    robot.reset(T)
    rep = robot.set_equilibrium(T)
    assert not rep.clipped
    far = T.copy()
    far[:3, 3] += [0.0, 0.0, 0.5]
    rep = robot.set_equilibrium(far)
    assert rep.clipped
    box = robot.config.workspace
    p_P = (np.linalg.inv(default_T_world_patient()) @ rep.pose)[:3, 3]
    assert np.all(p_P <= np.array(box.upper) + 1e-12) and np.all(p_P >= np.array(box.lower) - 1e-12)
    np.testing.assert_allclose(rep.requested, far)
    np.testing.assert_allclose(robot.target()[:3, 3], rep.pose[:3, 3], atol=1e-12)
    world = WorkspaceBox(lower=(0.2, -0.3, 0.05), upper=(0.7, 0.3, 0.5), frame="world")
    clipped, was = world.clip(np.array([0.1, 0.0, 0.9]), np.eye(4))
    assert was and np.allclose(clipped, [0.2, 0.0, 0.5])
    with pytest.raises(ValueError):
        WorkspaceBox(lower=(0, 0, 0), upper=(0, 1, 1))
    with pytest.raises(ValueError):
        WorkspaceBox(frame="base")


def test_non_finite_or_malformed_poses_are_refused(robot: SimRobot) -> None:
    T = skin_pose(lift_m=0.02)
    robot.reset(T)
    bad = T.copy()
    bad[1, 3] = np.nan
    for call in (robot.set_equilibrium, robot.reset, robot.set_patient_pose):
        with pytest.raises(ValueError, match="non-finite"):
            call(bad)
    skew = T.copy()
    skew[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="rotation"):
        robot.set_equilibrium(skew)
    with pytest.raises(ValueError):
        robot.set_equilibrium(np.eye(3))
    with pytest.raises(ValueError):
        robot.execute_action("forward", period_s=0.0)
    with pytest.raises(ValueError):
        robot.step(-1)


def test_unreachable_pose_raises() -> None:
    kin = PandaModel()
    T = np.eye(4)
    T[:3, 3] = [1.5, 0.0, 0.3]
    with pytest.raises(ValueError, match="IK failed"):
        kin.solve_ik(T)


def test_hold_and_stiffness_scale(robot: SimRobot) -> None:
    T = skin_pose()
    robot.reset(T)
    robot.set_equilibrium(along_beam(T, 0.008))
    robot.step(1500)
    f_full = robot.contact_force()
    robot.set_stiffness_scale(0.25)
    robot.step(1500)
    assert robot.contact_force() < 0.6 * f_full  # softer spring, same equilibrium
    robot.hold()
    np.testing.assert_allclose(robot.target(), robot.probe_pose(), atol=1e-9)
    np.testing.assert_allclose(robot.equilibrium(), robot.probe_pose(), atol=1e-9)


def test_simulation_is_deterministic() -> None:
    runs = []
    for _ in range(2):
        r = SimRobot(NECK)
        r.reset(skin_pose(lift_m=0.001))
        for a in ("down", "forward", "yaw+", "left"):
            r.execute_action(a)
        runs.append((r.q, r.dq, r.ft_reading()))
    for a, b in zip(*runs):
        assert np.array_equal(a, b)


def test_coarser_timestep_keeps_behaviour() -> None:
    r = SimRobot(NECK, config=SimConfig(scene=SceneConfig(timestep_s=0.002)))
    T = skin_pose(lift_m=0.002)
    r.reset(T)
    r.set_equilibrium(along_beam(T, 0.032))
    r.step(1250)
    assert F_BAR - FORCE_TOL <= r.contact_force() <= F_BAR + FORCE_TOL


def test_reset_inside_the_neck_starts_clear_and_presses_in(robot: SimRobot) -> None:
    T = skin_pose()
    robot.reset(along_beam(T, 0.005))  # commanded 5 mm under the skin
    f = robot.contact_force()
    assert 1.0 < f < F_BAR + FORCE_TOL  # pressing, not exploding out of an initial overlap
    assert np.all(np.abs(robot.dq) < 0.05)
    np.testing.assert_allclose(robot.target(), along_beam(T, 0.005), atol=1e-9)


@pytest.mark.parametrize("x_p, angle, yaw", [(0.02, 45.0, 0.0), (0.10, 30.0, 0.0), (0.06, 60.0, 90.0),
                                             (0.02, 45.0, 110.0), (0.10, 45.0, -30.0)])
def test_scan_region_is_reachable_from_default_layout(x_p: float, angle: float, yaw: float) -> None:
    kin = PandaModel()
    T = skin_pose(x_p, angle, lift_m=0.005)
    T[:3, :3] = T[:3, :3] @ rot((0, 0, 1), yaw)
    q, ep, er = kin.solve_ik(T)
    assert ep < 1e-5 and er < 1e-5
    margin = np.minimum(q - kin.lower, kin.upper - q) / (kin.upper - kin.lower)
    assert margin.min() > 0.05  # every joint well inside its range


def test_begin_action_shifts_the_target_without_stepping(robot: SimRobot) -> None:
    T = skin_pose(lift_m=0.02)
    robot.reset(T)
    t0, q0 = robot.time, robot.q
    rep = robot.begin_action("forward")
    assert robot.time == t0 and np.array_equal(robot.q, q0)
    np.testing.assert_allclose(robot.target(), T @ get_action("forward").delta(), atol=1e-9)
    assert not rep.clipped
    robot.step(667)
    assert (np.linalg.inv(T) @ robot.probe_pose())[0, 3] > 0.9e-3


def test_ft_reading_on_demand_equals_the_in_step_sensor(robot: SimRobot) -> None:
    # SimRobot runs MuJoCo's sensor pass only when the F/T sensor is read; a twin model with
    # sensors on in every step must report the same wrench for the same instant.
    import copy

    from ultrahit.robot import sim

    T = skin_pose()
    robot.reset(T)
    robot.set_equilibrium(along_beam(T, 0.006))
    robot.step(300)
    m, d = robot.model, robot.data
    assert m.opt.disableflags & sim._SENSOR_OFF
    m2 = copy.deepcopy(m)
    m2.opt.disableflags &= ~sim._SENSOR_OFF
    d2 = mujoco.MjData(m2)
    mujoco.mj_copyData(d2, m, d)
    for _ in range(5):
        mujoco.mj_step(m, d)
        mujoco.mj_step(m2, d2)
    ft = robot.ft_reading()
    assert ft[2] < -1.0  # pressing: the patient pushes the probe back along its beam
    np.testing.assert_allclose(d.sensordata, d2.sensordata, atol=1e-8)
    assert m.opt.disableflags & sim._SENSOR_OFF  # restored for the next steps


def test_null_space_projection_at_a_singular_jacobian() -> None:
    # Straight elbow (q4 = 0 is outside the Panda's range, but the law must stay defined there):
    # J loses rank and the Cholesky route gives way to the SVD, still I - J^+ J.
    kin = PandaModel()
    cfg = ImpedanceConfig(max_torque_rate_nm=math.inf, safe_force_n=math.inf, safe_torque_nm=math.inf)
    ctl = CartesianImpedanceController(kin, cfg)
    q = np.zeros(7)
    dq = np.full(7, 0.1)
    q_null = np.full(7, 0.2)
    ctl.reset(q)
    ctl.set_nullspace_posture(q_null)
    J = kin.jacobian(q)
    assert np.linalg.matrix_rank(J, tol=1e-8) < 6
    tau = ctl.compute(q, dq)
    N = np.eye(7) - np.linalg.pinv(J) @ J
    Jd = J @ dq
    D = np.diag([2 * math.sqrt(1000.0)] * 3 + [0.7 * math.sqrt(50.0)] * 3)
    ref = J.T @ (-D @ Jd) + N @ (2.0 * (q_null - q) - 2 * math.sqrt(2.0) * dq) + kin.nonlinear_effects(q, dq)
    np.testing.assert_allclose(tau, np.clip(ref, -PANDA_TORQUE_LIMITS, PANDA_TORQUE_LIMITS), atol=1e-7)


def test_rotational_spring_beyond_174_degrees_turns_the_short_way() -> None:
    kin = PandaModel()
    cfg = ImpedanceConfig(max_torque_rate_nm=math.inf, safe_torque_nm=math.inf)
    ctl = CartesianImpedanceController(kin, cfg)
    q = PANDA_READY_Q.copy()
    T = kin.tip_pose(q)
    T_d = T.copy()
    axis = (0.0, 0.6, 0.8)
    T_d[:3, :3] = rot(axis, 178.0) @ T[:3, :3]
    ctl.reset(q, T_d)
    ctl.compute(q, np.zeros(7))
    m = ctl.wrench[3:]
    # spring torque K_r sin(89 deg) about the axis that turns the probe toward T_d
    np.testing.assert_allclose(m, 50.0 * math.sin(math.radians(89.0)) * np.array(axis), atol=1e-9)


def test_arm_links_keep_clear_of_the_patient_during_a_scan() -> None:
    # Only the probe collides (by design); that is honest only while the arm never reaches
    # into the patient or the bed. Checked on every decision of an expert scan.
    from ultrahit.anatomy import Subject
    from ultrahit.env import ScanEnv
    from ultrahit.policies import make_policy
    from ultrahit.rollout.scan import run_scan

    env = ScanEnv()
    clearance: list[float] = []

    def check(obs: dict, info: dict, dec: object) -> None:
        m, d = env.robot.model, env.robot.data
        links = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
        others = sorted(env.robot.scene.patient_geoms) + [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "bed")]
        clearance.append(min(mujoco.mj_geomDistance(m, d, a, b, 0.5, None) for a in links for b in others))

    res = run_scan(env, make_policy("expert"), Subject.standard(), "poor", None, seed=2, on_step=check)
    assert res.steps > 20 and len(clearance) == res.steps + 2  # every decision, stops included
    assert min(clearance) > 0.02  # 2 cm (the base stands 5 cm from the bed)
