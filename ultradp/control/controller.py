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


class HybridForceImpedanceController:
    """One instance per scan; ``update`` is called every millisecond."""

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
        self._K = np.array([kt, kt, kt, kr, kr, kr])
        self._D = np.array([dt, dt, dt, dr, dr, dr])
        self._force = np.array(
            [
                g.force_gain,
                g.force_axis_damping_n_s_per_m,
                g.approach_speed_m_s,
                g.approach_damping_n_s_per_m,
                g.nullspace_stiffness_nm_per_rad,
                g.nullspace_damping_nm_s_per_rad,
                g.pinv_damping,
            ]
        )
        self.q_rest = np.asarray(q_rest, dtype=float).copy()
        self._max_dtau = g.torque_rate_limit_nm_per_s * DT_S
        self.reset(None)

    def reset(self, tau: np.ndarray | None) -> None:
        """Forget the mode and the force setpoint; ``tau`` is the last torque applied."""
        self.mode = ControlMode.FREE
        self.force_setpoint_n = 0.0
        self._above = 0
        self._below_s = 0.0
        self._last_tau = None if tau is None else np.asarray(tau, dtype=float).copy()
        self.pose = np.eye(4)
        self.velocity = np.zeros(6)  # probe face [v; ω], world

    def _update_mode(self, fz: float, force_request_n: float) -> None:
        g = self.gains
        if force_request_n <= 0.0 or not np.isfinite(fz):
            self.mode, self.force_setpoint_n, self._above = ControlMode.FREE, 0.0, 0
            return
        if self.mode != ControlMode.CONTACT:
            self._above = self._above + 1 if fz > g.contact_threshold_n else 0
            if self._above >= CONTACT_DEBOUNCE_STEPS:
                self.mode, self.force_setpoint_n, self._below_s = ControlMode.CONTACT, fz, 0.0
            else:
                self.mode = ControlMode.APPROACH
                return
        self._below_s = self._below_s + DT_S if fz < 0.5 * g.contact_threshold_n else 0.0
        if self._below_s >= CONTACT_LOSS_S:
            self.mode, self.force_setpoint_n, self._above = ControlMode.APPROACH, 0.0, 0
            return
        step = g.force_ramp_n_per_s * DT_S
        self.force_setpoint_n += min(max(force_request_n - self.force_setpoint_n, -step), step)

    def update(
        self, q: np.ndarray, dq: np.ndarray, fz_measured: float, target: np.ndarray, force_request_n: float
    ) -> np.ndarray:
        """Joint torques (N·m) for the measured state, the measured contact F_z (N; NaN when the
        reading is invalid, which disables force control), the target probe-face pose (4×4,
        world) and the requested contact force (N; 0 requests none)."""
        T, J, nle = self.robot.kinematics(q, dq)
        self.pose = T
        self._update_mode(fz_measured, force_request_n)
        tau = np.empty(7)
        if self._last_tau is None:
            self._last_tau = nle.copy()
        _control_law(
            J,
            T,
            target,
            dq,
            q,
            self.q_rest,
            nle,
            self._K,
            self._D,
            self._force,
            int(self.mode),
            self.force_setpoint_n,
            fz_measured,
            self._last_tau,
            self._max_dtau,
            self.robot.torque_limit,
            tau,
            self.velocity,
        )
        self._last_tau = tau
        return tau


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
