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
spring torque at ``safe_torque_nm``. Damping stays that of the nominal stiffness.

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
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dgesv

from ultrahit.robot.arm import PANDA_READY_Q, PANDA_TORQUE_LIMITS
from ultrahit.robot.kinematics import PandaModel

_LWA = pin.LOCAL_WORLD_ALIGNED
_compute_all_terms = pin.computeAllTerms
_update_frame_placement = pin.updateFramePlacement
_get_frame_jacobian = pin.getFrameJacobian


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
    add_gravity: bool = True  #: True in simulation; the real robot compensates gravity itself

    def __post_init__(self) -> None:
        for name in ("translational_stiffness", "rotational_stiffness", "nullspace_stiffness",
                     "translational_damping_ratio", "rotational_damping_ratio"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ImpedanceConfig.{name} must be a finite number >= 0, got {v!r}")
        for name in ("safe_force_n", "safe_torque_nm", "max_torque_rate_nm"):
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


def slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation from ``q0`` toward ``q1`` by fraction ``t`` (shortest arc)."""
    d = float(q0 @ q1)
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9999995:  # nearly equal: the linear blend is exact to rounding
        out = q0 + t * (q1 - q0)
    else:
        th = math.acos(d)
        s = math.sin(th)
        out = (math.sin((1 - t) * th) / s) * q0 + (math.sin(t * th) / s) * q1
    return out / math.sqrt(float(out @ out))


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

    ``compute`` runs once per 1 kHz tick, so its 3- and 6-vector algebra is done on Python
    floats: on small arrays one numpy call costs more than the arithmetic it saves.
    """

    def __init__(self, kin: PandaModel, config: ImpedanceConfig | None = None, period_s: float = 0.001) -> None:
        if not (isinstance(period_s, (int, float)) and 0 < period_s <= 0.01):
            raise ValueError(f"control period must be in (0, 0.01] s, got {period_s!r}")
        self.kin = kin
        self._pin = (kin.model, kin.data, kin.tip)
        self.config = config or ImpedanceConfig()
        self.period_s = float(period_s)
        # franka_ros' constants are per 1 ms tick; keep their time constant and rate at any period.
        ticks = self.period_s / 0.001
        self._alpha = 1.0 - (1.0 - self.config.filter_factor) ** ticks
        self._rate = self.config.max_torque_rate_nm * ticks
        self._limits_l = PANDA_TORQUE_LIMITS.tolist()
        self._scale_target = 1.0
        self._scale = 1.0
        self._F = np.zeros(6)
        self.force_limited = False  #: True when the last tick capped the spring force at f_bar
        self.reset(PANDA_READY_Q)  # a valid state before the owner's first reset

    # ---- state -------------------------------------------------------------------------
    def reset(self, q: np.ndarray, T_equilibrium: np.ndarray | None = None) -> None:
        """Restart at joint state ``q``: equilibrium = ``T_equilibrium`` (default: FK(q)),
        null-space posture = ``q``, torque history cleared, stiffness scale kept."""
        q = self.kin.check_q(q)
        T = self.kin.tip_pose(q) if T_equilibrium is None else np.asarray(T_equilibrium, dtype=float)
        self._set_desired(T[:3, 3], quat_from_matrix(T[:3, :3]))
        self._p_t, self._q_t = list(self._p_d), self._q_d
        self._pos_settled = self._rot_settled = True
        self._tau_prev_l = [0.0] * 7
        self._scale = self._scale_target
        self._update_gains()
        self.set_nullspace_posture(q)
        self._H = T.copy()

    def _set_desired(self, p: Sequence[float], quat: Sequence[float]) -> None:
        self._p_d = [float(x) for x in p]
        self._q_d = tuple(float(x) for x in quat)
        self._R_d = tuple(matrix_from_quat(np.array(self._q_d)).ravel().tolist())

    def _update_gains(self) -> None:
        c, s = self.config, self._scale
        self._kt, self._kr, self._kn = (s * c.translational_stiffness, s * c.rotational_stiffness,
                                        s * c.nullspace_stiffness)
        self._d_t = 2.0 * c.translational_damping_ratio * math.sqrt(self._kt)
        self._d_r = 2.0 * c.rotational_damping_ratio * math.sqrt(self._kr)
        self._dn = 2.0 * math.sqrt(self._kn)

    def set_target(self, T: np.ndarray) -> None:
        """New equilibrium target (4x4 world, ``probe_tip``); the equilibrium follows it through
        the per-tick low-pass filter. Validation is the caller's job (see ``SimRobot``)."""
        T = np.asarray(T, dtype=float)
        q = quat_from_matrix(T[:3, :3])
        if float(q @ np.array(self._q_d)) < 0:  # same hemisphere as the equilibrium: shortest slerp
            q = -q
        q_t = tuple(q.tolist())
        # Only the parts that changed are filtered (translation actions leave the rotation be).
        p_t = [float(x) for x in T[:3, 3]]
        self._pos_settled = p_t == self._p_d
        self._rot_settled = q_t == self._q_d
        self._p_t, self._q_t = p_t, q_t

    def snap_to_target(self) -> None:
        """Make the filtered equilibrium equal the target at once (no 0.2 s ramp)."""
        self._set_desired(self._p_t, self._q_t)
        self._pos_settled = self._rot_settled = True

    def set_nullspace_posture(self, q: np.ndarray) -> None:
        """Joint posture the null-space spring pulls toward."""
        self._q_null = self.kin.check_q(q).copy()
        self._q_null_l = self._q_null.tolist()

    def set_stiffness_scale(self, scale: float, immediate: bool = False) -> None:
        """Scale all stiffnesses (and damping as sqrt) by ``scale`` in [0, 1].

        Filtered like franka_ros' stiffness unless ``immediate``. An emergency stop holds the
        pose with a reduced scale; 1.0 restores the configured gains.
        """
        if not (isinstance(scale, (int, float)) and 0.0 <= scale <= 1.0):
            raise ValueError(f"stiffness scale must be a number in [0, 1], got {scale!r}")
        self._scale_target = float(scale)
        if immediate:
            self._scale = float(scale)
            self._update_gains()

    @property
    def stiffness_scale(self) -> float:
        """Current (filtered) stiffness scale."""
        return self._scale

    @property
    def equilibrium(self) -> np.ndarray:
        """Current filtered equilibrium pose (4x4 world)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.reshape(self._R_d, (3, 3)), self._p_d
        return T

    @property
    def target(self) -> np.ndarray:
        """Equilibrium target pose (4x4 world)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = matrix_from_quat(np.array(self._q_t)), self._p_t
        return T

    @property
    def pose(self) -> np.ndarray:
        """Tip pose (4x4 world) measured at the last ``compute`` (Pinocchio FK)."""
        return np.array(self._H)

    @property
    def wrench(self) -> np.ndarray:
        """Cartesian wrench commanded at the last tick (world axes, at the tip), N and N m."""
        return self._F.copy()

    # ---- control law -------------------------------------------------------------------
    @property
    def settled(self) -> bool:
        """True when the filtered equilibrium has reached its target."""
        return self._pos_settled and self._rot_settled

    def _filter(self) -> None:
        # franka_ros: x_d <- a x_target + (1 - a) x_d, q_d <- slerp(q_d, q_target, a), K likewise.
        # Runs every tick while the probe moves, hence plain floats (numpy would cost ~10x).
        a = self._alpha
        if self._scale != self._scale_target:
            self._scale += a * (self._scale_target - self._scale)
            if abs(self._scale - self._scale_target) < 1e-9:
                self._scale = self._scale_target
            self._update_gains()
        if not self._pos_settled:
            pd, pt = self._p_d, self._p_t
            px, py, pz = pd[0] + a * (pt[0] - pd[0]), pd[1] + a * (pt[1] - pd[1]), pd[2] + a * (pt[2] - pd[2])
            # Within 0.1 um: stop filtering, the rest is far below what the physics resolves.
            if max(abs(pt[0] - px), abs(pt[1] - py), abs(pt[2] - pz)) < 1e-7:
                self._p_d, self._pos_settled = list(pt), True
            else:
                self._p_d = [px, py, pz]
        if not self._rot_settled:
            w0, x0, y0, z0 = self._q_d
            w1, x1, y1, z1 = self._q_t
            dot = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1
            if dot < 0.0:
                w1, x1, y1, z1, dot = -w1, -x1, -y1, -z1, -dot
            if dot > 1.0 - 5e-15:  # within ~1e-7 rad
                w, x, y, z = w1, x1, y1, z1
                self._rot_settled = True
            else:
                if dot > 0.9999995:  # nearly equal: the linear blend is exact to rounding
                    c0, c1 = 1.0 - a, a
                else:
                    th = math.acos(dot)
                    s = math.sin(th)
                    c0, c1 = math.sin((1.0 - a) * th) / s, math.sin(a * th) / s
                w, x, y, z = c0 * w0 + c1 * w1, c0 * x0 + c1 * x1, c0 * y0 + c1 * y1, c0 * z0 + c1 * z1
                n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
                w, x, y, z = w * n, x * n, y * n, z * n
            self._q_d = (w, x, y, z)
            self._R_d = (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))

    def compute(self, q: np.ndarray, dq: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Joint torques (7,) for joint state ``q``, ``dq`` (one control tick).

        With ``out`` (a writable (7,) array, e.g. MuJoCo's ``data.ctrl``) the torques are
        written there and ``out`` is returned.
        """
        if not (self._pos_settled and self._rot_settled) or self._scale != self._scale_target:
            self._filter()
        cfg = self.config
        model, data, tip = self._pin
        _compute_all_terms(model, data, q, dq)  # FK, Jacobians, M, C dq + g and g in one pass
        H = _update_frame_placement(model, data, tip).homogeneous
        self._H = H
        J = _get_frame_jacobian(model, data, tip, _LWA)
        (r00, r01, r02, px), (r10, r11, r12, py), (r20, r21, r22, pz), _ = H.tolist()
        Jl = J.tolist()
        ql, dql = q.tolist(), dq.tolist()
        d0, d1, d2, d3, d4, d5, d6 = dql
        v0, v1, v2, w0, w1, w2 = [j[0] * d0 + j[1] * d1 + j[2] * d2 + j[3] * d3 + j[4] * d4 + j[5] * d5
                                  + j[6] * d6 for j in Jl]  # xdot = J qdot
        # Translational spring -K x~, capped at f_bar: the paper's k = f_bar / |x~|.
        kt = self._kt
        pd = self._p_d
        fx, fy, fz = kt * (pd[0] - px), kt * (pd[1] - py), kt * (pd[2] - pz)
        n2 = fx * fx + fy * fy + fz * fz
        fb = cfg.safe_force_n
        self.force_limited = n2 > fb * fb
        if self.force_limited:
            s = fb / math.sqrt(n2)
            fx, fy, fz = fx * s, fy * s, fz * s
        # franka_ros orientation error -sin(th/2) axis, from S = R_d R^T (see orientation_error).
        a00, a01, a02, a10, a11, a12, a20, a21, a22 = self._R_d
        c = 1.0 + (a00 * r00 + a01 * r01 + a02 * r02) + (a10 * r10 + a11 * r11 + a12 * r12) \
            + (a20 * r20 + a21 * r21 + a22 * r22)
        if c > 1e-2:
            k = 0.5 * self._kr / math.sqrt(c)  # -K_r * (-0.5 / sqrt(c)) * vee(S - S^T)
            mx = k * ((a20 * r10 + a21 * r11 + a22 * r12) - (a10 * r20 + a11 * r21 + a12 * r22))
            my = k * ((a00 * r20 + a01 * r21 + a02 * r22) - (a20 * r00 + a21 * r01 + a22 * r02))
            mz = k * ((a10 * r00 + a11 * r01 + a12 * r02) - (a00 * r10 + a01 * r11 + a02 * r12))
        else:  # beyond ~174 deg: the robust quaternion route
            e = orientation_error(H[:3, :3], np.reshape(self._R_d, (3, 3)))
            mx, my, mz = (-self._kr * float(x) for x in e)
        n2 = mx * mx + my * my + mz * mz
        tb = cfg.safe_torque_nm
        if n2 > tb * tb:
            s = tb / math.sqrt(n2)
            mx, my, mz = mx * s, my * s, mz * s
        dt, dr = self._d_t, self._d_r
        F = self._F
        F[:] = (fx - dt * v0, fy - dt * v1, fz - dt * v2, mx - dr * w0, my - dr * w1, mz - dr * w2)
        tq = (F @ J).tolist()  # J^T F
        # Null space: (I - J^T J^+T) = sum n n^T over an orthonormal basis of null(J) -- one
        # vector n at full rank -- so the projected posture torque is n (n . tau0) with
        # tau0 = K_n (q_n - q) - D_n qdot.
        nl, gl = data.nle.tolist(), data.g.tolist()
        kn, dn, qn = self._kn, self._dn, self._q_null_l
        basis = self._null_basis(J)
        for nv in basis:
            sn = 0.0
            for i in range(7):
                sn += nv[i] * (kn * (qn[i] - ql[i]) - dn * dql[i])
            for i in range(7):
                tq[i] += nv[i] * sn
        r = self._rate
        prev, lim = self._tau_prev_l, self._limits_l
        add_g = cfg.add_gravity
        res = [0.0] * 7
        for i in range(7):
            # J^T F + null-space term + C qdot (= nle - g); franka_ros saturateTorqueRate on this
            # commanded torque (gravity excluded); + g in simulation; the joint torque limits.
            gi = gl[i]
            dlt = tq[i] + nl[i] - gi - prev[i]
            if dlt > r:
                dlt = r
            elif dlt < -r:
                dlt = -r
            p = prev[i] + dlt
            prev[i] = p
            o = p + gi if add_g else p
            m = lim[i]
            res[i] = m if o > m else (-m if o < -m else o)
        if out is None:
            return np.array(res)
        out[:] = res
        return out

    def _null_basis(self, J: np.ndarray) -> list[list[float]]:
        """Orthonormal basis (as float lists) of the null space of the 6x7 ``J``.

        At full rank the null space is one vector ``n ∝ [-A^-1 b, 1]`` (``A`` = first six
        columns, ``b`` = seventh), one 6x6 LAPACK solve. If ``A`` is singular or ill-conditioned,
        the SVD; at a singularity of ``J`` (rank < 6) the basis has several vectors, and
        ``sum n n^T`` is still exactly ``I - J^+ J``.
        """
        _, _, x, info = dgesv(J[:, :6], J[:, 6])
        if info == 0:
            xl = x.tolist()
            s2 = 1.0
            for v in xl:
                s2 += v * v
            if s2 < 1e12:
                inv = 1.0 / math.sqrt(s2)
                return [[-v * inv for v in xl] + [inv]]
        _, sv, vt = np.linalg.svd(J)
        rank = int(np.sum(sv > sv[0] * 1e-10)) if sv[0] > 0 else 0
        return vt[rank:].tolist()
