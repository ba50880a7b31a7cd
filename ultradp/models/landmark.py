"""The landmark network (paper §Pretrain) and the detector built on it.

A ResNet-18-topology trunk (:mod:`ultradp.models.resnet`) over one B-mode frame, with two pairs
of heads on its last feature map, each flattening a 1×1-reduced map (not pooling it, so
position survives):

- the **artery heads**: *presence* (a logit: is the CCA visible?) and *column* (where its centre
  is, as a fraction of the image width, 0 = column 0, 1 = the last column);
- the **bifurcation heads**: *in view* (a logit: does the image show the bifurcation, two
  separate arterial lumens?) and *offset* (the image plane's signed distance along the CCA to
  the bifurcation, m, clipped to ±``BIFURCATION_WINDOW_M``: −15 mm and below is "still well
  below it", +15 mm and above "well past it").

The trunk and the artery heads are what a policy reads (UltraDP's ultrasound encoder is the
frozen trunk, guidance the artery heads), so :func:`artery_detector_sha256` names them; the
bifurcation heads are trained on the frozen trunk (docs/policy.md, "Stopping") and can be
retrained without touching any policy. Inputs: uint8 frames (H × W) scaled to [0, 1] and
standardised with the fixed ``IMAGE_MEAN`` / ``IMAGE_STD`` inside the network.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
from torch import Tensor, nn

from ultradp.documents import StrictModel, bounded
from ultradp.models.checkpoints import read_checkpoint
from ultradp.models.resnet import ResNet18Trunk, group_norm

FORMAT = "ultradp.landmark/2"  # /1 had no bifurcation heads
SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "landmark.pt"
IMAGE_MEAN, IMAGE_STD = 0.2, 0.2  # of B-mode frames in [0, 1] (dark tissue, bright boundaries)
BIFURCATION_WINDOW_M = 0.015  # the offset head's range: ± this far along the CCA from the bifurcation


class LandmarkConfig(StrictModel):
    """The landmark network's shape."""

    width: Annotated[int, bounded(8, 64, "channels", "trunk base width (ResNet-18 proper: 64)")] = 32
    image_height_px: Annotated[int, bounded(32, 512, "px", "input rows")] = 128
    image_width_px: Annotated[int, bounded(32, 512, "px", "input columns")] = 128
    head_channels: Annotated[int, bounded(4, 256, "channels", "1×1 reduction before the heads")] = 32
    hidden: Annotated[int, bounded(16, 2048, "units", "heads' hidden layer")] = 256


class LandmarkNet(nn.Module):
    """Frames (B, 1, H, W) in [0, 1] → (presence logit (B,), column fraction (B,) in [0, 1]);
    :meth:`read_bifurcation` reads the bifurcation heads from the same feature map."""

    def __init__(self, config: LandmarkConfig = LandmarkConfig()):
        super().__init__()
        self.config = config
        self.trunk = ResNet18Trunk(1, config.width)
        self.heads = self._head_pair()  # the artery: presence, column
        self.bifurcation_heads = self._head_pair()  # the bifurcation: in view, offset

    def _head_pair(self) -> nn.Sequential:
        c = self.config
        cells = (c.image_height_px // 32) * (c.image_width_px // 32)
        return nn.Sequential(
            nn.Conv2d(self.trunk.out_channels, c.head_channels, kernel_size=1),
            group_norm(c.head_channels),
            nn.ReLU(inplace=True),
            nn.Flatten(),
            nn.Linear(c.head_channels * cells, c.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(c.hidden, 2),
        )

    def features(self, frames: Tensor) -> Tensor:
        """The trunk's feature map (B, 8·width, H/32, W/32) of frames in [0, 1]."""
        return self.trunk(standardise(frames))

    def read_heads(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """(presence logit, column fraction) from the trunk's feature map."""
        out = self.heads(features)
        return out[:, 0], torch.sigmoid(out[:, 1])

    def read_bifurcation(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """(bifurcation-in-view logit, offset to the bifurcation in m, within ±``BIFURCATION_WINDOW_M``)."""
        out = self.bifurcation_heads(features)
        return out[:, 0], BIFURCATION_WINDOW_M * torch.tanh(out[:, 1])

    def forward(self, frames: Tensor) -> tuple[Tensor, Tensor]:
        return self.read_heads(self.features(frames))


def artery_detector_sha256(net: LandmarkNet) -> str:
    """The sha256 of the trunk's and the artery heads' weights as stored (fp16): what a policy
    trained on this network reads. Retraining the bifurcation heads leaves it unchanged."""
    digest = hashlib.sha256()
    for key, value in sorted(net.state_dict().items()):
        if key.startswith(("trunk.", "heads.")):
            stored = value.detach().to(torch.float16) if value.is_floating_point() else value
            digest.update(key.encode())
            digest.update(stored.contiguous().cpu().numpy().tobytes())
    return digest.hexdigest()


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


def load_artery_detector(path: str | Path) -> tuple[LandmarkNet, dict[str, Any]]:
    """A landmark network with the trunk and artery heads of ``path`` (a checkpoint of this
    format or of ``ultradp.landmark/1``, before the bifurcation heads) and fresh bifurcation
    heads: where a pretraining run's second stage starts from (:mod:`ultradp.train.pretrain`)."""
    path = Path(path)
    try:
        document = read_checkpoint(path, FORMAT, "landmark")
    except ValueError:
        document = read_checkpoint(path, "ultradp.landmark/1", "landmark")
    net = LandmarkNet(LandmarkConfig.from_dict(document["config"]))
    state = {k: v.float() for k, v in document["state_dict"].items() if k.startswith(("trunk.", "heads."))}
    missing, unexpected = net.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("bifurcation_heads.") for k in missing):
        raise ValueError(
            f"{path} does not hold a whole artery detector (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    return net.eval(), document["metadata"]


def frames_tensor(frames: np.ndarray) -> Tensor:
    """uint8 frames (H × W or B × H × W) → float (B, 1, H, W) in [0, 1]."""
    frames = np.asarray(frames)
    if frames.ndim == 2:
        frames = frames[None]
    return torch.from_numpy(frames.astype(np.float32) / 255.0)[:, None]


@dataclass(frozen=True)
class Landmark:
    """One frame's detection: ``found`` with the CCA centre's ``column`` (px), or not found;
    and what the bifurcation heads read."""

    found: bool
    column: float | None
    probability: float  # the presence head's probability
    bifurcation_probability: float  # the in-view head's probability
    bifurcation_offset_m: float  # the offset head's reading (m, within ±BIFURCATION_WINDOW_M)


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
        features = self.net.features(frames_tensor(frames))
        logit, column = self.net.read_heads(features)
        bifurcation_logit, offset = self.net.read_bifurcation(features)
        probability = torch.sigmoid(logit).numpy()
        columns = column.numpy() * (self.shape[1] - 1)
        return [
            Landmark(bool(p >= self.threshold), float(c) if p >= self.threshold else None, float(p), float(b), float(o))
            for p, c, b, o in zip(
                probability, columns, torch.sigmoid(bifurcation_logit).numpy(), offset.numpy(), strict=True
            )
        ]

    def detect(self, frame: np.ndarray) -> Landmark:
        return self.detect_batch(np.asarray(frame)[None])[0]
