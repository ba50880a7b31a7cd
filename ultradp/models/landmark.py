"""The landmark network (paper §Pretrain) and the detector built on it.

A ResNet-18-topology trunk (:mod:`ultradp.models.resnet`) over one B-mode frame, with two heads
on its last feature map: **presence** (a logit: is the CCA visible?) and **column** (where its
centre is, as a fraction of the image width, 0 = column 0, 1 = the last column). The column
head flattens a 1×1-reduced feature map instead of pooling it, so position survives.

The trunk's weights are what UltraDP's ultrasound encoder starts from (heads removed); the
detector gives the guidance term and the evaluation's "landmark distance to centre" the
artery's column. Inputs: uint8 frames (H × W) scaled to [0, 1] and standardised with the fixed
``IMAGE_MEAN`` / ``IMAGE_STD`` inside the network.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
from torch import Tensor, nn

from ultradp.documents import StrictModel, bounded
from ultradp.models.checkpoints import read_checkpoint
from ultradp.models.resnet import ResNet18Trunk, group_norm

FORMAT = "ultradp.landmark/1"
SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "landmark.pt"
IMAGE_MEAN, IMAGE_STD = 0.2, 0.2  # of B-mode frames in [0, 1] (dark tissue, bright boundaries)


class LandmarkConfig(StrictModel):
    """The landmark network's shape."""

    width: Annotated[int, bounded(8, 64, "channels", "trunk base width (ResNet-18 proper: 64)")] = 32
    image_height_px: Annotated[int, bounded(32, 512, "px", "input rows")] = 128
    image_width_px: Annotated[int, bounded(32, 512, "px", "input columns")] = 128
    head_channels: Annotated[int, bounded(4, 256, "channels", "1×1 reduction before the heads")] = 32
    hidden: Annotated[int, bounded(16, 2048, "units", "heads' hidden layer")] = 256


class LandmarkNet(nn.Module):
    """Frames (B, 1, H, W) in [0, 1] → (presence logit (B,), column fraction (B,) in [0, 1])."""

    def __init__(self, config: LandmarkConfig = LandmarkConfig()):
        super().__init__()
        self.config = config
        self.trunk = ResNet18Trunk(1, config.width)
        cells = (config.image_height_px // 32) * (config.image_width_px // 32)
        self.heads = nn.Sequential(
            nn.Conv2d(self.trunk.out_channels, config.head_channels, kernel_size=1),
            group_norm(config.head_channels),
            nn.ReLU(inplace=True),
            nn.Flatten(),
            nn.Linear(config.head_channels * cells, config.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.hidden, 2),
        )

    def features(self, frames: Tensor) -> Tensor:
        """The trunk's feature map (B, 8·width, H/32, W/32) of frames in [0, 1]."""
        return self.trunk(standardise(frames))

    def read_heads(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """(presence logit, column fraction) from the trunk's feature map."""
        out = self.heads(features)
        return out[:, 0], torch.sigmoid(out[:, 1])

    def forward(self, frames: Tensor) -> tuple[Tensor, Tensor]:
        return self.read_heads(self.features(frames))


def standardise(frames: Tensor) -> Tensor:
    """B-mode frames in [0, 1] → the trunk's input (fixed mean and spread)."""
    return (frames - IMAGE_MEAN) / IMAGE_STD


def stored_precision(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """A state dict with its floating-point tensors rounded through fp16, as checkpoints store them."""
    return {k: v.detach().to(torch.float16).float() if v.is_floating_point() else v for k, v in state.items()}


def save_checkpoint(net: LandmarkNet, path: Path, metadata: dict[str, Any]) -> Path:
    """The weights in fp16 (half the bytes; the network runs in fp32) with config and metadata."""
    state = {k: v.detach().to(torch.float16) if v.is_floating_point() else v for k, v in net.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": FORMAT, "config": net.config.model_dump(), "state_dict": state, "metadata": metadata}, path)
    return path


def load_checkpoint(path: str | Path = SHIPPED_WEIGHTS) -> tuple[LandmarkNet, dict[str, Any]]:
    """A landmark network (fp32, eval mode) and its checkpoint metadata."""
    document = read_checkpoint(Path(path), FORMAT, "landmark")
    net = LandmarkNet(LandmarkConfig.from_dict(document["config"]))
    net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in document["state_dict"].items()})
    return net.eval(), document["metadata"]


def frames_tensor(frames: np.ndarray) -> Tensor:
    """uint8 frames (H × W or B × H × W) → float (B, 1, H, W) in [0, 1]."""
    frames = np.asarray(frames)
    if frames.ndim == 2:
        frames = frames[None]
    return torch.from_numpy(frames.astype(np.float32) / 255.0)[:, None]


@dataclass(frozen=True)
class Landmark:
    """One frame's detection: ``found`` with the CCA centre's ``column`` (px), or not found."""

    found: bool
    column: float | None
    probability: float  # the presence head's probability


class LandmarkDetector:
    """The artery's column in B-mode frames, or "not found" (presence probability < threshold)."""

    def __init__(self, weights: str | Path = SHIPPED_WEIGHTS, threshold: float = 0.5):
        self.net, self.metadata = load_checkpoint(weights)
        self.threshold = threshold
        cfg = self.net.config
        self.shape = (cfg.image_height_px, cfg.image_width_px)

    @torch.inference_mode()
    def detect_batch(self, frames: np.ndarray) -> list[Landmark]:
        frames = np.asarray(frames)
        if frames.shape[-2:] != self.shape:
            raise ValueError(f"frames of shape {frames.shape[-2:]} given; the landmark network takes {self.shape}")
        logit, column = self.net(frames_tensor(frames))
        probability = torch.sigmoid(logit).numpy()
        columns = column.numpy() * (self.shape[1] - 1)
        return [
            Landmark(bool(p >= self.threshold), float(c) if p >= self.threshold else None, float(p))
            for p, c in zip(probability, columns, strict=True)
        ]

    def detect(self, frame: np.ndarray) -> Landmark:
        return self.detect_batch(np.asarray(frame)[None])[0]
