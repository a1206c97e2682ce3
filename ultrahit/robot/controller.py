"""Cartesian impedance controller of the paper ("Robot Control Algorithm"), franka_ros style.

Per 1 kHz tick::

    tau_d = J^T (-K x~ - D xdot) + (I - J^T J^{+T}) (K_n (q_n - q) - D_n qdot) + C qdot
    tau   = saturate_rate(tau_d) (+ g in simulation)

with ``x~ = x - x_d`` (position error and the franka_ros quaternion orientation error),
``D = 2 zeta sqrt(K)`` (franka_ros: zeta = 1), ``J^+ = J^T (J J^T)^-1`` and the null space
pulling the elbow toward ``q_n``.
(The paper's equation writes ``-K_n qdot - D_n q~``; stiffness acts on the joint error and
damping on the joint rate, as in franka_ros -- the other reading is not a spring at all.)

Safety: the paper's error-dependent stiffness ``k = f_bar / |x~|`` above the safe force
(``safe_force_n``, default 10 N) is applied as reference limiting -- the translational spring
force ``|K x~|`` is capped at ``f_bar`` along the error direction, likewise the rotational
spring torque at ``safe_torque_nm``. Damping stays that of the nominal stiffness. The filtered
equilibrium moves at most ``max_equilibrium_speed_m_s``, so the capped spring never throws the
probe at the skin (the limit on the force the patient feels is completed by
:class:`~ultrahit.robot.sim.SimRobot`'s target bounds and force reflex).

As on the real robot (franka_ros ``cartesian_impedance_example_controller``): the commanded
torque (without gravity) changes by at most ``max_torque_rate_nm`` per tick, and the
equilibrium pose and stiffness are low-pass filtered toward their targets by
``filter_factor`` per tick (time constant ~0.2 s). The real robot adds ``g`` itself; a
simulator must add it (``add_gravity``).

Default gains are stiffer than the franka_ros example (200 N/m, 10 N m/rad): with 1 mm / 2 deg
action steps and gel friction of ~0.1 x a few newtons, 200 N/m would lag a step by ~2 mm.
Translation keeps franka_ros' ``D = 2 sqrt(K)``. For rotation that rule (critical damping for
unit inertia) is ~4x overdamped on the Panda wrist, and with the quaternion error's half-angle
gain a 2 deg step took >1.5 s; ``rotational_damping_ratio = 0.35`` (``D = 0.7 sqrt(K)``) with
50 N m/rad completes ~84% of a 2 deg yaw within one 0.667 s decision period without overshoot.
``ImpedanceConfig.franka_ros()`` gives the example's gains and damping exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from ultrahit.robot import control_law as law
from ultrahit.robot.arm import PANDA_READY_Q, PANDA_TORQUE_LIMITS
from ultrahit.robot.kinematics import PandaModel

_LWA = pin.LOCAL_WORLD_ALIGNED
_compute_all_terms = pin.computeAllTerms
_update_frame_placement = pin.updateFramePlacement
_get_frame_jacobian = pin.getFrameJacobian
_impedance_tick = law.impedance_tick


@dataclass(frozen=True)
class ImpedanceConfig:
    """Gains and limits of :class:`CartesianImpedanceController` (SI units)."""

    translational_stiffness: float = 1000.0  #: K_t, N/m (isotropic)
    rotational_stiffness: float = 50.0  #: K_r, N m/rad (isotropic)
    nullspace_stiffness: float = 2.0  #: K_n, N m/rad toward the null-space posture
    #: D = 2 zeta sqrt(K) (franka_ros: zeta = 1, "critical" for unit inertia)
    translational_damping_ratio: float = 1.0
    rotational_damping_ratio: float = 0.35  #: see the module docstring
    safe_force_n: float = 10.0  #: f_bar: cap on |K_t x~| (paper's error-dependent stiffness)
    safe_torque_nm: float = 2.0  #: cap on |K_r x~_rot|
    #: equilibrium/stiffness low-pass per 1 ms (franka_ros); at another control period the
    #: factor and the torque rate are rescaled to the same time constant and N m/s
    filter_factor: float = 0.005
    max_torque_rate_nm: float = 1.0  #: |delta tau| per 1 ms (franka_ros delta_tau_max)
    #: Fastest the filtered equilibrium position moves (m/s; inf: franka_ros' unbounded filter).
    #: A probe that meets the skin at the ~0.16 m/s a capped spring reaches in free space
    #: overshoots f_bar (11.7 N after a 40 mm step); at 0.05 m/s it stays within 0.4 N
    #: (tests/robot/test_force_limit.py). A 1 mm action moves it at ~5 mm/s, far below.
    max_equilibrium_speed_m_s: float = 0.05
    add_gravity: bool = True  #: True in simulation; the real robot compensates gravity itself

    def __post_init__(self) -> None:
        for name in ("translational_stiffness", "rotational_stiffness", "nullspace_stiffness",
                     "translational_damping_ratio", "rotational_damping_ratio"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ImpedanceConfig.{name} must be a finite number >= 0, got {v!r}")
        for name in ("safe_force_n", "safe_torque_nm", "max_torque_rate_nm", "max_equilibrium_speed_m_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and not math.isnan(v)):
                raise ValueError(f"ImpedanceConfig.{name} must be > 0 (inf disables the limit), got {v!r}")
        if not 0.0 < self.filter_factor <= 1.0:
            raise ValueError(f"ImpedanceConfig.filter_factor must be in (0, 1], got {self.filter_factor!r}")

    @classmethod
    def franka_ros(cls, **overrides: float) -> "ImpedanceConfig":
        """The franka_ros example's gains (200 N/m, 10 N m/rad, null space 0.5 N m/rad)."""
        base = cls(translational_stiffness=200.0, rotational_stiffness=10.0, nullspace_stiffness=0.5,
                   rotational_damping_ratio=1.0)
        return replace(base, **overrides)


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method, w >= 0)."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    qa = np.array(q, dtype=float)
    qa /= np.linalg.norm(qa)
    return -qa if qa[0] < 0 else qa


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def orientation_error(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """franka_ros orientation error (world axes): ``-R vec(q^-1 q_d)`` = ``-sin(theta/2) axis``.

    ``axis``/``theta`` rotate the current orientation ``R`` onto the desired ``R_d``; the
    shortest arc is used (quaternion hemisphere flip).
    """
    S = R_d @ R.T  # = R (R^T R_d) R^T: the local error rotation expressed in world axes
    c = 1.0 + S[0, 0] + S[1, 1] + S[2, 2]
    v = np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])
    if c > 1e-2:  # w = sqrt(c)/2 > 0.05, i.e. less than ~174 deg: direct formula is accurate
        return v * (-0.5 / math.sqrt(c))
    q = quat_from_matrix(S)
    return -q[1:]


class CartesianImpedanceController:
    """The paper's impedance law on a :class:`PandaModel` (Pinocchio) at a fixed rate.

    Per tick, Pinocchio evaluates the kinematics and dynamics terms and the compiled
    :func:`~ultrahit.robot.control_law.impedance_tick` applies the law; the controller's state
    (equilibrium, filter, torque history, gains) lives in one float vector shared with it.
    """

    def __init__(self, kin: PandaModel, config: ImpedanceConfig | None = None, period_s: float = 0.001) -> None:
        if not (isinstance(period_s, (int, float)) and 0 < period_s <= 0.01):
            raise ValueError(f"control period must be in (0, 0.01] s, got {period_s!r}")
        self.kin = kin
        self._pin = (kin.model, kin.data, kin.tip)
        # Views into Pinocchio's data, made once: each attribute access builds a new array.
        self._nle, self._g = kin.data.nle, kin.data.g
        self.config = cfg = config or ImpedanceConfig()
        self.period_s = float(period_s)
        S = self._S = np.zeros(law.SIZE)
        S[law.KT], S[law.KR], S[law.KN] = (cfg.translational_stiffness, cfg.rotational_stiffness,
                                           cfg.nullspace_stiffness)
        S[law.ZT], S[law.ZR] = cfg.translational_damping_ratio, cfg.rotational_damping_ratio
        S[law.FBAR], S[law.TBAR] = cfg.safe_force_n, cfg.safe_torque_nm
        # franka_ros' constants are per 1 ms tick; keep their time constant and rate at any period.
        ticks = self.period_s / 0.001
        S[law.ALPHA] = 1.0 - (1.0 - cfg.filter_factor) ** ticks
        S[law.RATE] = cfg.max_torque_rate_nm * ticks
        S[law.VMAX] = cfg.max_equilibrium_speed_m_s * self.period_s
        S[law.ADD_G] = 1.0 if cfg.add_gravity else 0.0
        S[law.LIM:law.LIM + 7] = PANDA_TORQUE_LIMITS
        S[law.SCALE] = S[law.SCALE_T] = 1.0
        self.reset(PANDA_READY_Q)  # a valid state before the owner's first reset

    # ---- state -------------------------------------------------------------------------
    def reset(self, q: np.ndarray, T_equilibrium: np.ndarray | None = None) -> None:
        """Restart at joint state ``q``: equilibrium = ``T_equilibrium`` (default: FK(q)),
        null-space posture = ``q``, torque history cleared, stiffness scale kept."""
        q = self.kin.check_q(q)
        T = self.kin.tip_pose(q) if T_equilibrium is None else np.asarray(T_equilibrium, dtype=float)
        S = self._S
        S[law.PT:law.PT + 3] = T[:3, 3]
        S[law.QT:law.QT + 4] = quat_from_matrix(T[:3, :3])
        self.snap_to_target()
        S[law.PREV:law.PREV + 7] = 0.0
        S[law.SCALE] = S[law.SCALE_T]
        S[law.FORCE_LIM] = 0.0
        S[law.WRENCH:law.WRENCH + 6] = 0.0
        self.set_nullspace_posture(q)
        self._H = T.copy()

    def set_target(self, T: np.ndarray) -> None:
        """New equilibrium target (4x4 world, ``probe_tip``); the equilibrium follows it through
        the per-tick low-pass filter. Validation is the caller's job (see ``SimRobot``)."""
        T = np.asarray(T, dtype=float)
        S = self._S
        q = quat_from_matrix(T[:3, :3])
        if float(q @ S[law.QD:law.QD + 4]) < 0:  # same hemisphere as the equilibrium: shortest slerp
            q = -q
        # Only the parts that changed are filtered (translation actions leave the rotation be).
        S[law.PT:law.PT + 3] = T[:3, 3]
        S[law.QT:law.QT + 4] = q
        S[law.POS_SET] = float(np.array_equal(S[law.PT:law.PT + 3], S[law.PD:law.PD + 3]))
        S[law.ROT_SET] = float(np.array_equal(S[law.QT:law.QT + 4], S[law.QD:law.QD + 4]))

    def snap_to_target(self) -> None:
        """Make the filtered equilibrium equal the target at once (no 0.2 s ramp)."""
        S = self._S
        S[law.PD:law.PD + 3] = S[law.PT:law.PT + 3]
        S[law.QD:law.QD + 4] = S[law.QT:law.QT + 4]
        S[law.RD:law.RD + 9] = matrix_from_quat(S[law.QD:law.QD + 4]).ravel()
        S[law.POS_SET] = S[law.ROT_SET] = 1.0

    def set_nullspace_posture(self, q: np.ndarray) -> None:
        """Joint posture the null-space spring pulls toward."""
        self._S[law.QN:law.QN + 7] = self.kin.check_q(q)

    def set_stiffness_scale(self, scale: float, immediate: bool = False) -> None:
        """Scale all stiffnesses (and damping as sqrt) by ``scale`` in [0, 1].

        Filtered like franka_ros' stiffness unless ``immediate``. An emergency stop holds the
        pose with a reduced scale; 1.0 restores the configured gains.
        """
        if not (isinstance(scale, (int, float)) and 0.0 <= scale <= 1.0):
            raise ValueError(f"stiffness scale must be a number in [0, 1], got {scale!r}")
        self._S[law.SCALE_T] = float(scale)
        if immediate:
            self._S[law.SCALE] = float(scale)

    @property
    def stiffness_scale(self) -> float:
        """Current (filtered) stiffness scale."""
        return float(self._S[law.SCALE])

    @property
    def equilibrium(self) -> np.ndarray:
        """Current filtered equilibrium pose (4x4 world)."""
        S = self._S
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = S[law.RD:law.RD + 9].reshape(3, 3), S[law.PD:law.PD + 3]
        return T

    @property
    def target(self) -> np.ndarray:
        """Equilibrium target pose (4x4 world)."""
        S = self._S
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = matrix_from_quat(S[law.QT:law.QT + 4]), S[law.PT:law.PT + 3]
        return T

    @property
    def pose(self) -> np.ndarray:
        """Tip pose (4x4 world) measured at the last ``compute`` (Pinocchio FK)."""
        return np.array(self._H)

    @property
    def wrench(self) -> np.ndarray:
        """Cartesian wrench commanded at the last tick (world axes, at the tip), N and N m."""
        return self._S[law.WRENCH:law.WRENCH + 6].copy()

    @property
    def force_limited(self) -> bool:
        """True when the last tick capped the spring force at f_bar."""
        return bool(self._S[law.FORCE_LIM])

    @property
    def settled(self) -> bool:
        """True when the filtered equilibrium has reached its target."""
        return bool(self._S[law.POS_SET]) and bool(self._S[law.ROT_SET])

    # ---- control law -------------------------------------------------------------------
    def compute(self, q: np.ndarray, dq: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Joint torques (7,) for joint state ``q``, ``dq`` (float64 arrays; one control tick).

        With ``out`` (a writable float64 (7,) array, e.g. MuJoCo's ``data.ctrl``) the torques
        are written there and ``out`` is returned.
        """
        model, data, tip = self._pin
        _compute_all_terms(model, data, q, dq)  # FK, Jacobians, M, C dq + g and g in one pass
        H = _update_frame_placement(model, data, tip).homogeneous
        self._H = H
        J = _get_frame_jacobian(model, data, tip, _LWA)
        if out is None:
            out = np.empty(7)
        _impedance_tick(H, J, q, dq, self._nle, self._g, self._S, out)
        return out
