"""One 1 kHz tick of the Cartesian impedance law, compiled with numba.

:class:`~ultrahit.robot.controller.CartesianImpedanceController` gets ``J``, ``C qdot + g`` and
``g`` from Pinocchio every tick and hands them, with its whole state in one float vector
``S``, to :func:`impedance_tick`. Written in Python, the ~500 floating-point operations of the law
cost ~45 us a tick on one core -- as much as the MuJoCo step itself; compiled they cost ~1 us,
which is what lets a full scan run faster than 10x real time. The law itself (and why it has
this form) is documented in :mod:`ultrahit.robot.controller`.

The state vector's layout is given by the offsets below; only the controller writes it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# ---- layout of the state vector S ----------------------------------------------------------
KT, KR, KN = 0, 1, 2  #: nominal translational / rotational / null-space stiffness
ZT, ZR = 3, 4  #: translational / rotational damping ratio (null space: 1)
FBAR, TBAR = 5, 6  #: cap on |K_t x~| (N) and on |K_r x~_rot| (N m)
RATE, ALPHA, ADD_G = 7, 8, 9  #: torque rate per tick, filter factor per tick, 1.0 = add g
SCALE, SCALE_T = 10, 11  #: filtered stiffness scale and its target
POS_SET, ROT_SET = 12, 13  #: 1.0 when the filtered equilibrium reached its target
FORCE_LIM = 14  #: 1.0 when the last tick capped the spring force at f_bar
PD, QD, PT, QT = 15, 18, 22, 25  #: equilibrium p (3), q (w,x,y,z); target p, q
RD = 29  #: equilibrium rotation matrix, row-major (9)
QN = 38  #: null-space posture (7)
PREV = 45  #: last commanded torque without gravity (7)
LIM = 52  #: joint torque limits (7)
WRENCH = 59  #: last commanded Cartesian wrench, world axes at the tip (6)
VMAX = 65  #: most the filtered equilibrium position moves in one tick (m); inf: no limit
SIZE = 66


@njit(cache=True, nogil=True)
def _rotation_from_quat(S: np.ndarray) -> None:
    w, x, y, z = S[QD], S[QD + 1], S[QD + 2], S[QD + 3]
    S[RD + 0] = 1 - 2 * (y * y + z * z)
    S[RD + 1] = 2 * (x * y - w * z)
    S[RD + 2] = 2 * (x * z + w * y)
    S[RD + 3] = 2 * (x * y + w * z)
    S[RD + 4] = 1 - 2 * (x * x + z * z)
    S[RD + 5] = 2 * (y * z - w * x)
    S[RD + 6] = 2 * (x * z - w * y)
    S[RD + 7] = 2 * (y * z + w * x)
    S[RD + 8] = 1 - 2 * (x * x + y * y)


@njit(cache=True, nogil=True)
def _filter(S: np.ndarray) -> None:
    """franka_ros: x_d <- a x_t + (1 - a) x_d, q_d <- slerp(q_d, q_t, a), stiffness likewise."""
    a = S[ALPHA]
    if S[SCALE] != S[SCALE_T]:
        S[SCALE] += a * (S[SCALE_T] - S[SCALE])
        if abs(S[SCALE] - S[SCALE_T]) < 1e-9:
            S[SCALE] = S[SCALE_T]
    if S[POS_SET] == 0.0:
        # The filter's step, shortened to VMAX: a far target (a direct equilibrium step of
        # centimetres) is approached at a bounded speed, so the probe never meets the skin with
        # more momentum than the force limit allows for (1 mm actions move at ~5 mm/s, unbounded).
        dx, dy, dz = a * (S[PT] - S[PD]), a * (S[PT + 1] - S[PD + 1]), a * (S[PT + 2] - S[PD + 2])
        n2 = dx * dx + dy * dy + dz * dz
        vm = S[VMAX]
        if n2 > vm * vm:
            sc = vm / math.sqrt(n2)
            dx, dy, dz = dx * sc, dy * sc, dz * sc
        S[PD] += dx
        S[PD + 1] += dy
        S[PD + 2] += dz
        err = 0.0
        for i in range(3):
            err = max(err, abs(S[PT + i] - S[PD + i]))
        # Within 0.1 um: stop filtering, the rest is far below what the physics resolves.
        if err < 1e-7:
            for i in range(3):
                S[PD + i] = S[PT + i]
            S[POS_SET] = 1.0
    if S[ROT_SET] == 0.0:
        w0, x0, y0, z0 = S[QD], S[QD + 1], S[QD + 2], S[QD + 3]
        w1, x1, y1, z1 = S[QT], S[QT + 1], S[QT + 2], S[QT + 3]
        dot = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1
        if dot < 0.0:
            w1, x1, y1, z1, dot = -w1, -x1, -y1, -z1, -dot
        if dot > 1.0 - 5e-15:  # within ~1e-7 rad
            w, x, y, z = w1, x1, y1, z1
            S[ROT_SET] = 1.0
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
        S[QD], S[QD + 1], S[QD + 2], S[QD + 3] = w, x, y, z
        _rotation_from_quat(S)


@njit(cache=True, nogil=True)
def _rotation_vector_part(M: np.ndarray) -> tuple[float, float, float]:
    """Vector part (x, y, z) of the unit quaternion of rotation ``M`` with w >= 0 (Shepperd)."""
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s
    elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
        s = 2.0 * math.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2])
        w, x, y, z = (M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s
    elif M[1, 1] > M[2, 2]:
        s = 2.0 * math.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2])
        w, x, y, z = (M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1])
        w, x, y, z = (M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0:
        n = -n
    return x / n, y / n, z / n


@njit(cache=True, nogil=True)
def _nullspace_torque(J: np.ndarray, tau0: np.ndarray, out: np.ndarray) -> None:
    """``out += (I - J^+ J) tau0`` (= franka_ros' ``I - J^T J^{+T}``, J^+ the pseudo-inverse).

    Well conditioned, ``J^+ J = J^T (J J^T)^-1 J``: one 6x6 Cholesky solve (~1 us). Forming
    ``J J^T`` squares J's condition number, so once a pivot falls below 1e-4 of the largest
    diagonal entry (cond(J) of the order of 100; in the scan workspace it is ~12) the SVD takes
    over (~14 us), where ``I - J^+ J`` is the sum of ``n n^T`` over the right singular vectors
    of the zero singular values (below 1e-10 of the largest): the projection stays accurate to
    ~1e-10 up to the singularity.
    """
    A = np.empty((6, 6))
    y = np.empty(6)
    for r in range(6):
        s = 0.0
        for c in range(7):
            s += J[r, c] * tau0[c]
        y[r] = s
        for k in range(r + 1):
            s = 0.0
            for c in range(7):
                s += J[r, c] * J[k, c]
            A[r, k] = s
    big = 0.0
    for r in range(6):
        big = max(big, A[r, r])
    ok = big > 0.0
    if ok:
        for j in range(6):  # A = L L^T in place (lower triangle)
            s = A[j, j]
            for k in range(j):
                s -= A[j, k] * A[j, k]
            if s <= 1e-4 * big:
                ok = False
                break
            d = math.sqrt(s)
            A[j, j] = d
            for i in range(j + 1, 6):
                t = A[i, j]
                for k in range(j):
                    t -= A[i, k] * A[j, k]
                A[i, j] = t / d
    if ok:
        for i in range(6):  # L z = y, then L^T x = z
            t = y[i]
            for k in range(i):
                t -= A[i, k] * y[k]
            y[i] = t / A[i, i]
        for i in range(5, -1, -1):
            t = y[i]
            for k in range(i + 1, 6):
                t -= A[k, i] * y[k]
            y[i] = t / A[i, i]
        for c in range(7):
            s = tau0[c]
            for r in range(6):
                s -= J[r, c] * y[r]
            out[c] += s
        return
    _, sv, vt = np.linalg.svd(J)  # full_matrices: vt is 7x7
    rank = 0
    for s in sv:
        if s > sv[0] * 1e-10:
            rank += 1
    for n in range(rank, 7):
        p = 0.0
        for c in range(7):
            p += vt[n, c] * tau0[c]
        for c in range(7):
            out[c] += vt[n, c] * p


@njit(cache=True, nogil=True)
def impedance_tick(H: np.ndarray, J: np.ndarray, q: np.ndarray, dq: np.ndarray, nle: np.ndarray,
                   g: np.ndarray, S: np.ndarray, out: np.ndarray) -> None:
    """Joint torques (into ``out``, 7) of one control tick.

    ``H`` (4x4) and ``J`` (6x7, LOCAL_WORLD_ALIGNED) are the tip pose and Jacobian at ``q``;
    ``nle = C qdot + g`` and ``g`` from Pinocchio. Advances the equilibrium filter and the
    torque-rate history held in ``S`` and records the commanded wrench there.
    """
    if S[POS_SET] == 0.0 or S[ROT_SET] == 0.0 or S[SCALE] != S[SCALE_T]:
        _filter(S)
    scale = S[SCALE]
    kt, kr, kn = scale * S[KT], scale * S[KR], scale * S[KN]
    d_t, d_r, d_n = 2.0 * S[ZT] * math.sqrt(kt), 2.0 * S[ZR] * math.sqrt(kr), 2.0 * math.sqrt(kn)
    xd = np.zeros(6)  # xdot = J qdot
    for r in range(6):
        s = 0.0
        for c in range(7):
            s += J[r, c] * dq[c]
        xd[r] = s
    # Translational spring -K x~, capped at f_bar: the paper's k = f_bar / |x~|.
    fx, fy, fz = kt * (S[PD] - H[0, 3]), kt * (S[PD + 1] - H[1, 3]), kt * (S[PD + 2] - H[2, 3])
    n2 = fx * fx + fy * fy + fz * fz
    fb = S[FBAR]
    S[FORCE_LIM] = 0.0
    if n2 > fb * fb:
        S[FORCE_LIM] = 1.0
        s = fb / math.sqrt(n2)
        fx, fy, fz = fx * s, fy * s, fz * s
    # franka_ros orientation error -sin(th/2) axis of Sm = R_d R^T; the spring is -K_r times it.
    Sm = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Sm[i, j] = S[RD + 3 * i] * H[j, 0] + S[RD + 3 * i + 1] * H[j, 1] + S[RD + 3 * i + 2] * H[j, 2]
    c = 1.0 + Sm[0, 0] + Sm[1, 1] + Sm[2, 2]
    if c > 1e-2:  # w = sqrt(c)/2 > 0.05, i.e. less than ~174 deg: the direct formula is accurate
        k = 0.5 * kr / math.sqrt(c)
        mx, my, mz = k * (Sm[2, 1] - Sm[1, 2]), k * (Sm[0, 2] - Sm[2, 0]), k * (Sm[1, 0] - Sm[0, 1])
    else:  # beyond: the robust quaternion route
        vx, vy, vz = _rotation_vector_part(Sm)
        mx, my, mz = kr * vx, kr * vy, kr * vz
    n2 = mx * mx + my * my + mz * mz
    tb = S[TBAR]
    if n2 > tb * tb:
        s = tb / math.sqrt(n2)
        mx, my, mz = mx * s, my * s, mz * s
    F = (fx - d_t * xd[0], fy - d_t * xd[1], fz - d_t * xd[2],
         mx - d_r * xd[3], my - d_r * xd[4], mz - d_r * xd[5])
    tau = np.zeros(7)
    tau0 = np.empty(7)
    for i in range(6):
        S[WRENCH + i] = F[i]
    for cidx in range(7):
        s = 0.0
        for r in range(6):
            s += J[r, cidx] * F[r]
        tau[cidx] = s  # J^T F
        tau0[cidx] = kn * (S[QN + cidx] - q[cidx]) - d_n * dq[cidx]
    _nullspace_torque(J, tau0, tau)
    rate = S[RATE]
    add_g = S[ADD_G] != 0.0
    for i in range(7):
        # J^T F + null-space term + C qdot (= nle - g); franka_ros saturateTorqueRate on this
        # commanded torque (gravity excluded); + g in simulation; the joint torque limits.
        gi = g[i]
        dlt = tau[i] + nle[i] - gi - S[PREV + i]
        if dlt > rate:
            dlt = rate
        elif dlt < -rate:
            dlt = -rate
        p = S[PREV + i] + dlt
        S[PREV + i] = p
        o = p + gi if add_g else p
        m = S[LIM + i]
        out[i] = m if o > m else (-m if o < -m else o)
