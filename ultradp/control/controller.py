"""The paper's hybrid force-impedance controller, run at 1 kHz.

    τ = τ_m + τ_n + g(q) + C(q, q̇)q̇
    τ_m = Jᵀ S_i (−K₁ x̃ − D₁ ẋ) + Jᵀ S_f (F_d + K_f (F_d − F_e))
    τ_n = (I − Jᵀ J^{†T}) (−K₂ q̃ − D₂ q̇)

with ^{ee}S_f = diag(0,0,1,0,0,0) and ^{ee}S_i = diag(1,1,0,1,1,1) in the probe frame,
rotated into the base frame every cycle (the wrenches are formed in the probe frame and
rotated by blockdiag(R, R)). x̃ is the probe-face pose error (position, and the rotation
vector of R·R_dᵀ), ẋ = J q̇, F_e the measured contact F_z, J^{†T} the damped Moore–Penrose
pseudo-inverse of Jᵀ, q̃ = q − q_rest.

What the paper leaves implicit, each part of this implementation (``docs/control.md``):

- **Force-axis damping**: −D_f ż along the beam in contact, so the force loop settles.
- **Modes.** FREE (no force requested: impedance on all six axes), APPROACH (a force is
  requested but there is no contact yet: the beam axis is velocity-regulated,
  F_z = D_a (v_a − ż), descending at v_a ≤ 10 mm/s, docs/control.md), CONTACT (the measured force
  exceeded the contact threshold for 3 ms: force control, F_d ramped from the force measured at
  contact toward the request at a bounded rate). Contact lost for 100 ms returns to APPROACH.
- **Limits**: the torque is rate-limited (Franka's 1000 N·m/s) and clipped to the joints'
  effort limits.
- **Data-collection mode**: every stiffness and damping zero except the force control (the
  paper's demonstration mode); something else (a sonographer's hand) moves the probe.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Annotated

import numba
import numpy as np

from ultradp.control.robot_model import READY_Q, RobotModel
from ultradp.documents import StrictModel, bounded
from ultradp.geometry import so3_log

DT_S = 0.001
CONTACT_DEBOUNCE_STEPS = 3
CONTACT_LOSS_S = 0.1


class ControlMode(IntEnum):
    FREE = 0
    APPROACH = 1
    CONTACT = 2


_FREE, _APPROACH, _CONTACT = (float(mode) for mode in ControlMode)  # as the compiled code stores them


class ControllerGains(StrictModel):
    """Gains of the hybrid controller, with units."""

    translational_stiffness_n_per_m: Annotated[float, bounded(0, 5000, "N/m", "K₁, x and y of the probe")] = 1500.0
    rotational_stiffness_nm_per_rad: Annotated[float, bounded(0, 300, "N·m/rad", "K₁, rotations")] = 40.0
    translational_damping_n_s_per_m: Annotated[float, bounded(0, 500, "N·s/m", "D₁, x and y")] = 90.0
    rotational_damping_nm_s_per_rad: Annotated[float, bounded(0, 50, "N·m·s/rad", "D₁, rotations")] = 2.5
    force_gain: Annotated[float, bounded(0, 5, "", "K_f, proportional force feedback")] = 1.0
    force_axis_damping_n_s_per_m: Annotated[float, bounded(0, 500, "N·s/m", "D_f along the beam in contact")] = 100.0
    nullspace_stiffness_nm_per_rad: Annotated[float, bounded(0, 100, "N·m/rad", "K₂ toward the rest posture")] = 10.0
    nullspace_damping_nm_s_per_rad: Annotated[float, bounded(0, 50, "N·m·s/rad", "D₂")] = 6.0
    approach_speed_m_s: Annotated[float, bounded(0.0005, 0.010, "m/s", "v_a, descent until contact")] = 0.008
    approach_damping_n_s_per_m: Annotated[float, bounded(1, 1000, "N·s/m", "D_a, velocity regulation")] = 150.0
    contact_threshold_n: Annotated[float, bounded(0.05, 2.0, "N", "measured F_z that means contact")] = 0.3
    force_ramp_n_per_s: Annotated[float, bounded(0.5, 50, "N/s", "rate of F_d after contact")] = 5.0
    torque_rate_limit_nm_per_s: Annotated[float, bounded(10, 1000, "N·m/s", "Franka: 1000 N·m/s")] = 1000.0
    pinv_damping: Annotated[float, bounded(0, 0.1, "", "damping of J^{†T}")] = 1e-4

    def data_collection(self) -> ControllerGains:
        """The demonstration mode: every stiffness and damping zero except force control."""
        zero = (
            "translational_stiffness_n_per_m",
            "rotational_stiffness_nm_per_rad",
            "translational_damping_n_s_per_m",
            "rotational_damping_nm_s_per_rad",
            "nullspace_stiffness_nm_per_rad",
            "nullspace_damping_nm_s_per_rad",
        )
        return self.model_copy(update=dict.fromkeys(zero, 0.0))


# HybridForceImpedanceController.state: mode, force setpoint (N), contact debounce count, time
# below the contact threshold (s), whether a last torque exists, the last torque (N·m), the probe
# face's pose (4×4, world) and velocity [v; ω] from the last update. Its params: K₁, D₁ (6 each),
# the force and null-space gains (7), q_rest (7), the torque step cap, the effort limits (7), the
# contact threshold and the setpoint's ramp step.
CTL_MODE, CTL_SETPOINT, CTL_ABOVE, CTL_BELOW, CTL_HAS_TAU, CTL_LAST_TAU, CTL_POSE, CTL_VELOCITY = (
    0,
    1,
    2,
    3,
    4,
    5,
    12,
    28,
)
CTL_STATE_SIZE = 34
P_K, P_D, P_FORCE, P_Q_REST, P_MAX_DTAU, P_TAU_LIMIT, P_THRESHOLD, P_RAMP_STEP, P_SIZE = (
    0,
    6,
    12,
    19,
    26,
    27,
    34,
    35,
    36,
)


class HybridForceImpedanceController:
    """One instance per scan; ``update`` is called every millisecond. Its numbers live in
    :attr:`state` and :attr:`params`, which the compiled :func:`control_update` works on."""

    def __init__(self, robot: RobotModel, gains: ControllerGains = ControllerGains(), q_rest: np.ndarray = READY_Q):
        self.robot = robot
        self.gains = gains
        g = gains
        kt, kr, dt, dr = (
            g.translational_stiffness_n_per_m,
            g.rotational_stiffness_nm_per_rad,
            g.translational_damping_n_s_per_m,
            g.rotational_damping_nm_s_per_rad,
        )
        params = self.params = np.zeros(P_SIZE)
        params[P_K : P_K + 6] = [kt, kt, kt, kr, kr, kr]
        params[P_D : P_D + 6] = [dt, dt, dt, dr, dr, dr]
        params[P_FORCE : P_FORCE + 7] = [
            g.force_gain,
            g.force_axis_damping_n_s_per_m,
            g.approach_speed_m_s,
            g.approach_damping_n_s_per_m,
            g.nullspace_stiffness_nm_per_rad,
            g.nullspace_damping_nm_s_per_rad,
            g.pinv_damping,
        ]
        params[P_Q_REST : P_Q_REST + 7] = q_rest
        params[P_MAX_DTAU] = g.torque_rate_limit_nm_per_s * DT_S
        params[P_TAU_LIMIT : P_TAU_LIMIT + 7] = robot.torque_limit
        params[P_THRESHOLD] = g.contact_threshold_n
        params[P_RAMP_STEP] = g.force_ramp_n_per_s * DT_S
        self.state = np.zeros(CTL_STATE_SIZE)
        self._pose = self.state[CTL_POSE : CTL_POSE + 16].reshape(4, 4)
        self.velocity = self.state[CTL_VELOCITY : CTL_VELOCITY + 6]  # probe face [v; ω], world
        self.reset(None)

    @property
    def q_rest(self) -> np.ndarray:
        """The null-space rest posture (rad)."""
        return self.params[P_Q_REST : P_Q_REST + 7].copy()

    @property
    def mode(self) -> ControlMode:
        return ControlMode(int(self.state[CTL_MODE]))

    @property
    def force_setpoint_n(self) -> float:
        """F_d (N): ramped from the force measured at contact toward the request."""
        return float(self.state[CTL_SETPOINT])

    @property
    def pose(self) -> np.ndarray:
        """The probe face's pose (4×4, world) at the last update."""
        return self._pose

    @pose.setter
    def pose(self, value: np.ndarray) -> None:
        self._pose[:] = value

    def reset(self, tau: np.ndarray | None) -> None:
        """Forget the mode and the force setpoint; ``tau`` is the last torque applied."""
        state = self.state
        state[:] = 0.0
        if tau is not None:
            state[CTL_HAS_TAU], state[CTL_LAST_TAU : CTL_LAST_TAU + 7] = 1.0, tau
        self._pose[:] = np.eye(4)

    def update(
        self, q: np.ndarray, dq: np.ndarray, fz_measured: float, target: np.ndarray, force_request_n: float
    ) -> np.ndarray:
        """Joint torques (N·m) for the measured state, the measured contact F_z (N; NaN when the
        reading is invalid, which disables force control), the target probe-face pose (4×4,
        world) and the requested contact force (N; 0 requests none)."""
        T, J, nle = self.robot.kinematics(q, dq)
        tau = np.empty(7)
        control_update(self.state, self.params, T, J, nle, q, dq, fz_measured, target, force_request_n, tau)
        return tau


@numba.njit(cache=True)
def control_update(state, params, T, J, nle, q, dq, fz, target, force_request, tau):  # pragma: no cover
    """One update of a :class:`HybridForceImpedanceController` (``state``, ``params``) from the
    kinematics (face pose ``T``, Jacobian ``J``, C(q, q̇)q̇ + g ``nle``) at ``q``, ``dq``: the
    mode, then the control law into ``tau``."""
    state[CTL_POSE : CTL_POSE + 16] = T.ravel()
    _update_mode(state, params, fz, force_request)
    if state[CTL_HAS_TAU] == 0.0:
        state[CTL_HAS_TAU], state[CTL_LAST_TAU : CTL_LAST_TAU + 7] = 1.0, nle
    _control_law(
        J,
        T,
        target,
        dq,
        q,
        params[P_Q_REST : P_Q_REST + 7],
        nle,
        params[P_K : P_K + 6],
        params[P_D : P_D + 6],
        params[P_FORCE : P_FORCE + 7],
        int(state[CTL_MODE]),
        state[CTL_SETPOINT],
        fz,
        state[CTL_LAST_TAU : CTL_LAST_TAU + 7],
        params[P_MAX_DTAU],
        params[P_TAU_LIMIT : P_TAU_LIMIT + 7],
        tau,
        state[CTL_VELOCITY : CTL_VELOCITY + 6],
    )
    state[CTL_LAST_TAU : CTL_LAST_TAU + 7] = tau


@numba.njit(cache=True)
def _update_mode(state, params, fz, force_request):  # pragma: no cover - compiled
    """FREE, APPROACH or CONTACT and the force setpoint (module docstring)."""
    threshold = params[P_THRESHOLD]
    if force_request <= 0.0 or not np.isfinite(fz):
        state[CTL_MODE], state[CTL_SETPOINT], state[CTL_ABOVE] = _FREE, 0.0, 0.0
        return
    if state[CTL_MODE] != _CONTACT:
        state[CTL_ABOVE] = state[CTL_ABOVE] + 1.0 if fz > threshold else 0.0
        if state[CTL_ABOVE] >= CONTACT_DEBOUNCE_STEPS:
            state[CTL_MODE], state[CTL_SETPOINT], state[CTL_BELOW] = _CONTACT, fz, 0.0
        else:
            state[CTL_MODE] = _APPROACH
            return
    state[CTL_BELOW] = state[CTL_BELOW] + DT_S if fz < 0.5 * threshold else 0.0
    if state[CTL_BELOW] >= CONTACT_LOSS_S:
        state[CTL_MODE], state[CTL_SETPOINT], state[CTL_ABOVE] = _APPROACH, 0.0, 0.0
        return
    step = params[P_RAMP_STEP]
    state[CTL_SETPOINT] += min(max(force_request - state[CTL_SETPOINT], -step), step)


@numba.njit(cache=True)
def _control_law(
    J, T, T_d, dq, q, q_rest, nle, K, D, force, mode, f_d, f_e, last_tau, max_dtau, tau_limit, tau, velocity
):  # pragma: no cover
    """The controller's equations (module docstring), then the rate and effort limits; writes
    τ and the face velocity J q̇."""
    k_f, d_f, v_a, d_a, k2, d2, pinv_damping = force[0], force[1], force[2], force[3], force[4], force[5], force[6]
    R = np.ascontiguousarray(T[:3, :3])
    R_d = np.ascontiguousarray(T_d[:3, :3])
    e = np.empty(6)
    e[:3] = T[:3, 3] - T_d[:3, 3]
    e[3:] = so3_log(R @ R_d.T)
    xdot = J @ dq
    velocity[:] = xdot
    e_local = np.empty(6)
    v_local = np.empty(6)
    Rt = np.ascontiguousarray(R.T)
    e_local[:3], e_local[3:] = Rt @ e[:3].copy(), Rt @ e[3:].copy()
    v_local[:3], v_local[3:] = Rt @ xdot[:3].copy(), Rt @ xdot[3:].copy()
    wrench = -K * e_local - D * v_local  # S_i selects all six axes in FREE
    if mode == 1:  # APPROACH: velocity-regulated descent along the beam
        wrench[2] = d_a * (v_a - v_local[2])
    elif mode == 2:  # CONTACT: S_f (F_d + K_f (F_d − F_e)) with force-axis damping
        wrench[2] = f_d + k_f * (f_d - f_e) - d_f * v_local[2]
    wrench_world = np.empty(6)
    wrench_world[:3], wrench_world[3:] = R @ wrench[:3].copy(), R @ wrench[3:].copy()
    tau_m = J.T @ wrench_world
    JJt = J @ J.T + pinv_damping * np.eye(6)
    Jt_pinv = np.linalg.solve(JJt, J)  # (Jᵀ)^† = (J Jᵀ)⁻¹ J
    null = np.eye(7) - J.T @ Jt_pinv
    tau_n = null @ (-k2 * (q - q_rest) - d2 * dq)
    raw = tau_m + tau_n + nle
    for i in range(7):
        value = min(max(raw[i], last_tau[i] - max_dtau), last_tau[i] + max_dtau)
        tau[i] = min(max(value, -tau_limit[i]), tau_limit[i])
