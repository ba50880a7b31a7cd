"""Rigid-body helpers: rotations, the 9-D pose vector (docs/control.md), relative poses.

``so3_log`` and ``so3_exp`` are compiled (numba) so the 1 kHz kernels can call them.
Poses are 4×4 homogeneous matrices ``T`` (m) mapping child-frame points into the parent
frame. The 9-D pose vector is position (3) followed by the first two columns of R (6-D
rotation, Zhou et al. 2019).
"""

from __future__ import annotations

import numba
import numpy as np


def rot_x(angle: float) -> np.ndarray:
    """Rotation about x by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Rotation about y by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """Rotation about z by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The 4×4 transform with rotation ``R`` and translation ``p``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    R, p = T[:3, :3], T[:3, 3]
    return transform(R.T, -R.T @ p)


def relative_pose(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``T_a⁻¹ · T_b``: pose b expressed in frame a."""
    return inverse(T_a) @ T_b


def rot6d_from_matrix(R: np.ndarray) -> np.ndarray:
    """The 6-D rotation: the first two columns of ``R``, ``[R[:,0], R[:,1]]`` (of each matrix
    of a stack ``(..., 3, 3)``)."""
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(r6: np.ndarray) -> np.ndarray:
    """Rotation matrix from a 6-D rotation, orthonormalised by Gram–Schmidt."""
    a, b = np.asarray(r6[:3], dtype=float), np.asarray(r6[3:6], dtype=float)
    x = a / np.linalg.norm(a)
    b = b - x * (x @ b)
    y = b / np.linalg.norm(b)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def pose9_from_transform(T: np.ndarray) -> np.ndarray:
    """9-D pose vector (position m, 6-D rotation) of a transform, or ``(..., 9)`` of a stack of
    transforms ``(..., 4, 4)``."""
    return np.concatenate([T[..., :3, 3], rot6d_from_matrix(T[..., :3, :3])], axis=-1)


def transform_from_pose9(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose9_from_transform`."""
    return transform(matrix_from_rot6d(x[3:9]), np.asarray(x[:3], dtype=float))


def rpy_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw)·Ry(pitch)·Rx(roll)), rad."""
    pitch = float(np.arcsin(-np.clip(R[2, 0], -1.0, 1.0)))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    else:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = float(np.arctan2(-R[0, 1], R[1, 1]))
    return roll, pitch, yaw


def look_at_optical(eye: np.ndarray, target: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Rotation of an optical frame (+z forward, +x right, +y down) at ``eye`` looking at
    ``target``, with +x as close as possible to ``right``."""
    z = np.asarray(target, dtype=float) - np.asarray(eye, dtype=float)
    z /= np.linalg.norm(z)
    x = np.asarray(right, dtype=float) - z * (z @ right)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


@numba.njit(cache=True)
def so3_log(R: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """Rotation vector (axis · angle, rad) of a rotation matrix."""
    cos = min(max((R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5, -1.0), 1.0)
    angle = np.arccos(cos)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if np.pi - angle < 1e-6:  # near π: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) * 0.5, 0.0))
        for i in range(3):
            if w[i] < 0.0:
                axis[i] = -axis[i]
        return angle * axis / np.sqrt(axis @ axis)
    return angle / (2.0 * np.sin(angle)) * w


@numba.njit(cache=True)
def so3_exp(w: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """Rotation matrix of a rotation vector (Rodrigues' formula)."""
    angle = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if angle < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(angle) / angle * K + (1.0 - np.cos(angle)) / (angle * angle) * (K @ K)
