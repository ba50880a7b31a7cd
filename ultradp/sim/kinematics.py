"""The controller's robot model as MuJoCo computes it, for the compiled runs of 1 kHz steps.

The controller's model is :class:`ultradp.control.robot_model.RobotModel`: Pinocchio, built from
the controller's URDF (the simulator's, its probe mass possibly off by the configured model
error). Pinocchio has no entry point that compiled code can call, so a compiled run of steps
(``ScanEnv._compiled_ticks``, docs/control.md "Compiled steps") takes the same three things the
control law reads from MuJoCo instead, from a robot-only model of the *same* URDF:

- the probe face's pose (4×4, world: ``site_xpos``, ``site_xmat`` after ``mj_kinematics``);
- its Jacobian ``[v; ω]`` in world axes (6×7: ``mj_jacSite``'s translational and rotational
  rows, after ``mj_comPos``), Pinocchio's ``LOCAL_WORLD_ALIGNED``;
- C(q, q̇)q̇ + g(q) (N·m: ``mj_rne`` without the inertial term, after ``mj_comVel``),
  Pinocchio's ``nonLinearEffects``.

Both models read the URDF's inertias; they agree to round-off (``tests/test_compiled_steps.py``
holds them within 10⁻¹²). ``ScanEnv.tick``, the reference implementation, keeps
Pinocchio.
"""

from __future__ import annotations

import mujoco
import numba
import numpy as np

from ultradp.robot_description import PROBE_FACE_FRAME
from ultradp.sim import native

# ControllerKinematics's integers (its address table row ``K_IDS``), and its rows.
MODEL, DATA, SITE = range(3)
K_IDS, K_QPOS, K_QVEL, K_SITE_XPOS, K_SITE_XMAT, K_OUT = range(6)
# The output row: the face's pose (16, row-major), its Jacobian (42, row-major), C q̇ + g (7).
OUT_POSE, OUT_JACOBIAN, OUT_BIAS, OUT_SIZE = 0, 16, 58, 65


class ControllerKinematics:
    """A robot-only MuJoCo model of the controller's URDF; see the module docstring."""

    def __init__(self, urdf: str):
        spec = mujoco.MjSpec.from_string(
            urdf.replace("</robot>", '<mujoco><compiler fusestatic="false" discardvisual="true"/></mujoco></robot>')
        )
        for geom in spec.geoms:
            geom.contype = geom.conaffinity = 0
        spec.body(PROBE_FACE_FRAME).add_site(name="probe_face")
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        if self.model.nq != 7 or self.model.nv != 7:
            raise ValueError(f"the controller's URDF must have the arm's 7 joints, not nq={self.model.nq}")
        self._ids = np.array([self.model._address, self.data._address, self.model.site("probe_face").id], np.int64)
        self.out = np.zeros(OUT_SIZE)

    def table_arrays(self) -> tuple[np.ndarray, ...]:
        """The arrays of its rows of a compiled run's address table (``K_*`` order;
        :func:`face_kinematics`)."""
        d = self.data
        return (self._ids, d.qpos, d.qvel, d.site_xpos, d.site_xmat, self.out)

    def __call__(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The face's pose, its Jacobian and C q̇ + g at ``q`` (rad), ``dq`` (rad/s): copies."""
        table = native.address_table(self.table_arrays())
        face_kinematics(table, 0, native.FUNCTIONS, np.ascontiguousarray(q, float), np.ascontiguousarray(dq, float))
        out = self.out
        return (
            out[OUT_POSE:OUT_JACOBIAN].reshape(4, 4).copy(),
            out[OUT_JACOBIAN:OUT_BIAS].reshape(6, 7).copy(),
            out[OUT_BIAS:OUT_SIZE].copy(),
        )


@numba.njit(cache=True, nogil=True)
def face_kinematics(table, first, functions, q, dq):  # pragma: no cover - compiled
    """The controller's kinematics at ``q``, ``dq`` (:class:`ControllerKinematics`'s rows from
    row ``first`` of ``table``; ``functions``: :data:`native.FUNCTIONS`) into its output row."""

    ids = native.table_ints(table, first + K_IDS)
    model, data, site = ids[MODEL], ids[DATA], ids[SITE]
    native.table_flat(table, first + K_QPOS)[:] = q
    native.table_flat(table, first + K_QVEL)[:] = dq
    native.call_model_data(functions[native.KINEMATICS], model, data)
    native.call_model_data(functions[native.COM_POS], model, data)
    native.call_model_data(functions[native.COM_VEL], model, data)
    out = native.table_flat(table, first + K_OUT)
    address = out.ctypes.data
    native.call_rne(functions[native.RNE], model, data, 0, address + 8 * OUT_BIAS)
    jacobian = address + 8 * OUT_JACOBIAN
    native.call_jac_site(functions[native.JAC_SITE], model, data, jacobian, jacobian + 8 * 21, site)
    position = native.table_flat(table, first + K_SITE_XPOS)[3 * site : 3 * site + 3]
    rotation = native.table_flat(table, first + K_SITE_XMAT)[9 * site : 9 * site + 9]
    pose = out[OUT_POSE:OUT_JACOBIAN]
    for i in range(3):
        for j in range(3):
            pose[4 * i + j] = rotation[3 * i + j]
        pose[4 * i + 3] = position[i]
        pose[12 + i] = 0.0
    pose[15] = 1.0
