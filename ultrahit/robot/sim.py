"""Simulated Panda holding the ultrasound probe: MuJoCo physics + the impedance controller at 1 kHz.

:class:`SimRobot` owns ``MjModel``/``MjData`` and a :class:`CartesianImpedanceController`.
Each tick reads the joint state, computes torques, writes them as actuator controls and calls
``mj_step`` -- the order a 1 kHz libfranka loop has. Everything is deterministic: the same calls
give the same trajectory bit for bit.

Observations (``probe_pose``, ``contact_force``, ``total_force``, ``ft_reading``) all describe
the same instant: the start of the last physics step (MuJoCo computes kinematics and forces,
then integrates), at most one tick behind ``q``.

Commands (``reset``, ``set_equilibrium``, actions) are probe-tip poses in the world frame.
Their positions are clipped to a :class:`WorkspaceBox` (reported in :class:`CommandReport`);
non-finite or malformed poses raise ValueError.

Safety: actions first bind the target to the measured pose (position within f_bar / K_t,
orientation within 2 asin(tau_bar / K_r): no wind-up), and every 10 ms a force reflex keeps the
total force on the patient within ``safe_force_n`` + ``reflex_margin_n`` (:meth:`SimRobot.step`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np

from ultrahit.core.actions import Action, apply_action, get_action
from ultrahit.robot.arm import PANDA_READY_Q
from ultrahit.robot.controller import CartesianImpedanceController
from ultrahit.robot.kinematics import PandaModel
from ultrahit.robot.scene import Capsule, SkinPairs, build_scene, validate_pose

# The configuration and records live in sim_config; all of them are re-exported here (some
# unused in this module), where tests, the environment and the console import them from.
from ultrahit.robot.sim_config import (  # noqa: F401
    ActionLog,
    CommandReport,
    SimConfig,
    WorkspaceBox,
    bound_rotation,
    rotation_vector,
)

_SENSOR_OFF = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
#: Control ticks between re-assignments of the face spheres' skin capsules (see
#: :class:`SkinPairs`): 10 ms, in which the probe moves some 50 um at most.
PAIR_UPDATE_TICKS = 10


class SimRobot:
    """Torque-controlled Panda with F/T sensor and probe, pressing on a capsule neck."""

    def __init__(self, neck_capsules: Sequence[Capsule], T_world_patient: np.ndarray | None = None,
                 config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.scene = build_scene(neck_capsules, T_world_patient, self.config.scene)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.kin = PandaModel(description=self.scene.arm, armature=self.config.scene.joint_armature)
        self.dt = float(self.model.opt.timestep)
        self.controller = CartesianImpedanceController(self.kin, self.config.impedance, self.dt)
        sc = self.scene
        if not (np.array_equal(sc.qpos_adr, np.arange(7)) and np.array_equal(sc.dof_adr, np.arange(7))):
            raise RuntimeError("arm joints must occupy qpos/qvel 0..6")
        # Views into MjData, created once: attribute access allocates a new view every time.
        self._qpos = self.data.qpos[:7]
        self._qvel = self.data.qvel[:7]
        self._ctrl = self.data.ctrl
        self._is_face = np.zeros(self.model.ngeom, dtype=bool)
        self._is_face[sorted(sc.face_geoms)] = True
        self._is_patient = np.zeros(self.model.ngeom, dtype=bool)
        self._is_patient[sorted(sc.patient_geoms)] = True
        self._is_probe = self.model.geom_bodyid == sc.probe_body
        self._probe_cfrc = self.data.cfrc_ext[sc.probe_body]  # (torque, force) on the probe, world
        self._T_wp = validate_pose(self._mocap_pose(), "T_world_patient")
        self._q_home = PANDA_READY_Q.copy()
        # The F/T sensor is read a few times a second, not every tick; its acceleration-stage
        # pass (mj_rnePostConstraint) costs ~3 us a step, so ``ft_reading`` runs it on demand.
        self.model.opt.disableflags |= _SENSOR_OFF
        self._skin = SkinPairs(sc, self.data, self._T_wp)
        self._safe_R = np.eye(3)  #: probe orientation when the force was last within f_bar
        self.reflexes = 0  #: force-reflex interventions since construction (see ``step``)
        self._since_pairs = PAIR_UPDATE_TICKS  # re-assign before the first step

    # ---- state access -------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Simulation time since the last reset, s."""
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        """Joint positions (7,), rad."""
        return self._qpos.copy()

    @property
    def dq(self) -> np.ndarray:
        """Joint velocities (7,), rad/s."""
        return self._qvel.copy()

    @property
    def T_world_patient(self) -> np.ndarray:
        """Current patient pose (4x4)."""
        return self._T_wp.copy()

    def probe_pose(self) -> np.ndarray:
        """Probe-tip pose (4x4, world) from the simulator's current state."""
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self.scene.probe_tip_site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self.scene.probe_tip_site]
        return T

    def probe_pose_patient(self) -> np.ndarray:
        """Probe-tip pose in the patient frame, ``T_patient_probe`` (what the renderer takes)."""
        return np.linalg.inv(self._T_wp) @ self.probe_pose()

    def equilibrium(self) -> np.ndarray:
        """The controller's filtered equilibrium pose (4x4 world)."""
        return self.controller.equilibrium

    def target(self) -> np.ndarray:
        """The equilibrium target the filter converges to (4x4 world)."""
        return self.controller.target

    def contact_force(self) -> float:
        """Normal force between probe face and patient, N (sum over contact points, >= 0)."""
        d = self.data
        n = d.ncon
        if n == 0:
            return 0.0
        con = d.contact
        g = con.geom[:n]
        pair = (self._is_face[g] & self._is_patient[g[:, ::-1]]).any(axis=1)
        adr = con.efc_address[:n][pair]
        adr = adr[adr >= 0]
        # With elliptic cones a contact's first constraint row is its normal force.
        return float(d.efc_force[adr].sum()) if adr.size else 0.0

    def patient_force(self) -> np.ndarray:
        """Net force (3, world, N) the probe -- face and housing -- exerts on the patient.

        The sum over every contact between a probe geom and a patient geom, normal and friction
        parts (what a force plate under the neck would read; the bed is not the patient). At rest
        it is the F/T sensor's force, less the probe's weight; see :meth:`total_force`.
        """
        d = self.data
        n = d.ncon
        if n == 0:
            return np.zeros(3)
        con = d.contact
        g = con.geom[:n]
        probe1 = self._is_probe[g[:, 0]] & self._is_patient[g[:, 1]]
        sel = (probe1 | (self._is_probe[g[:, 1]] & self._is_patient[g[:, 0]])) & (con.efc_address[:n] >= 0)
        if not sel.any():
            return np.zeros(3)
        # Elliptic cones: a contact's rows are its normal force, then its friction forces, in
        # the contact frame (rows: normal geom1 -> geom2, two tangents); the force acts on geom2.
        # Vectorised: the reflex reads this every 10 ms (a loop of mj_contactForce cost ~5x).
        adr = con.efc_address[:n][sel]
        fric = con.dim[:n][sel] >= 3
        f = np.zeros((adr.size, 3))
        f[:, 0] = d.efc_force[adr]
        f[fric, 1] = d.efc_force[adr[fric] + 1]
        f[fric, 2] = d.efc_force[adr[fric] + 2]
        world = np.einsum("kij,ki->kj", con.frame[:n][sel].reshape(-1, 3, 3), f)
        return np.where(probe1[sel], 1.0, -1.0) @ world

    def total_force(self) -> float:
        """Magnitude (N) of everything the probe and its housing press on the patient.

        :meth:`contact_force` is the face's normal force alone; with the probe tilted the
        housing and friction carry part of the load, and this is the force the patient feels
        (and the safety limit ``safe_force_n`` is meant for).
        """
        return float(np.linalg.norm(self.patient_force()))

    def ft_reading(self) -> np.ndarray:
        """Simulated F/T sensor wrench (fx, fy, fz, tx, ty, tz), N and N m, in the probe frame.

        Sign: the wrench the patient (environment) exerts on the probe, torque about the centre
        of the face; pressing into the neck gives ``fz < 0``. Like a tared real sensor, the
        probe's static weight is removed; probe accelerations still show up (as on hardware).
        """
        sc, m, d = self.scene, self.model, self.data
        # The sensor pass uses the forces and kinematics MuJoCo kept from the start of the last
        # step -- the instant ``contact_force`` and ``probe_pose`` describe -- with the joint
        # velocity after it (qacc dt later), a difference of ~2e-5 N even at 0.4 rad/s.
        m.opt.disableflags &= ~_SENSOR_OFF
        try:
            mujoco.mj_sensorAcc(m, d)
        finally:
            m.opt.disableflags |= _SENSOR_OFF
        Rs = d.site_xmat[sc.ft_site].reshape(3, 3)
        ps = d.site_xpos[sc.ft_site]
        # MuJoCo's force/torque sensor: wrench of the parent (sensor body) on the probe, site axes.
        f_par = Rs @ d.sensordata[sc.force_adr:sc.force_adr + 3]
        t_par = Rs @ d.sensordata[sc.torque_adr:sc.torque_adr + 3]
        w = sc.tool_mass_kg * self.model.opt.gravity
        com = ps + Rs @ sc.tool_com_m
        # Static balance of the probe: f_par + f_env + weight = 0 (moments likewise at ps).
        f_env = -f_par - w
        t_env_s = -t_par - np.cross(com - ps, w)
        p_tip = d.site_xpos[sc.probe_tip_site]
        t_env_tip = t_env_s + np.cross(ps - p_tip, f_env)
        Rt = d.site_xmat[sc.probe_tip_site].reshape(3, 3)
        return np.concatenate([Rt.T @ f_env, Rt.T @ t_env_tip])

    def _mocap_pose(self) -> np.ndarray:
        i = self.scene.patient_mocap
        T = np.eye(4)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, self.data.mocap_quat[i])
        T[:3, :3], T[:3, 3] = R.reshape(3, 3), self.data.mocap_pos[i]
        return T

    # ---- commands -----------------------------------------------------------------------
    def _command(self, T: np.ndarray, what: str) -> CommandReport:
        T = validate_pose(T, what)
        p, clipped = self.config.workspace.clip(T[:3, 3], self._T_wp)
        Tc = T.copy()
        Tc[:3, 3] = p
        return CommandReport(pose=Tc, requested=T.copy(), clipped=clipped)

    def set_equilibrium(self, T_world_probe: np.ndarray) -> CommandReport:
        """Move the impedance equilibrium target to ``T_world_probe`` (4x4, probe tip, world).

        The equilibrium follows through the 0.005/tick filter while ``step`` runs. The position
        is clipped to the workspace box; ValueError for a non-finite or malformed pose.
        """
        rep = self._command(T_world_probe, "equilibrium pose")
        self.controller.set_target(rep.pose)
        return rep

    def hold(self) -> None:
        """Freeze the equilibrium at the probe's current pose (no ramp), e.g. on stop."""
        T = self.probe_pose()
        self.controller.set_target(T)
        self.controller.snap_to_target()

    def freeze_equilibrium(self) -> None:
        """Stop the equilibrium where the filter has brought it (no ramp): motion stops, the
        pressing offset and so the contact force stay (unlike :meth:`hold`)."""
        self.controller.set_target(self.controller.equilibrium)
        self.controller.snap_to_target()

    def set_stiffness_scale(self, scale: float, immediate: bool = False) -> None:
        """Scale the impedance stiffness to ``scale`` in [0, 1] (see the controller)."""
        self.controller.set_stiffness_scale(scale, immediate)

    def set_patient_pose(self, T_world_patient: np.ndarray) -> None:
        """Move the patient (mocap body) to ``T_world_patient`` (4x4); takes effect next tick."""
        T = validate_pose(T_world_patient, "T_world_patient")
        i = self.scene.patient_mocap
        self.data.mocap_pos[i] = T[:3, 3]
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3]).ravel())
        self.data.mocap_quat[i] = q
        self._T_wp = T.copy()
        self._skin.set_patient_pose(self._T_wp)

    def reset(self, T_world_probe: np.ndarray, q_seed: np.ndarray | None = None) -> CommandReport:
        """Start over with the probe at ``T_world_probe`` (4x4 world), at rest.

        Solves IK (Pinocchio CLIK) for the clipped pose, places the arm there -- lifted along the
        beam axis if the probe would start inside the patient -- sets the equilibrium to the
        commanded pose and settles for ``settle_s`` under control. The clock restarts at 0 and
        the patient stays where it is. ValueError for an unreachable or non-finite pose.
        """
        rep = self._command(T_world_probe, "reset pose")
        seed = self._q_home if q_seed is None else q_seed
        q, _, _ = self.kin.solve_ik(rep.pose, seed, self.config.ik)
        T_start = rep.pose.copy()
        for _ in range(6):
            self._place(q)
            depth = self._penetration()
            if depth <= 0.0:
                break
            # Start just clear of the skin; the controller then presses to the commanded pose.
            T_start[:3, 3] -= T_start[:3, 2] * (depth + 0.001)
            q, _, _ = self.kin.solve_ik(T_start, q, self.config.ik)
        ctl, cfg = self.controller, self.config.impedance
        T_placed = self.kin.tip_pose(q)
        if np.linalg.norm(rep.pose[:3, 3] - T_placed[:3, 3]) * cfg.translational_stiffness > cfg.safe_force_n:
            # Far from where the arm was placed (a pose deep in the neck): a snapped equilibrium
            # would fling the probe at the skin with the capped spring force and overshoot
            # f_bar; approach through the speed-limited filter instead. Near poses (ScanEnv's
            # press of a few mm) snap as before: the spring's own force stays under f_bar there.
            ctl.reset(q, T_placed)
            ctl.set_target(rep.pose)
        else:
            ctl.reset(q, rep.pose)
        ctl.set_nullspace_posture(q)
        self._safe_R[:] = T_placed[:3, :3]
        self.step(int(round(self.config.settle_s / self.dt)))
        self.data.time = 0.0
        return rep

    def _place(self, q: np.ndarray) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.set_patient_pose(self._T_wp)
        self._qpos[:] = q
        mujoco.mj_forward(self.model, self.data)
        self._skin.update()  # for this pose, then contacts again
        self._since_pairs = 0
        mujoco.mj_forward(self.model, self.data)

    def _penetration(self) -> float:
        """Deepest penetration (m, > 0) of any probe geom into patient or bed at the current state."""
        d = self.data
        if d.ncon == 0:
            return 0.0
        return float(max(0.0, -d.contact.dist[:d.ncon].min()))

    # ---- stepping -----------------------------------------------------------------------
    def step(self, n_ticks: int = 1) -> None:
        """Advance ``n_ticks`` control periods (1 ms each): control, then one physics step."""
        if not isinstance(n_ticks, (int, np.integer)) or n_ticks < 0:
            raise ValueError(f"n_ticks must be an integer >= 0, got {n_ticks!r}")
        m, d, ctrl = self.model, self.data, self._ctrl
        compute, qpos, qvel, mj_step = self.controller.compute, self._qpos, self._qvel, mujoco.mj_step
        # A single-capsule neck needs no re-assignment: its pairs never change.
        pairs = self._skin.needed
        since, update_pairs, check = self._since_pairs, self._skin.update, self._force_reflex
        for _ in range(int(n_ticks)):
            if since >= PAIR_UPDATE_TICKS:
                if pairs:
                    update_pairs()
                if d.ncon:
                    check()
                since = 0
            compute(qpos, qvel, ctrl)
            mj_step(m, d)
            since += 1
        self._since_pairs = since

    def _force_reflex(self) -> None:
        """Every 10 ms: keep the total force on the patient within ``safe_force_n``.

        The spring cap bounds the *commanded* force; what the patient feels can exceed it where
        the arm's structure carries load -- the probe rolled 50 deg on the neck drove the arm to
        full reach and was pinned there at 15 N -- or a joint limit or patient motion pinches
        the probe. Above ``safe_force_n + reflex_margin_n`` the target turns back to the last
        orientation at which the force was within ``safe_force_n`` and retreats by twice the
        excess along the force (both at once, no filter ramp): what a force-torque-sensor
        guarded robot does. ``reflexes`` counts the interventions.
        """
        cfg = self.config.impedance
        # The constraint force on the probe body (contacts with patient and bed: what the F/T
        # sensor reads, less inertia) in world axes, ~1 us in C; patient_force() (the patient
        # alone) costs ~10x more through the Python contact views, too much at 100 Hz.
        mujoco.mj_rnePostConstraint(self.model, self.data)
        f = -self._probe_cfrc[3:6]
        n = float(np.linalg.norm(f))
        if n <= cfg.safe_force_n:
            self._safe_R[:] = self.data.site_xmat[self.scene.probe_tip_site].reshape(3, 3)
            return
        if n <= cfg.safe_force_n + self.config.reflex_margin_n:
            return
        k = cfg.translational_stiffness * self.controller.stiffness_scale
        if k <= 0:
            return
        P = self.probe_pose()
        T = self.controller.target
        lead = T[:3, 3] - P[:3, 3]
        ln, lim = float(np.linalg.norm(lead)), cfg.safe_force_n / k
        if ln > lim:
            lead *= lim / ln
        T[:3, 3] = P[:3, 3] + lead - (2.0 * (n - cfg.safe_force_n) / (k * n)) * f
        T[:3, :3] = self._safe_R
        self.controller.set_target(T)
        self.controller.snap_to_target()
        self.reflexes += 1

    def begin_action(self, action: "Action | str | int") -> CommandReport:
        """Shift the equilibrium by one ``action`` (as ``execute_action``) without stepping.

        For real-time drivers that run the decision period themselves with ``step``.
        """
        rep, _, _ = self._begin(get_action(action))
        return rep

    def _begin(self, act: Action) -> tuple[CommandReport, float, float]:
        base = self.controller.target
        removed = removed_deg = 0.0
        cfg = self.config.impedance
        scale = self.controller.stiffness_scale
        k, kr = cfg.translational_stiffness * scale, cfg.rotational_stiffness * scale
        P = self.probe_pose()
        if self.config.anti_windup and k > 0:
            p = P[:3, 3]
            lead = base[:3, 3] - p
            n, lim = float(np.linalg.norm(lead)), cfg.safe_force_n / k
            if n > lim:
                base[:3, 3] = p + lead * (lim / n)
                removed = n - lim
        if self.config.anti_windup and kr > 0:
            # The orientation likewise: no more lead than the capped spring torque hides
            # (K_r sin(th/2) = tau_bar: ~4.6 deg), so a blocked probe (a joint limit, the
            # housing on the skin) does not let the target run away -- it drifted up to 130 deg
            # -- and swing the arm toward it once it frees.
            lim = 2.0 * math.asin(min(1.0, cfg.safe_torque_nm / kr))
            base[:3, :3], turned = bound_rotation(P[:3, :3], base[:3, :3], lim)
            removed_deg = math.degrees(turned)
        return self.set_equilibrium(apply_action(base, act, self.config.actions)), removed, removed_deg

    def execute_action(self, action: "Action | str | int", period_s: float = 0.667) -> ActionLog:
        """Shift the equilibrium target by one ``action`` in the probe frame and run one period.

        The step is applied to the current *target* (so repeated "down" actions build up force
        against the skin until f_bar caps it). With ``anti_windup`` the target is first pulled
        back to within ``f_bar / K_t`` of the probe, so the target never hides more than the
        capped force. Returns the period's force trace (every ``log_every_ticks`` ticks).
        """
        act = get_action(action)
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be a positive finite number of seconds, got {period_s!r}")
        rep, removed, removed_deg = self._begin(act)
        n_ticks = max(1, int(round(period_s / self.dt)))
        every = self.config.log_every_ticks
        ts, fs = [], []
        done = 0
        while done < n_ticks:
            chunk = min(every, n_ticks - done)
            self.step(chunk)
            done += chunk
            ts.append(self.time)
            fs.append(self.contact_force())
        return ActionLog(act, rep, np.array(ts), np.array(fs), self.probe_pose(), removed, removed_deg)
