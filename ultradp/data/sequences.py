"""Training samples from the episode store: windows, padding, augmentation and normalisation.

- :class:`SequenceSampler`: for every row t of every episode, an observation window of
  ``n_obs`` frames ending at t and an action window of ``horizon`` actions starting at t.
  At an episode's start the observation window repeats its first frame; past its end the
  action window continues with "no motion" (the identity relative pose) and the last wrench,
  since a finished scan holds still (repeating the last motion would invent one).
- :func:`augment_poses`: the paper's augmentation — a trajectory's poses moved by one random
  rigid transform in the world frame. Relative actions T_k⁻¹·T_{k+1} are unchanged by it, so
  actions and observations stay consistent.
- :class:`AffineNormalizer`: per dimension x ↦ x·scale + offset, built either min-max to
  [−1, 1] (Diffusion Policy's; the 6-D rotation of poses left as it is, already in [−1, 1]) or
  standardised to zero mean and unit variance; near-constant dimensions only shifted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ultradp.control.actions import IDENTITY_POSE
from ultradp.geometry import pose9_from_transform, rot_z, transform, transform_from_pose9

ROTATION_DIMS = slice(3, 9)  # of a 9-D pose or of an action's relative pose


@dataclass(frozen=True)
class Window:
    episode: int
    obs_rows: np.ndarray  # absolute store rows of the n_obs observations (edge-padded)
    action_rows: np.ndarray  # absolute store rows of the horizon actions
    action_valid: np.ndarray  # False where the window ran past the episode's end


class SequenceSampler:
    """Every (episode, t) of a store as windows of store rows."""

    def __init__(self, episode_ends: np.ndarray, n_obs: int = 2, horizon: int = 16):
        self.n_obs, self.horizon = n_obs, horizon
        self.ends = np.asarray(episode_ends, dtype=np.int64)
        self.starts = np.r_[0, self.ends[:-1]]
        self._episode_of = np.repeat(np.arange(len(self.ends)), self.ends - self.starts)

    def __len__(self) -> int:
        return int(self.ends[-1]) if len(self.ends) else 0

    def window(self, row: int) -> Window:
        episode = int(self._episode_of[row])
        start, end = int(self.starts[episode]), int(self.ends[episode])
        obs = np.clip(np.arange(row - self.n_obs + 1, row + 1), start, end - 1)
        actions = np.arange(row, row + self.horizon)
        return Window(episode, obs, np.minimum(actions, end - 1), actions < end)

    def sample(self, row: int, data: dict[str, np.ndarray], obs_keys: tuple[str, ...]) -> dict[str, np.ndarray]:
        """The training sample at ``row``: observations (n_obs × …) and actions (horizon × 15)."""
        w = self.window(row)
        out = {key: data[key][w.obs_rows] for key in obs_keys}
        actions = data["action"][w.action_rows].copy()
        if not w.action_valid.all():
            last = actions[w.action_valid][-1]
            actions[~w.action_valid, :9] = IDENTITY_POSE
            actions[~w.action_valid, 9:] = last[9:]
        out["action"] = actions
        return out


def augment_poses(
    poses: np.ndarray, rng: np.random.Generator, max_translation_m: float = 0.02, max_yaw_rad: float = 0.087
) -> np.ndarray:
    """A trajectory's 9-D poses moved by one random rigid transform (world translation up to
    ``max_translation_m`` per axis, rotation about world z up to ``max_yaw_rad``, about the
    trajectory's first position)."""
    centre = poses[0, :3]
    G = transform(rot_z(rng.uniform(-max_yaw_rad, max_yaw_rad)), rng.uniform(-max_translation_m, max_translation_m, 3))
    about = transform(np.eye(3), centre) @ G @ transform(np.eye(3), -centre)
    return np.stack([pose9_from_transform(about @ transform_from_pose9(p)) for p in poses])


class AffineNormalizer:
    """x ↦ x·scale + offset per dimension; inverse with :meth:`unnormalize`."""

    def __init__(self, scale: np.ndarray, offset: np.ndarray):
        self.scale, self.offset = np.asarray(scale, dtype=float), np.asarray(offset, dtype=float)

    @classmethod
    def min_max(
        cls, minimum: np.ndarray, maximum: np.ndarray, keep: slice | None = ROTATION_DIMS, eps: float = 1e-4
    ) -> AffineNormalizer:
        """[min, max] ↦ [−1, 1]; dimensions spanning less than ``eps`` only shifted, ``keep`` untouched."""
        lo, hi = np.asarray(minimum, dtype=float), np.asarray(maximum, dtype=float)
        span = hi - lo
        constant = span < eps
        scale = np.where(constant, 1.0, 2.0 / np.where(constant, 1.0, span))
        offset = np.where(constant, -lo, -lo * scale - 1.0)
        if keep is not None:
            scale[keep], offset[keep] = 1.0, 0.0
        return cls(scale, offset)

    @classmethod
    def standard(cls, mean: np.ndarray, std: np.ndarray, eps: float = 1e-6) -> AffineNormalizer:
        """(x − mean)/std; dimensions with a spread below ``eps`` only shifted."""
        mean, std = np.asarray(mean, dtype=float), np.asarray(std, dtype=float)
        scale = np.where(std < eps, 1.0, 1.0 / np.where(std < eps, 1.0, std))
        return cls(scale, -mean * scale)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return x * self.scale + self.offset

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        return (y - self.offset) / self.scale
