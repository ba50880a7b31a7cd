"""The Panda's rigid-body model for control, in Pinocchio, from the simulator's own URDF.

All quantities are in the robot base frame ``world`` (the Panda's ``panda_link0``): poses as
4×4 transforms (m), Jacobians ``[v; ω]`` of the probe face (LOCAL_WORLD_ALIGNED: the face's
linear velocity and the angular velocity, both in world axes), joint-space terms in N·m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ultradp.geometry import so3_log
from ultradp.robot_description import JOINT_ARMATURE, PROBE_FACE_FRAME, scanning_robot_urdf

# A comfortable configuration with the flange pointing down, used as the IK seed and the
# null-space rest posture (rad).
READY_Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785398])


class IKError(RuntimeError):
    """Inverse kinematics did not reach the target within tolerance and joint limits."""


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    iterations: int


class RobotModel:
    """Pinocchio model of the Panda with the scanning tool."""

    def __init__(self, urdf: str | None = None):
        """The model of ``urdf`` (default: the simulator's own scanning robot)."""
        self.model = pin.buildModelFromXML(urdf or scanning_robot_urdf())
        self.model.armature[:] = JOINT_ARMATURE
        self.data = self.model.createData()
        self.face_id = self.model.getFrameId(PROBE_FACE_FRAME)
        self.nq = self.model.nq
        self.q_lower = self.model.lowerPositionLimit.copy()
        self.q_upper = self.model.upperPositionLimit.copy()
        self.torque_limit = self.model.effortLimit.copy()

    def frame_pose(self, q: np.ndarray, frame: str | int | None = None) -> np.ndarray:
        """World pose (4×4) of a frame (default the probe face) at configuration ``q``."""
        fid = self.face_id if frame is None else (frame if isinstance(frame, int) else self.model.getFrameId(frame))
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[fid].homogeneous.copy()

    def kinematics(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Everything the 1 kHz controller needs in one pass: the probe-face pose (4×4), its
        Jacobian (6×7, ``[v; ω]`` in world axes) and C(q, q̇)q̇ + g(q) (N·m)."""
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, q, dq)
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacement(m, d, self.face_id)
        J = pin.getFrameJacobian(m, d, self.face_id, pin.LOCAL_WORLD_ALIGNED)
        nle = pin.nonLinearEffects(m, d, q, dq)
        return d.oMf[self.face_id].homogeneous, J, nle

    def face_jacobian(self, q: np.ndarray) -> np.ndarray:
        """6×7 Jacobian of the probe face, ``[v; ω]`` in world axes."""
        return pin.computeFrameJacobian(self.model, self.data, q, self.face_id, pin.LOCAL_WORLD_ALIGNED).copy()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia M(q) including the drives' armature (kg·m²)."""
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def nonlinear_effects(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """C(q, q̇)q̇ + g(q) (N·m)."""
        return pin.nonLinearEffects(self.model, self.data, q, v).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q) (N·m)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def coriolis_matrix(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """C(q, q̇) such that C·q̇ is the Coriolis and centrifugal torque (N·m)."""
        return pin.computeCoriolisMatrix(self.model, self.data, q, v).copy()

    def inverse_kinematics(
        self,
        target: np.ndarray,
        q0: np.ndarray | None = None,
        tol_m: float = 1e-5,
        tol_rad: float = 1e-4,
        max_iterations: int = 300,
    ) -> IKResult:
        """Joint configuration putting the probe face at ``target`` (4×4, world).

        Damped least squares on the face error, with a null-space pull toward ``READY_Q``
        and joint limits enforced; raises :class:`IKError` if it does not converge."""
        q = np.array(READY_Q if q0 is None else q0, dtype=float)
        R_t, p_t = target[:3, :3], target[:3, 3]
        margin = 1e-3
        for iteration in range(max_iterations):
            T = self.frame_pose(q)
            e_p = p_t - T[:3, 3]
            e_r = T[:3, :3] @ so3_log(np.ascontiguousarray(T[:3, :3].T @ R_t))
            if np.linalg.norm(e_p) < tol_m and np.linalg.norm(e_r) < tol_rad:
                return IKResult(q, float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r)), iteration)
            J = self.face_jacobian(q)
            error = np.concatenate([e_p, e_r])
            JJt = J @ J.T + 1e-6 * np.eye(6)
            J_pinv = J.T @ np.linalg.inv(JJt)
            dq = J_pinv @ error + 0.1 * (np.eye(self.nq) - J_pinv @ J) @ (READY_Q - q)
            q = np.clip(q + dq, self.q_lower + margin, self.q_upper - margin)
        raise IKError(
            f"IK did not converge: position error {np.linalg.norm(e_p) * 1000:.2f} mm, "
            f"rotation error {np.degrees(np.linalg.norm(e_r)):.2f}° after {max_iterations} iterations"
        )
