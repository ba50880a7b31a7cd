"""A sonographer's hand guiding the robot in the data-collection mode.

In the paper's demonstrations the controller only regulates F_z (every other stiffness and
damping zero) and the sonographer moves the probe by hand. The hand is a spring–damper that
pulls the tool mount (the flange side of the F/T sensor, so the sensor measures only the
contact) toward where the sonographer wants the probe. Along the beam it has no stiffness:
the sonographer leaves the depth to the force controller.
"""

from __future__ import annotations

from typing import Annotated

import numba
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
    grip_height_m: Annotated[float, bounded(0, 0.14, "m", "the grip above the face, along the probe")] = 0.03

    def kernel_params(self) -> np.ndarray:
        """The numbers :func:`hand_wrench` takes, in its order."""
        return np.array(
            [
                self.stiffness_n_per_m,
                self.damping_n_s_per_m,
                self.beam_damping_n_s_per_m,
                self.rotational_stiffness_nm_per_rad,
                self.rotational_damping_nm_s_per_rad,
                self.grip_height_m,
            ]
        )


@numba.njit(cache=True)
def hand_wrench(params, face, face_target, mount_com, mount_velocity, out):  # pragma: no cover - compiled
    """The wrench (world; force, torque about the mount's centre of mass) the hand applies, into
    ``out``; ``params``: :meth:`HandConfig.kernel_params`.

    ``face`` and ``face_target`` are the probe face's pose and where the sonographer wants it
    (4×4, world); the grip is rigid with the face, ``grip_height_m`` back along the beam (−z).
    ``mount_velocity`` is the mount's [v; ω] at its centre of mass ``mount_com``."""
    k, c, beam_c, k_rot, c_rot, height = params[0], params[1], params[2], params[3], params[4], params[5]
    R = np.ascontiguousarray(face[:3, :3])
    R_target = np.ascontiguousarray(face_target[:3, :3])
    error_rot = so3_log(R_target @ np.ascontiguousarray(R.T))
    grip = face[:3, 3] - height * R[:, 2]
    grip_target = face_target[:3, 3] - height * R_target[:, 2]
    lever = grip - mount_com
    omega = np.ascontiguousarray(mount_velocity[3:])
    Rt = np.ascontiguousarray(R.T)
    error = Rt @ (grip_target - grip)  # probe axes
    v = Rt @ (np.ascontiguousarray(mount_velocity[:3]) + np.cross(omega, lever))  # the grip's velocity
    force = R @ np.array([k * error[0] - c * v[0], k * error[1] - c * v[1], -beam_c * v[2]])
    out[:3] = force
    out[3:] = k_rot * error_rot - c_rot * omega + np.cross(lever, force)
