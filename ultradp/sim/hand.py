"""A sonographer's hand guiding the robot in the data-collection mode.

In the paper's demonstrations the controller only regulates F_z (every other stiffness and
damping zero) and the sonographer moves the probe by hand. The hand is a spring–damper that
pulls the tool mount (the flange side of the F/T sensor, so the sensor measures only the
contact) toward where the sonographer wants the probe. Along the beam it has no stiffness:
the sonographer leaves the depth to the force controller.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np

from ultradp.documents import StrictModel, bounded
from ultradp.geometry import so3_log


class HandConfig(StrictModel):
    """The hand's impedance (in the probe's axes)."""

    stiffness_n_per_m: Annotated[float, bounded(0, 3000, "N/m", "across the beam (probe x, y)")] = 400.0
    damping_n_s_per_m: Annotated[float, bounded(0, 300, "N·s/m", "across the beam")] = 40.0
    beam_damping_n_s_per_m: Annotated[float, bounded(0, 300, "N·s/m", "along the beam")] = 10.0
    rotational_stiffness_nm_per_rad: Annotated[float, bounded(0, 50, "N·m/rad", "orientation")] = 4.0
    rotational_damping_nm_s_per_rad: Annotated[float, bounded(0, 5, "N·m·s/rad", "orientation")] = 0.4


def hand_wrench(
    config: HandConfig, face: np.ndarray, face_target: np.ndarray, mount_com: np.ndarray, mount_velocity: np.ndarray
) -> np.ndarray:
    """The wrench (world; force, torque about the mount's centre of mass) the hand applies.

    ``face`` and ``face_target`` are the probe face's pose and where the sonographer wants it
    (4×4, world); the tool mount is rigid with the face, so the desired mount position is the
    current one moved by the face's error. ``mount_velocity`` is the mount's [v; ω]."""
    R = face[:3, :3]
    error_rot = so3_log(np.ascontiguousarray(face_target[:3, :3] @ R.T))
    R_d = face_target[:3, :3] @ R.T  # rotation that takes the current face to the target
    mount_target = face_target[:3, 3] + R_d @ (mount_com - face[:3, 3])
    error = R.T @ (mount_target - mount_com)  # probe axes
    v = R.T @ mount_velocity[:3]
    k, c = config.stiffness_n_per_m, config.damping_n_s_per_m
    local = np.array([k * error[0] - c * v[0], k * error[1] - c * v[1], -config.beam_damping_n_s_per_m * v[2]])
    torque = (
        config.rotational_stiffness_nm_per_rad * error_rot - config.rotational_damping_nm_s_per_rad * mount_velocity[3:]
    )
    return np.concatenate([R @ local, torque])
