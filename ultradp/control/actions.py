"""From a policy's action chunk to the controller's 1 kHz reference (docs/control.md).

An action is 15 numbers: the relative pose T_t⁻¹·T_{t+1} in the probe frame at t (position,
m, and 6-D rotation) and the wrench recorded at t (N, N·m). A chunk's targets chain from the
pose measured when it takes over (in lockstep, when it was requested; decision 50),
T_k = T_meas · A_0 ⋯ A_k, due Δt apart. Only F_z of an
action's wrench becomes the requested contact force.

:class:`ReferenceGenerator` turns those 10 Hz keyframes into the 1 kHz reference: linear
interpolation of position and of the rotation vector between consecutive keyframes (starting
from the reference the robot is already following, so chunk boundaries do not jump), a
first-order low-pass, and the safety envelope's speed limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ultradp.geometry import matrix_from_rot6d, so3_exp, so3_log, transform

ACTION_DIM = 15
POSE_DIM = 9
FZ_INDEX = POSE_DIM + 2
OBSERVATION_DT_S = 0.1
IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # no motion: no translation, 6-D rotation of I


def relative_transform(action: np.ndarray) -> np.ndarray:
    """The 4×4 relative pose of one action."""
    return transform(matrix_from_rot6d(action[3:9]), action[:3])


def chain_targets(measured: np.ndarray, actions: np.ndarray) -> list[np.ndarray]:
    """T_k = T_meas · A_0 ⋯ A_k for every action of a chunk (world, 4×4)."""
    targets, T = [], measured
    for action in actions:
        T = T @ relative_transform(action)
        targets.append(T)
    return targets


@dataclass(frozen=True)
class Keyframe:
    t: float  # s, simulated time the target is due
    pose: np.ndarray  # 4×4, world
    force_n: float  # requested contact F_z


class ReferenceGenerator:
    """The 1 kHz reference (pose, requested force) that follows the submitted keyframes."""

    def __init__(
        self,
        pose: np.ndarray,
        lowpass_s: float,
        max_speed_m_s: float,
        max_angular_speed_rad_s: float,
        dt: float = 0.001,
    ):
        self.dt = dt
        self._alpha = dt / (lowpass_s + dt)
        self._max_step = np.array([max_speed_m_s * dt, max_angular_speed_rad_s * dt])
        self.pose = np.array(pose, dtype=float)  # filtered reference
        self.force_n = 0.0
        self._raw = self.pose.copy()
        self._raw_force = 0.0
        self._keyframes: list[Keyframe] = []
        self._segment_start = (0.0, self.pose.copy(), 0.0)

    @property
    def intent(self) -> np.ndarray:
        """The unfiltered target being followed now (4×4, world)."""
        return self._raw.copy()

    def submit(self, t: float, keyframes: list[Keyframe]) -> None:
        """Follow ``keyframes`` from now (``t``), starting where the reference is."""
        self._keyframes = list(keyframes)
        self._segment_start = (t, self._raw.copy(), self._raw_force)

    def hold(self, pose: np.ndarray | None = None, force_n: float | None = None) -> None:
        """Stop following keyframes and hold: the current reference, or ``pose`` (which the
        reference then jumps to, e.g. the measured pose), with ``force_n`` (default: the
        current requested force)."""
        self._keyframes = []
        if pose is not None:
            self._raw = np.array(pose, dtype=float)
            self.pose = self._raw.copy()
        else:
            self._raw = self.pose.copy()
        if force_n is not None:
            self._raw_force = self.force_n = force_n

    def step(self, t: float) -> None:
        """Advance the reference to time ``t`` (s)."""
        if self._keyframes:
            start_t, start_pose, start_force = self._segment_start
            while len(self._keyframes) > 1 and t >= self._keyframes[0].t:
                k = self._keyframes.pop(0)
                start_t, start_pose, start_force = k.t, k.pose, k.force_n
                self._segment_start = (start_t, start_pose, start_force)
            nxt = self._keyframes[0]
            s = 1.0 if nxt.t <= start_t else min(max((t - start_t) / (nxt.t - start_t), 0.0), 1.0)
            _interpolate(start_pose, nxt.pose, s, self._raw)
            self._raw_force = start_force + s * (nxt.force_n - start_force)
        _follow(self.pose, self._raw, self._alpha, self._max_step)
        self.force_n += self._alpha * (self._raw_force - self.force_n)


@numba.njit(cache=True)
def _interpolate(a, b, s, out):  # pragma: no cover - compiled
    """Pose a → b at fraction s: linear in position, along the geodesic in rotation."""
    Ra = np.ascontiguousarray(a[:3, :3])
    Rb = np.ascontiguousarray(b[:3, :3])
    out[:3, :3] = Ra @ so3_exp(s * so3_log(Ra.T @ Rb))
    out[:3, 3] = a[:3, 3] + s * (b[:3, 3] - a[:3, 3])


@numba.njit(cache=True)
def _follow(pose, raw, alpha, max_step):  # pragma: no cover - compiled
    """First-order low-pass of ``pose`` toward ``raw``, each step capped at ``max_step``
    (translation m, rotation rad)."""
    dp = alpha * (raw[:3, 3] - pose[:3, 3])
    n = np.sqrt(dp @ dp)
    if n > max_step[0]:
        dp *= max_step[0] / n
    pose[:3, 3] += dp
    R = np.ascontiguousarray(pose[:3, :3])
    w = alpha * so3_log(R.T @ np.ascontiguousarray(raw[:3, :3]))
    n = np.sqrt(w @ w)
    if n > max_step[1]:
        w *= max_step[1] / n
    pose[:3, :3] = R @ so3_exp(w)
