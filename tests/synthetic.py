"""A synthetic replay buffer for tests of training code: random smooth trajectories with
consistent relative-pose actions and random images (no simulation)."""

from pathlib import Path

import numpy as np

from ultradp.data.store import ReplayBuffer
from ultradp.geometry import pose9_from_transform, relative_pose, rot_x, rot_z, transform

H = W = 32


def episode_rows(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """A random smooth trajectory with its relative-pose actions, and random images."""
    steps = np.cumsum(rng.normal(0, 0.002, (n + 1, 3)), axis=0) + [0.5, 0.0, 0.3]
    T = [transform(rot_z(0.1 * k / n) @ rot_x(np.pi), p) for k, p in enumerate(steps)]
    poses = np.stack([pose9_from_transform(t) for t in T])
    wrench = rng.normal(0, 1, (n + 1, 6)) + [0, 0, 2.5, 0, 0, 0]
    actions = np.stack([np.r_[pose9_from_transform(relative_pose(T[k], T[k + 1])), wrench[k]] for k in range(n)])
    depth = rng.integers(0, 1800, (n, H, W)).astype(np.uint16)
    depth[:, :, : W // 4] = 0  # masked background
    return {
        "t": np.arange(n) * 0.1,
        "us": rng.integers(0, 256, (n, H, W), dtype=np.uint8),
        "rgb": rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8),
        "depth": depth,
        "pose": poses[:n],
        "wrench": wrench[:n],
        "action": actions,
        "commanded_fz": 2.5 + 0.2 * np.sin(np.arange(n) * 0.05),  # smooth, unlike the measured F_z
        "cca_in_image": np.ones(n, dtype=bool),
        "cca_column": np.full(n, 64.0),
    }


def synthetic_store(
    path: Path,
    lengths=(30, 45, 25),
    seed: int = 0,
    lapses: dict[int, list[float]] | None = None,
    failed: tuple[int, ...] = (),
) -> Path:
    """Episodes of these lengths; ``lapses``: per episode, the demonstrator's lapse times (s);
    ``failed``: the episodes whose verdict is a failure (the others passed)."""
    store = ReplayBuffer.create(path)
    rng = np.random.default_rng(seed)
    for i, n in enumerate(lengths):
        store.append(
            episode_rows(rng, n),
            {
                "subject": {"id": f"s{i}"},
                "seed": i,
                "length": n,
                "verdict": {"success": i not in failed},
                "lapses_t": (lapses or {}).get(i, []),
            },
        )
    store.write_normalization()
    return path
