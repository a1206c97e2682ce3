"""Pinocchio model of the Panda + probe: forward kinematics, dynamics terms and CLIK inverse kinematics.

Built from :meth:`ArmDescription.to_urdf`, i.e. from the same data as the MuJoCo scene; the probe
and sensor are fixed links, so Pinocchio appends their inertia to joint 7. The joint armature
is set on the model so ``crba`` matches MuJoCo's mass matrix (which includes armature).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ultrahit.robot.arm import PANDA_READY_Q, ArmDescription, ToolConfig, arm_description

#: Pinocchio frame at the centre of the transducer face (probe frame of ARCHITECTURE.md).
TIP_FRAME = "probe_tip"


@dataclass(frozen=True)
class IKConfig:
    """Closed-loop inverse kinematics (damped least squares on the SE(3) log error)."""

    max_iters: int = 400
    tol_pos_m: float = 1e-6
    tol_rot_rad: float = 1e-6
    damping: float = 1e-4  #: Levenberg-Marquardt damping of J J^T (rad^2 / m^2 scale)
    step: float = 1.0  #: fraction of the Gauss-Newton step taken per iteration
    limit_margin_rad: float = 0.05  #: keep this far from the joint limits
    nullspace_gain: float = 0.1  #: pull toward the seed posture in the null space, per iteration


class PandaModel:
    """Pinocchio model and data of the arm with the ultrasound tool."""

    def __init__(self, tool: ToolConfig | None = None, armature: float = 0.1,
                 description: ArmDescription | None = None) -> None:
        self.arm = description or arm_description(tool or ToolConfig())
        self.model = pin.buildModelFromXML(self.arm.to_urdf())
        if self.model.nq != 7:
            raise RuntimeError(f"expected 7 joints in the Panda model, got {self.model.nq}")
        self.model.armature[:] = armature
        self.data = self.model.createData()
        self.tip = self.model.getFrameId(TIP_FRAME)
        self.lower = np.array(self.model.lowerPositionLimit)
        self.upper = np.array(self.model.upperPositionLimit)

    def check_q(self, q: np.ndarray) -> np.ndarray:
        """Return ``q`` as a float (7,) array; raise ValueError if malformed or non-finite."""
        q = np.asarray(q, dtype=float)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"joint vector must be 7 finite values (rad), got {q!r}")
        return q

    def tip_pose(self, q: np.ndarray) -> np.ndarray:
        """World pose (4x4) of ``probe_tip`` at joint configuration ``q``."""
        pin.framesForwardKinematics(self.model, self.data, self.check_q(q))
        return self.data.oMf[self.tip].homogeneous.copy()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia M(q) including armature (symmetrised; ``crba`` fills one triangle)."""
        M = pin.crba(self.model, self.data, self.check_q(q))
        return np.triu(M) + np.triu(M, 1).T

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Generalised gravity torque g(q), N m."""
        return pin.computeGeneralizedGravity(self.model, self.data, self.check_q(q)).copy()

    def nonlinear_effects(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, dq) dq + g(q), N m."""
        return pin.nonLinearEffects(self.model, self.data, self.check_q(q), self.check_q(dq)).copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """6x7 tip Jacobian in LOCAL_WORLD_ALIGNED (linear rows first, world axes)."""
        return pin.computeFrameJacobian(self.model, self.data, self.check_q(q), self.tip,
                                        pin.LOCAL_WORLD_ALIGNED).copy()

    def solve_ik(self, T_target: np.ndarray, q_seed: np.ndarray | None = None,
                 config: IKConfig | None = None) -> tuple[np.ndarray, float, float]:
        """Joint configuration putting ``probe_tip`` at ``T_target`` (4x4 world).

        Damped least squares on ``log6(T(q)^-1 T_target)`` in the tip frame, clamped inside
        the joint limits (by ``limit_margin_rad``), with a null-space pull toward ``q_seed``
        (default Franka "ready") so the redundant elbow stays in a familiar posture. Returns
        ``(q, position_error_m, rotation_error_rad)``; raises ValueError when the pose is not
        reached within tolerance (unreachable or outside the joint limits).
        """
        cfg = config or IKConfig()
        T_target = np.asarray(T_target, dtype=float)
        oMdes = pin.SE3(T_target[:3, :3], T_target[:3, 3])
        seed = self.check_q(PANDA_READY_Q if q_seed is None else q_seed)
        lo, hi = self.lower + cfg.limit_margin_rad, self.upper - cfg.limit_margin_rad
        best: tuple[float, np.ndarray, float, float] | None = None
        # Extra starts rescue seeds in a bad branch: "ready", and "ready" turned to face the target.
        facing = PANDA_READY_Q.copy()
        facing[0] = float(np.arctan2(T_target[1, 3], T_target[0, 3]))
        # Then a few fixed perturbations of "facing" (deterministic) for poses near the limits.
        rng = np.random.default_rng(7)
        extra = [np.clip(facing + rng.normal(0.0, 0.5, 7), lo, hi) for _ in range(6)]
        for start in (seed, PANDA_READY_Q, facing, *extra):
            q = np.clip(start.copy(), lo, hi)
            for _ in range(cfg.max_iters):
                pin.framesForwardKinematics(self.model, self.data, q)
                iMd = self.data.oMf[self.tip].actInv(oMdes)
                err = pin.log6(iMd).vector
                ep, er = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
                if ep < cfg.tol_pos_m and er < cfg.tol_rot_rad:
                    return q, ep, er
                J = pin.computeFrameJacobian(self.model, self.data, q, self.tip, pin.LOCAL)
                J = pin.Jlog6(iMd.inverse()) @ J
                A = J @ J.T + cfg.damping * np.eye(6)
                dq = J.T @ np.linalg.solve(A, err)
                # Exact projector: a damped one would leak the posture pull into the task.
                dq += cfg.nullspace_gain * (np.eye(7) - np.linalg.pinv(J) @ J) @ (seed - q)
                q = np.clip(q + cfg.step * dq, lo, hi)
            pin.framesForwardKinematics(self.model, self.data, q)
            err = pin.log6(self.data.oMf[self.tip].actInv(oMdes)).vector
            ep, er = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
            if best is None or ep + 0.1 * er < best[0]:
                best = (ep + 0.1 * er, q, ep, er)
        assert best is not None
        raise ValueError(
            f"IK failed: probe pose not reachable inside the Panda joint limits (best residual "
            f"{best[2] * 1e3:.2f} mm, {np.degrees(best[3]):.2f} deg)"
        )
