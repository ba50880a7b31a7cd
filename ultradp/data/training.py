"""The training dataset: a replay buffer's observation–action windows as torch tensors.

One sample (docs/control.md, the paper's eq. 2–3) at row t of an episode:

    us      (n_obs, 1, H, W)  float32 in [0, 1]: the B-mode images (or, given cached trunk
                              features, ``us_features`` (n_obs, C, h, w) instead)
    rgbd    (n_obs, 4, h, w)  float32: the depth-masked wrist image, RGB in [0, 1] and depth
                              in m, both 0 outside the mask (as ``Observation.rgbd``; or, given
                              a frozen wrist trunk's cached maps, ``rgbd_features`` (n_obs, C, h,
                              w) of one crop: a random one of the cached crops with ``augment``,
                              else the centred one)
    pose    (n_obs, 9)        the probe pose in world, min-max normalised (6-D rotation kept)
    wrench  (n_obs, 6)        the recorded contact wrench, min-max normalised
    action  (horizon, 15)     A_t … A_{t+H−1}: relative pose (probe frame at each step) and
                              wrench, standardised in every dimension (:func:`make_normalizers`);
                              with ``force_label = "commanded"`` its F_z is the force the
                              demonstrator requested (``commanded_fz``), not the measured one,
                              whose breathing and sensor noise a policy would otherwise learn to
                              request (normalised with that label's own statistics)
    action_weight (horizon,)  1, or 0 for an action within ``lapse_mask_s`` after one of the
                              demonstrator's logged lapses (a slip or a roll it makes on
                              purpose, docs/expert.md): the loss learns the recovery, not the slip

Windows are padded at episode edges as :class:`~ultradp.data.sequences.SequenceSampler`
documents. With ``augment``, every sample's pose window is moved by one random rigid transform
(the paper's augmentation): absolute poses change, the relative actions stay consistent.
``approach`` flags the samples of the in-air approach: the rows before the episode's recorded
F_z first exceeds ``CONTACT_N`` (:class:`WeightedEpochSampler` can draw them more often).
Image arrays are read from the zarr store on demand (small chunks make that one
decompression per key); the low-dimensional keys are held in memory. :func:`passed_episodes`
chooses the demonstrations the judge passed.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from ultradp.control.actions import FZ_INDEX
from ultradp.data.episode import DEPTH_SCALE_M
from ultradp.data.sequences import ROTATION_DIMS, AffineNormalizer, SequenceSampler, augment_poses
from ultradp.data.store import LOW_DIM_KEYS, ReplayBuffer, StoreError
from ultradp.task import CONTACT_N

LOW_DIM_SHAPES = {"pose": [9], "wrench": [6], "action": [15]}


def make_normalizers(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, AffineNormalizer]:
    """The normalisers of ``pose`` and ``wrench`` (min-max to [−1, 1], the absolute pose's 6-D
    rotation kept as it is) and of ``action`` (standardised, decision 26: per-step motions are
    a few tenths of a millimetre beside rare jumps of several, so min-max would squeeze the
    motion that matters into a few hundredths of the range)."""
    s = {k: {name: np.asarray(v) for name, v in d.items()} for k, d in stats.items()}
    return {
        "pose": AffineNormalizer.min_max(s["pose"]["min"], s["pose"]["max"], keep=ROTATION_DIMS),
        "wrench": AffineNormalizer.min_max(s["wrench"]["min"], s["wrench"]["max"], keep=None),
        "action": AffineNormalizer.standard(s["action"]["mean"], s["action"]["std"]),
    }


def normalizers(store: ReplayBuffer) -> dict[str, AffineNormalizer]:
    """The store's normalisers for ``pose``, ``wrench`` and ``action``."""
    return make_normalizers(store.normalization())


def label_statistics(stats: dict[str, dict[str, np.ndarray]], force_label: str) -> dict[str, dict[str, np.ndarray]]:
    """The store's statistics with the action's F_z statistics those of the chosen force label."""
    if force_label == "measured":
        return stats
    action = {name: np.array(v, dtype=np.float64) for name, v in stats["action"].items()}
    for name in action:
        action[name][FZ_INDEX] = float(np.asarray(stats["commanded_fz"][name]))
    return {**stats, "action": action}


def masked_rgbd(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Stored wrist frames (N, h, w, 3) uint8 and (N, h, w) uint16 → (N, 4, h, w) float32 as
    ``Observation.rgbd`` carries them (RGB in [0, 1], depth in m, both 0 outside the mask)."""
    rgb = rgb.astype(np.float32) / 255.0
    depth = depth.astype(np.float32) * np.float32(DEPTH_SCALE_M)
    rgb[depth == 0] = 0.0
    return np.ascontiguousarray(np.concatenate([rgb, depth[..., None]], axis=-1).transpose(0, 3, 1, 2))


class DemonstrationDataset(Dataset):
    """Every row of the chosen episodes of a store as one training sample.

    ``image_shapes`` (optional) is what the model expects, e.g. ``{"us": (128, 128), "rgb":
    (128, 128, 3)}``; a store recorded at another size is refused with both shapes named.
    """

    def __init__(
        self,
        store: str | Path,
        n_obs: int = 2,
        horizon: int = 16,
        episodes: Sequence[int] | None = None,
        augment: bool = False,
        image_shapes: dict[str, tuple[int, ...]] | None = None,
        us_features: np.ndarray | None = None,
        lapse_mask_s: float = 0.0,
        force_label: str = "measured",
        rgbd_features: np.ndarray | None = None,
    ):
        self.buffer = ReplayBuffer.open(store)
        self.path = self.buffer.path
        if self.buffer.n_episodes == 0:
            raise StoreError(f"the store at {self.path} holds no committed episode")
        keys = self.buffer.attrs["keys"]
        for key, shape in {**LOW_DIM_SHAPES, **(image_shapes or {})}.items():
            if key not in keys:
                raise StoreError(f"the store at {self.path} has no key {key!r}")
            if keys[key]["shape"] != list(shape):
                raise StoreError(
                    f"observation '{key}' in the store at {self.path} has shape {keys[key]['shape']}, "
                    f"expected {list(shape)}"
                )
        if force_label not in ("measured", "commanded"):
            raise ValueError(f"force_label must be 'measured' or 'commanded', got {force_label!r}")
        self.force_label = force_label
        self.statistics = label_statistics(self.buffer.normalization(), force_label)  # what the loss sees
        self.normalizers = make_normalizers(self.statistics)
        self.n_obs, self.horizon, self.augment = n_obs, horizon, augment
        ends = self.buffer.episode_ends
        self.sampler = SequenceSampler(ends, n_obs, horizon)
        chosen = range(len(ends)) if episodes is None else episodes
        starts = np.r_[0, ends[:-1]]
        self.rows = np.concatenate([np.arange(starts[e], ends[e]) for e in chosen]).astype(np.int64)
        n = self.buffer.n_rows
        self._low = {k: np.asarray(self.buffer.array(k)[:n], dtype=np.float64) for k in LOW_DIM_KEYS}
        self.approach = np.concatenate([self._before_contact(starts[e], ends[e]) for e in chosen])
        self.masked = np.zeros(n, dtype=bool)  # per store row: an action inside a lapse's window
        t = np.asarray(self.buffer.array("t")[:n])
        for e, meta in enumerate(self.buffer.episodes):
            rows = slice(int(starts[e]), int(ends[e]))
            for lapse_t in meta.get("lapses_t", []):
                self.masked[rows] |= (t[rows] >= lapse_t - 1e-9) & (t[rows] < lapse_t + lapse_mask_s)
        if us_features is not None and len(us_features) != n:
            raise StoreError(f"{len(us_features)} cached ultrasound features for the {n} rows of {self.path}")
        self.us_features = us_features
        if rgbd_features is not None and len(rgbd_features) != n:
            raise StoreError(f"{len(rgbd_features)} cached wrist features for the {n} rows of {self.path}")
        self.rgbd_features = rgbd_features  # (rows, 1 + crops, C, h, w): the centred crop first
        self._images: dict | None = None  # opened in the process that reads (zarr's I/O thread does not survive a fork)
        self._images_pid = -1

    def __len__(self) -> int:
        return len(self.rows)

    def _before_contact(self, start: int, end: int) -> np.ndarray:
        """Per row of the episode at rows [start, end): before its recorded F_z first exceeds
        ``CONTACT_N`` (all of an episode that never touched)."""
        touching = self._low["wrench"][start:end, 2] > CONTACT_N
        first = int(np.argmax(touching)) if touching.any() else end - start
        return np.arange(end - start) < first

    def __getstate__(self) -> dict:
        return {**self.__dict__, "buffer": None, "_images": None, "_images_pid": -1}

    def _read(self, key: str, rows: np.ndarray) -> np.ndarray:
        if self._images_pid != os.getpid():
            buffer = ReplayBuffer.open(self.path)
            self._images = {k: buffer.array(k) for k in ("us", "rgb", "depth")}
            self._images_pid = os.getpid()
        lo = int(rows.min())
        block = self._images[key][lo : int(rows.max()) + 1]
        return block[rows - lo]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        row = int(self.rows[index])
        window = self.sampler.window(row)
        sample = self.sampler.sample(row, self._low, ("pose", "wrench"))
        if self.force_label == "commanded":
            sample["action"][:, FZ_INDEX] = self._low["commanded_fz"][window.action_rows]
        pose = sample["pose"]
        if self.augment:
            pose = augment_poses(pose, np.random.default_rng(int(torch.randint(2**62, ()).item())))
        if self.rgbd_features is not None:
            crops = self.rgbd_features.shape[1] - 1
            crop = int(torch.randint(1, crops + 1, ()).item()) if self.augment and crops else 0
            wrist = {"rgbd_features": torch.from_numpy(np.ascontiguousarray(self.rgbd_features[window.obs_rows, crop]))}
        else:
            rgbd = masked_rgbd(self._read("rgb", window.obs_rows), self._read("depth", window.obs_rows))
            wrist = {"rgbd": torch.from_numpy(rgbd)}
        n = self.normalizers
        if self.us_features is not None:
            us = {"us_features": torch.from_numpy(np.ascontiguousarray(self.us_features[window.obs_rows]))}
        else:
            us = {"us": torch.from_numpy(self._read("us", window.obs_rows)[:, None].astype(np.float32) / 255.0)}
        return {
            **us,
            **wrist,
            "pose": torch.from_numpy(n["pose"].normalize(pose).astype(np.float32)),
            "wrench": torch.from_numpy(n["wrench"].normalize(sample["wrench"]).astype(np.float32)),
            "action": torch.from_numpy(n["action"].normalize(sample["action"]).astype(np.float32)),
            "action_weight": torch.from_numpy((~self.masked[window.action_rows]).astype(np.float32)),
        }


def passed_episodes(store: ReplayBuffer, episodes: Sequence[int]) -> list[int]:
    """Those of ``episodes`` whose demonstration the judge passed (verdict ``success``)."""
    records = store.episodes
    return [e for e in episodes if (records[e].get("verdict") or {}).get("success")]


def split_episodes(n_episodes: int, validation_fraction: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """A seeded split of episode indices into training and validation (by episode, never by row)."""
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = int(round(n_episodes * validation_fraction))
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


class WeightedEpochSampler(Sampler[int]):
    """Each epoch, ``len(weights) // world`` sample indices drawn with replacement in proportion
    to ``weights``; process ``rank`` of ``world`` makes its own draw, seeded by (``seed``, epoch,
    rank), so the processes of a distributed run see different samples and a resumed run the
    same ones. ``set_epoch`` moves to the next epoch's draw."""

    def __init__(self, weights: np.ndarray, rank: int = 0, world: int = 1, seed: int = 0):
        self.weights = torch.as_tensor(np.asarray(weights, dtype=np.float64))
        if self.weights.ndim != 1 or len(self.weights) < world or not bool(torch.all(self.weights > 0)):
            raise ValueError(f"sample weights must be positive, one per sample, at least {world}")
        self.rank, self.world, self.seed, self.epoch = rank, world, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.weights) // self.world

    def __iter__(self):
        generator = torch.Generator().manual_seed((self.seed * 100_003 + self.epoch) * 1_009 + self.rank)
        return iter(torch.multinomial(self.weights, len(self), replacement=True, generator=generator).tolist())


def training_loader(
    dataset: Dataset, batch_size: int = 64, workers: int = 2, seed: int = 0, shuffle: bool = True
) -> DataLoader:
    """The training loader: shuffled, seeded, ``workers`` processes that stay alive across epochs."""
    generator = torch.Generator().manual_seed(seed)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        num_workers=workers,
        generator=generator,
        persistent_workers=workers > 0,
        drop_last=shuffle,
        pin_memory=False,
    )
