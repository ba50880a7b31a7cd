"""The networks of UltraDP and of its behaviour-cloning baseline, from one typed configuration.

Both encode the observation window with :class:`~ultradp.models.encoders.ObservationEncoder`.
**UltraDP** (``kind = "diffusion"``) denoises a noisy normalised action chunk with the
conditional 1-D U-Net (DDPM training, docs/policy.md), predicting either its noise
(``prediction = "epsilon"``) or the clean chunk itself (``"sample"``, decision 53); **BC**
(``kind = "bc"``) regresses the normalised chunk directly with an MLP and a mean-squared error.
"""

from __future__ import annotations

from typing import Annotated, Literal

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor, nn

from ultradp.control.actions import ACTION_DIM
from ultradp.documents import StrictModel, bounded
from ultradp.models.encoders import ObservationEncoder
from ultradp.models.unet1d import ConditionalUnet1D


class PolicyNetConfig(StrictModel):
    """Inputs, encoders, the denoiser and the chunk."""

    kind: Literal["diffusion", "bc"] = "diffusion"
    n_obs: Annotated[int, bounded(1, 8, "steps", "observation horizon")] = 2
    horizon: Annotated[int, bounded(4, 64, "steps", "prediction horizon (actions per chunk)")] = 16
    n_exec: Annotated[int, bounded(1, 16, "steps", "actions executed per chunk")] = 4
    use_us: bool = True
    use_rgbd: bool = True
    use_pose: bool = True
    use_wrench: bool = True
    us_width: Annotated[int, bounded(8, 64, "channels", "ultrasound trunk width (the landmark network's)")] = 32
    us_px: Annotated[int, bounded(32, 512, "px", "B-mode frame side (the landmark network's input)")] = 128
    freeze_us: bool = True  # the pretrained trunk stays as it is (features cached in training)
    rgbd_px: Annotated[int, bounded(32, 256, "px", "wrist image side after resizing")] = 64
    rgbd_width: Annotated[int, bounded(8, 64, "channels", "wrist trunk width")] = 16
    # A pretrained wrist trunk kept as it is (TrainConfig.rgbd_trunk; its maps cached in training).
    freeze_rgbd: bool = False
    rgbd_crop: Annotated[float, bounded(0.5, 1.0, "", "wrist image's side kept (random crops or centred)")] = 1.0
    image_dim: Annotated[int, bounded(8, 512, "", "features per image per step")] = 64
    low_dim: Annotated[int, bounded(8, 256, "", "features of pose and of wrench per step")] = 32
    down_dims: list[int] = [64, 128, 256]
    step_embed_dim: Annotated[int, bounded(16, 512, "", "diffusion-step embedding")] = 64
    kernel: Annotated[int, bounded(3, 9, "", "U-Net kernel")] = 5
    # What the denoiser predicts: the noise (ε) or the clean chunk ("sample", decision 53).
    prediction: Literal["epsilon", "sample"] = "epsilon"
    train_steps: Annotated[int, bounded(10, 1000, "steps", "DDPM training steps")] = 100
    inference_steps: Annotated[int, bounded(1, 100, "steps", "DDIM steps at inference")] = 8
    bc_hidden: Annotated[int, bounded(32, 4096, "", "BC head's hidden width")] = 512


# The clean-sample estimate is clipped to ±CLIP: actions are standardised (decision 26). In the
# default store every translation and wrench value lies within ±10.7 σ; only the near-constant
# entries of the relative rotation reach further (up to 28.8 σ in 0.1 % of rows, where 12 σ is
# within 3·10⁻⁴ of the value).
CLIP = 12.0


def ddpm_scheduler(config: PolicyNetConfig) -> DDPMScheduler:
    """Training noise schedule: DDPM, squared-cosine betas, the configured prediction, clipped samples."""
    return DDPMScheduler(
        num_train_timesteps=config.train_steps,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        clip_sample_range=CLIP,
        prediction_type=config.prediction,
    )


def ddim_scheduler(config: PolicyNetConfig) -> DDIMScheduler:
    """The inference sampler: DDIM (η = 0) over ``inference_steps`` of the same schedule."""
    scheduler = DDIMScheduler(
        num_train_timesteps=config.train_steps,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        clip_sample_range=CLIP,
        prediction_type=config.prediction,
        set_alpha_to_one=True,
    )
    scheduler.set_timesteps(config.inference_steps)
    return scheduler


def weighted_mse(prediction: Tensor, target: Tensor, weight: Tensor | None) -> Tensor:
    """Mean squared error of (B, horizon, D) tensors, each action counted by its weight (B, horizon)."""
    if weight is None:
        return F.mse_loss(prediction, target)
    squared = ((prediction - target) ** 2).mean(dim=-1)
    return (squared * weight).sum() / weight.sum().clamp_min(1.0)


class PolicyNet(nn.Module):
    def __init__(self, config: PolicyNetConfig):
        super().__init__()
        self.config = c = config
        self.encoder = ObservationEncoder(
            c.n_obs,
            c.use_us,
            c.use_rgbd,
            c.use_pose,
            c.use_wrench,
            c.us_width,
            c.us_px,
            c.rgbd_px,
            c.rgbd_width,
            c.image_dim,
            c.low_dim,
            c.rgbd_crop,
        )
        if c.use_us and c.freeze_us:
            self.encoder.us_trunk.requires_grad_(False)
        if c.use_rgbd and c.freeze_rgbd:
            self.encoder.rgbd_trunk.requires_grad_(False)
        if c.kind == "diffusion":
            self.denoiser = ConditionalUnet1D(
                ACTION_DIM, self.encoder.cond_dim, tuple(c.down_dims), c.step_embed_dim, c.kernel
            )
        else:
            self.regressor = nn.Sequential(
                nn.Linear(self.encoder.cond_dim, c.bc_hidden),
                nn.Mish(),
                nn.Linear(c.bc_hidden, c.bc_hidden),
                nn.Mish(),
                nn.Linear(c.bc_hidden, c.horizon * ACTION_DIM),
            )

    def forward(self, batch: dict[str, Tensor], scheduler: DDPMScheduler | None, generator: torch.Generator) -> Tensor:
        """The training loss of one batch (``action`` normalised, B × horizon × 15): the mean
        squared error over the actions that ``action_weight`` (B × horizon, if given) keeps."""
        cond = self.encoder(batch)
        target = batch["action"]
        weight = batch.get("action_weight")
        if self.config.kind == "bc":
            return weighted_mse(self.regress(cond), target, weight)
        noise = torch.randn(target.shape, generator=generator)
        k = torch.randint(0, self.config.train_steps, (target.shape[0],), generator=generator)
        noisy = scheduler.add_noise(target, noise, k)
        goal = noise if self.config.prediction == "epsilon" else target
        return weighted_mse(self.denoiser(noisy, k, cond), goal, weight)

    def regress(self, cond: Tensor) -> Tensor:
        return self.regressor(cond).view(-1, self.config.horizon, ACTION_DIM)
