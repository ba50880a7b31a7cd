"""The episode store: recorded episodes gathered into one zarr replay buffer, in Diffusion
Policy's layout, for training.

    <store>/data/<key>          every episode's rows concatenated over time
    <store>/meta/episode_ends   (n_episodes,) int64: end row (exclusive) of each episode
    <store> attrs               schema, keys and shapes, one metadata record per episode
                                (subject snapshot, seed, placement, policy, end reason,
                                verdict, source episode, the demonstrator's lapse times
                                ``lapses_t``), ``committed`` episode count
    <store>/normalization.json  per-dimension min, max, mean, std of actions and low-dimensional
                                observations (written by :meth:`ReplayBuffer.write_normalization`)

Keys: ``us`` (H×W uint8), ``rgb`` (H×W×3 uint8), ``depth`` (H×W uint16, 0.1 mm), ``pose`` (9),
``wrench`` (6), ``action`` (15: docs/control.md's A_t = (T_t⁻¹·T_{t+1} as position and 6-D rotation,
w_t), w_t the measured wrench), ``commanded_fz`` (the F_z the demonstrator requested for that
step, N; the measured one where no request ran), ``t`` (s), and the frame truth
``cca_in_image``, ``cca_column`` (for the landmark network's labels). An episode contributes
its frames from the start to the stop (the policy's ``done``; the retract that follows is not a
demonstration); its last frame, which has no next pose, is dropped.

Images are stored in chunks of a few rows (≈128 KiB, one decompression per training read)
gathered into shards (≈4 MiB files); low-dimensional keys in 1024-row chunks.

Appending writes an episode's rows first and commits it last (``meta/episode_ends`` and
``committed``), with zarr's atomic file writes, so a writer killed mid-episode leaves every
earlier episode intact; the partial one is detectable (``partial_rows``) and ignored.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from ultradp.data.episode import Episode, jsonable
from ultradp.geometry import pose9_from_transform, relative_pose, transform_from_pose9

SCHEMA = "ultradp.replay/1"
LOW_DIM_KEYS = ("pose", "wrench", "action", "commanded_fz")
NORMALIZATION_STATS = ("min", "max", "mean", "std")


class StoreError(ValueError):
    """The store at a path is missing, is something else, or does not match."""


def episode_pairs(episode: Episode) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """An episode's observation–action rows (docs/control.md) and its metadata record."""
    t = episode["obs/t"]
    stop_t = episode.attrs.get("summary", {}).get("stop_t_s")
    stop = int(np.searchsorted(t, stop_t + 1e-9)) if stop_t is not None else len(t)
    stop = min(stop, len(t))
    if stop < 2:
        raise StoreError(f"episode {episode.path} has fewer than two frames before its stop")
    poses = episode["obs/pose"][:stop]
    wrench = episode["obs/wrench"][:stop]
    actions = np.empty((stop - 1, 15))
    for k in range(stop - 1):
        rel = relative_pose(transform_from_pose9(poses[k]), transform_from_pose9(poses[k + 1]))
        actions[k, :9] = pose9_from_transform(rel)
        actions[k, 9:] = wrench[k]
    n = stop - 1
    rows = {
        "t": t[:n],
        "us": episode["obs/us"][:n],
        "rgb": episode["obs/rgb"][:n],
        "depth": episode["obs/depth"][:n],
        "pose": poses[:n],
        "wrench": wrench[:n],
        "action": actions,
        "commanded_fz": np.where(
            np.isfinite(commanded := episode["action/executed"][:n, 11]), commanded, wrench[:n, 2]
        ),
        "cca_in_image": episode["gt/cca_in_image"][:n],
        "cca_column": episode["gt/cca_column"][:n],
    }
    a = episode.attrs
    meta = {
        "source": str(episode.path),
        "subject": a["subject"],
        "seed": a["seed"],
        "placement": a["placement"],
        "policy": a["policy"],
        "end_reason": a.get("end_reason"),
        "verdict": a.get("verdict"),
        "length": n,
        "lapses_t": [lapse["t"] for lapse in a.get("policy_diagnostics", {}).get("lapses", [])],
    }
    return rows, meta


def _chunking(row_bytes: int) -> tuple[int, int]:
    """Rows per chunk and per shard for a key: a training sample reads a few neighbouring
    rows, so image chunks are small (≈128 KiB: one decompression per read) and gathered into
    shards (≈4 MiB files) to keep the file count low; low-dimensional keys, read whole, get
    1024-row chunks."""
    chunk = max(1, min(1024, (128 << 10) // max(1, row_bytes)))
    return chunk, chunk * 32


class ReplayBuffer:
    """A replay buffer on disk; ``create`` a new one or open an existing one."""

    def __init__(self, path: str | Path, group: zarr.Group):
        self.path = Path(path)
        self.group = group
        self.attrs = dict(group.attrs)

    @classmethod
    def create(cls, path: str | Path, overwrite: bool = False) -> ReplayBuffer:
        path = Path(path)
        if path.exists() and not overwrite:
            raise StoreError(f"{path} already exists; pass overwrite to replace it")
        group = zarr.open_group(str(path), mode="w")
        group.attrs.put({"schema": SCHEMA, "keys": {}, "episodes": [], "committed": 0})
        group.create_array("meta/episode_ends", shape=(0,), chunks=(1024,), dtype="i8")
        return cls(path, group)

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> ReplayBuffer:
        path = Path(path)
        if not path.exists():
            raise StoreError(f"no episode store at {path}")
        try:
            group = zarr.open_group(str(path), mode=mode)
            schema = group.attrs.get("schema")
        except Exception as error:  # zarr raises several kinds for a folder that is not a group
            raise StoreError(f"{path} is not an episode store ({type(error).__name__}: {error})") from None
        if schema != SCHEMA:
            raise StoreError(f"{path} holds something else (schema {schema!r}, expected {SCHEMA!r})")
        return cls(path, group)

    # ------------------------------------------------------------------ reading
    @property
    def n_episodes(self) -> int:
        return int(self.attrs["committed"])

    @property
    def episode_ends(self) -> np.ndarray:
        return self.group["meta/episode_ends"][: self.n_episodes]

    @property
    def n_rows(self) -> int:
        ends = self.episode_ends
        return int(ends[-1]) if len(ends) else 0

    @property
    def episodes(self) -> list[dict]:
        return self.attrs["episodes"][: self.n_episodes]

    def partial_rows(self) -> int:
        """Rows written beyond the last committed episode (a writer that was killed)."""
        keys = self.attrs["keys"]
        if not keys:
            return 0
        return max(self.group[f"data/{k}"].shape[0] for k in keys) - self.n_rows

    def episode(self, index: int) -> dict[str, np.ndarray]:
        ends = self.episode_ends
        if not 0 <= index < len(ends):
            raise IndexError(f"store {self.path} has {len(ends)} episodes; no episode {index}")
        start = int(ends[index - 1]) if index else 0
        return {k: self.group[f"data/{k}"][start : int(ends[index])] for k in self.attrs["keys"]}

    def array(self, key: str) -> zarr.Array:
        if key not in self.attrs["keys"]:
            raise StoreError(f"store {self.path} has no key {key!r}; keys: {', '.join(self.attrs['keys'])}")
        return self.group[f"data/{key}"]

    # ------------------------------------------------------------------ writing
    def append(self, rows: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        """Append one episode: rows first, then the commit."""
        keys = self.attrs["keys"]
        if not keys:
            keys = {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in rows.items()}
            for k, v in rows.items():
                chunk, shard = _chunking(v[0].nbytes)
                self.group.create_array(
                    f"data/{k}",
                    shape=(0, *v.shape[1:]),
                    chunks=(chunk, *v.shape[1:]),
                    shards=(shard, *v.shape[1:]),
                    dtype=v.dtype,
                )
            self.attrs["keys"] = keys
        if set(rows) != set(keys):
            raise StoreError(f"episode keys {sorted(rows)} do not match the store's {sorted(keys)} at {self.path}")
        for k, v in rows.items():
            spec = keys[k]
            if list(v.shape[1:]) != spec["shape"] or str(v.dtype) != spec["dtype"]:
                raise StoreError(
                    f"observation '{k}' has shape {list(v.shape[1:])} {v.dtype}, the store at {self.path} holds "
                    f"{spec['shape']} {spec['dtype']}"
                )
        start = self.n_rows
        for k, v in rows.items():
            array = self.group[f"data/{k}"]
            array.resize((start + len(v), *array.shape[1:]))
            array[start:] = v
        ends = self.group["meta/episode_ends"]
        n = self.n_episodes
        ends.resize((n + 1,))
        ends[n] = start + len(next(iter(rows.values())))
        self.attrs["episodes"] = [*self.episodes, jsonable(meta)]
        self.attrs["committed"] = n + 1
        self.group.attrs.put(self.attrs)

    def write_normalization(self) -> Path:
        """Per-dimension min, max, mean and standard deviation of the low-dimensional keys →
        ``normalization.json``."""
        stats = {}
        for key in LOW_DIM_KEYS:
            values = np.asarray(self.array(key)[: self.n_rows], dtype=np.float64)
            stats[key] = {name: getattr(values, name)(axis=0).tolist() for name in NORMALIZATION_STATS}
        path = self.path / "normalization.json"
        path.write_text(json.dumps({"schema": SCHEMA, "episodes": self.n_episodes, **stats}, indent=2) + "\n")
        return path

    def normalization(self) -> dict[str, dict[str, np.ndarray]]:
        path = self.path / "normalization.json"
        if not path.is_file():
            raise StoreError(f"no normalisation file at {path}; write it with ReplayBuffer.write_normalization()")
        document = json.loads(path.read_text())
        missing = [f"{k}.{s}" for k in LOW_DIM_KEYS for s in NORMALIZATION_STATS if s not in document.get(k, {})]
        if missing:
            raise StoreError(f"{path} lacks {', '.join(missing)}; rewrite it with ReplayBuffer.write_normalization()")
        return {k: {s: np.asarray(document[k][s]) for s in NORMALIZATION_STATS} for k in LOW_DIM_KEYS}
