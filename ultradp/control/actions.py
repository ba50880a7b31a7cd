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


# ReferenceGenerator.state: the filtered and the unfiltered (raw) reference, their forces, the
# segment being interpolated (its start: time, pose, force), the next keyframe's index, the number
# of keyframes, the low-pass gain and the per-step caps (m, rad). Keyframe rows: t, pose, force.
REF_RAW, REF_POSE, REF_FORCE, REF_RAW_FORCE, REF_SEG_T, REF_SEG_POSE, REF_SEG_FORCE = 0, 16, 32, 33, 34, 35, 51
REF_NEXT, REF_COUNT, REF_ALPHA, REF_MAX_STEP, REF_STATE_SIZE = 52, 53, 54, 55, 57
KEY_T, KEY_POSE, KEY_FORCE, KEY_SIZE = 0, 1, 17, 18


class ReferenceGenerator:
    """The 1 kHz reference (pose, requested force) that follows the submitted keyframes.

    Its numbers live in two arrays, :attr:`state` and :attr:`keys`, which the compiled step
    (:func:`reference_step`) advances; ``pose`` is a view of the filtered reference."""

    def __init__(
        self,
        pose: np.ndarray,
        lowpass_s: float,
        max_speed_m_s: float,
        max_angular_speed_rad_s: float,
        dt: float = 0.001,
    ):
        self.dt = dt
        self.state = np.zeros(REF_STATE_SIZE)
        self.keys = np.zeros((16, KEY_SIZE))
        self.state[REF_ALPHA] = dt / (lowpass_s + dt)
        self.state[REF_MAX_STEP : REF_MAX_STEP + 2] = [max_speed_m_s * dt, max_angular_speed_rad_s * dt]
        self.pose = self.state[REF_POSE : REF_POSE + 16].reshape(4, 4)  # filtered reference (world)
        self._raw = self.state[REF_RAW : REF_RAW + 16].reshape(4, 4)
        self.pose[:] = pose
        self._raw[:] = pose
        self.state[REF_SEG_POSE : REF_SEG_POSE + 16] = self._raw.ravel()

    @property
    def force_n(self) -> float:
        """The filtered requested contact force (N)."""
        return float(self.state[REF_FORCE])

    @property
    def intent(self) -> np.ndarray:
        """The unfiltered target being followed now (4×4, world)."""
        return self._raw.copy()

    @property
    def keyframe_times(self) -> list[float]:
        """When the keyframes still to be reached are due (s)."""
        return self.keys[int(self.state[REF_NEXT]) : int(self.state[REF_COUNT]), KEY_T].tolist()

    def submit(self, t: float, keyframes: list[Keyframe]) -> None:
        """Follow ``keyframes`` from now (``t``), starting where the reference is."""
        if len(keyframes) > len(self.keys):
            self.keys = np.zeros((len(keyframes), KEY_SIZE))
        for row, k in zip(self.keys, keyframes, strict=False):
            row[KEY_T], row[KEY_POSE : KEY_POSE + 16], row[KEY_FORCE] = k.t, k.pose.ravel(), k.force_n
        state = self.state
        state[REF_NEXT], state[REF_COUNT] = 0, len(keyframes)
        state[REF_SEG_T], state[REF_SEG_FORCE] = t, state[REF_RAW_FORCE]
        state[REF_SEG_POSE : REF_SEG_POSE + 16] = state[REF_RAW : REF_RAW + 16]

    def hold(self, pose: np.ndarray | None = None, force_n: float | None = None) -> None:
        """Stop following keyframes and hold: the current reference, or ``pose`` (which the
        reference then jumps to, e.g. the measured pose), with ``force_n`` (default: the
        current requested force)."""
        self.state[REF_NEXT] = self.state[REF_COUNT] = 0
        if pose is not None:
            self._raw[:] = pose
            self.pose[:] = self._raw
        else:
            self._raw[:] = self.pose
        if force_n is not None:
            self.state[REF_RAW_FORCE] = self.state[REF_FORCE] = force_n

    def step(self, t: float) -> None:
        """Advance the reference to time ``t`` (s)."""
        reference_step(t, self.state, self.keys)


@numba.njit(cache=True)
def reference_step(t, state, keys):  # pragma: no cover - compiled
    """Advance a :class:`ReferenceGenerator` (``state``, ``keys``) to time ``t`` (s): from the
    segment's start toward the next keyframe, passing those whose time has come, then the
    low-pass and its caps."""
    raw = state[REF_RAW : REF_RAW + 16].reshape(4, 4)
    count, following = int(state[REF_COUNT]), int(state[REF_NEXT])
    if count > following:
        while count - following > 1 and t >= keys[following, KEY_T]:
            state[REF_SEG_T] = keys[following, KEY_T]
            state[REF_SEG_POSE : REF_SEG_POSE + 16] = keys[following, KEY_POSE : KEY_POSE + 16]
            state[REF_SEG_FORCE] = keys[following, KEY_FORCE]
            following += 1
        state[REF_NEXT] = following
        start_t, start_force = state[REF_SEG_T], state[REF_SEG_FORCE]
        due, force = keys[following, KEY_T], keys[following, KEY_FORCE]
        s = 1.0 if due <= start_t else min(max((t - start_t) / (due - start_t), 0.0), 1.0)
        start_pose = state[REF_SEG_POSE : REF_SEG_POSE + 16].reshape(4, 4)
        _interpolate(start_pose, keys[following, KEY_POSE : KEY_POSE + 16].reshape(4, 4), s, raw)
        state[REF_RAW_FORCE] = start_force + s * (force - start_force)
    alpha = state[REF_ALPHA]
    _follow(state[REF_POSE : REF_POSE + 16].reshape(4, 4), raw, alpha, state[REF_MAX_STEP : REF_MAX_STEP + 2])
    state[REF_FORCE] += alpha * (state[REF_RAW_FORCE] - state[REF_FORCE])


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
