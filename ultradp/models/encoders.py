"""Observation encoders of UltraDP and its BC baseline (docs/control.md: O_t = (U_t, I_t, x_t, w_t)).

- **Ultrasound**: the landmark network's trunk (:mod:`ultradp.models.landmark`, heads removed)
  on the 128×128 B-mode frame, then a 1×1 reduction, flattening (position matters) and a
  linear layer. With ``freeze_us`` the trunk keeps its pretrained weights, so its feature maps
  can be computed once per frame and cached (training) or reused across the observation window
  (inference); the landmark heads read the same map, so the detector costs nothing extra.
- **Wrist RGB-D**: a ResNet-18-topology trunk on the 4-channel depth-masked image (RGB in
  [0, 1], depth in m divided by the mask's far limit), cropped to ``rgbd_crop`` of its side and
  resized to ``rgbd_px``. Trained end to end, or (``freeze_rgbd``) a pretrained trunk kept as it
  is, whose maps training caches for a few random crops per frame (Diffusion Policy's crop
  augmentation) while inference takes the centred crop.
- **Pose** and **wrench**: small MLPs on the normalised 9-D pose and 6-D wrench.

Ablations drop inputs by configuration: a dropped input has no encoder and adds nothing to the
condition vector, so a policy without it cannot depend on it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ultradp.models.landmark import standardise
from ultradp.models.resnet import ResNet18Trunk, group_norm

DEPTH_FAR_M = 0.18  # the wrist camera's depth mask keeps 0.07–0.18 m


def crop_side(width_px: int, crop: float) -> int:
    """The side (px) of the square crop that keeps ``crop`` of a ``width_px`` image's side."""
    return max(1, round(crop * width_px))


class MapProjection(nn.Sequential):
    """A feature map (B, C, h, w) → a vector: 1×1 reduction, GroupNorm, ReLU, flatten, linear."""

    def __init__(self, channels: int, cells: int, reduced: int, out_dim: int):
        super().__init__(
            nn.Conv2d(channels, reduced, 1),
            group_norm(reduced),
            nn.ReLU(inplace=True),
            nn.Flatten(),
            nn.Linear(reduced * cells, out_dim),
        )


def mlp(inputs: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, out_dim), nn.Mish(), nn.Linear(out_dim, out_dim))


class ObservationEncoder(nn.Module):
    """A window of observations → one condition vector (B, cond_dim)."""

    def __init__(
        self,
        n_obs: int,
        use_us: bool,
        use_rgbd: bool,
        use_pose: bool,
        use_wrench: bool,
        us_width: int,
        us_px: int,
        rgbd_px: int,
        rgbd_width: int,
        image_dim: int,
        low_dim: int,
        rgbd_crop: float = 1.0,
    ):
        super().__init__()
        self.use = {"us": use_us, "rgbd": use_rgbd, "pose": use_pose, "wrench": use_wrench}
        self.rgbd_px, self.rgbd_crop = rgbd_px, rgbd_crop
        per_step = 0
        if use_us:
            self.us_trunk = ResNet18Trunk(1, us_width)
            self.us_head = MapProjection(self.us_trunk.out_channels, max(1, (us_px // 32) ** 2), 16, image_dim)
            per_step += image_dim
        if use_rgbd:
            self.rgbd_trunk = ResNet18Trunk(4, rgbd_width)
            cells = max(1, (rgbd_px // 32) ** 2)
            self.rgbd_head = MapProjection(self.rgbd_trunk.out_channels, cells, 16, image_dim)
            per_step += image_dim
        if use_pose:
            self.pose_mlp = mlp(9, low_dim)
            per_step += low_dim
        if use_wrench:
            self.wrench_mlp = mlp(6, low_dim)
            per_step += low_dim
        if per_step == 0:
            raise ValueError("the observation encoder needs at least one input")
        self.cond_dim = n_obs * per_step

    def us_features(self, us: Tensor) -> Tensor:
        """B-mode frames (N, 1, H, W) in [0, 1] → trunk feature maps (the cacheable part)."""
        return self.us_trunk(standardise(us))

    def rgbd_input(self, rgbd: Tensor, corner: tuple[int, int] | None = None) -> Tensor:
        """(N, 4, h, w) RGB in [0, 1] and depth in m → the trunk's input at ``rgbd_px``: the
        crop of side ``crop_side(w)`` at pixel ``corner`` (row, column; None: centred)."""
        x = torch.cat([rgbd[:, :3], rgbd[:, 3:] / DEPTH_FAR_M], dim=1)
        side = crop_side(x.shape[-1], self.rgbd_crop)
        if side != x.shape[-1]:
            top, left = corner if corner is not None else ((x.shape[-2] - side) // 2, (x.shape[-1] - side) // 2)
            x = x[..., top : top + side, left : left + side]
        if x.shape[-1] != self.rgbd_px:
            x = F.interpolate(x, size=(self.rgbd_px, self.rgbd_px), mode="area")
        return x

    def rgbd_features(self, rgbd: Tensor, corner: tuple[int, int] | None = None) -> Tensor:
        """Wrist images (N, 4, h, w) → trunk feature maps (the cacheable part of a frozen trunk)."""
        return self.rgbd_trunk(self.rgbd_input(rgbd, corner))

    @staticmethod
    def _image_part(batch: dict[str, Tensor], name: str, trunk, head: nn.Module) -> Tensor:
        """One image input's features (B, n_obs, image_dim): from its cached maps
        (``<name>_features``) or from its images through ``trunk``."""
        if f"{name}_features" in batch:
            maps = batch[f"{name}_features"]
        else:
            b, n = batch[name].shape[:2]
            maps = trunk(batch[name].flatten(0, 1)).unflatten(0, (b, n))
        b, n = maps.shape[:2]
        return head(maps.flatten(0, 1).float()).unflatten(0, (b, n))

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """``batch``: ``us_features`` (B, n_obs, C, h, w) or ``us`` (B, n_obs, 1, H, W);
        ``rgbd_features`` (B, n_obs, C', h', w') or ``rgbd`` (B, n_obs, 4, h, w); ``pose``
        (B, n_obs, 9); ``wrench`` (B, n_obs, 6) — only the used ones."""
        parts = []
        for name, trunk, head in (("us", self.us_features, "us_head"), ("rgbd", self.rgbd_features, "rgbd_head")):
            if self.use[name]:
                parts.append(self._image_part(batch, name, trunk, getattr(self, head)))
        if self.use["pose"]:
            parts.append(self.pose_mlp(batch["pose"]))
        if self.use["wrench"]:
            parts.append(self.wrench_mlp(batch["wrench"]))
        return torch.cat(parts, dim=-1).flatten(1)
