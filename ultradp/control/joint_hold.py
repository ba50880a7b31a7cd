"""Holding a joint posture: gravity and Coriolis compensation plus a joint-space PD.

The simplest thing the robot can do with the scene: keep a configuration (for example the
one inverse kinematics gives for a probe pose) while the tissue pushes back. It is not the
scanning controller; that is the hybrid force-impedance controller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ultradp.control.robot_model import RobotModel


@dataclass(frozen=True)
class JointHoldGains:
    """Joint stiffness (N·m/rad) and damping ratio (per joint, critically damped at 1)."""

    stiffness: tuple[float, ...] = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
    damping_ratio: float = 1.0


class JointHold:
    """τ = C(q, q̇)q̇ + g(q) + K (q* − q) − D q̇ (N·m)."""

    def __init__(self, robot: RobotModel, q_target: np.ndarray, gains: JointHoldGains = JointHoldGains()):
        self.robot = robot
        self.q_target = np.asarray(q_target, dtype=float).copy()
        self.K = np.asarray(gains.stiffness)
        self.D = 2.0 * gains.damping_ratio * np.sqrt(self.K)

    def torque(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        return self.robot.nonlinear_effects(q, dq) + self.K * (self.q_target - q) - self.D * dq
