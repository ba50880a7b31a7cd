"""The conditional 1-D temporal U-Net of Diffusion Policy (Chi et al.), written for this project.

Input: a noisy action chunk (B, horizon, action_dim), the diffusion step k (B,), and a global
condition (B, cond_dim: the encoded observations). Output: the predicted noise, same shape as
the chunk. Structure: a sinusoidal step embedding (→ MLP) joined to the condition; residual
blocks of two (Conv1d → GroupNorm → Mish) whose features are scaled and shifted by FiLM from
that joint vector; down-sampling by strided convolution between levels, up-sampling by
transposed convolution, skip connections; kernel 5, GroupNorm groups 8.

Its convolutions are :class:`Conv1d`: ``nn.Conv1d``'s weights and result, computed as one
matrix product (docs/policy.md, "Threads").
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, k: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=k.device) / (half - 1))
        angles = k.float()[:, None] * freqs[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1d(nn.Conv1d):
    """``nn.Conv1d`` (bias, no dilation or groups) as one matrix product of the unfolded input
    (B·L_out × C_in·k) with the weights (C_in·k × C_out): the same parameters and, to float
    rounding (under 1e-6 relative), the same result. For the one-sample, 4–16-step chunks of
    inference, torch's own CPU path (an im2col kernel chosen below two samples) is 1.7–5× slower
    than the product in the layers of 128 channels and more (faster in the narrow first ones),
    the whole U-Net 1.35–1.5× slower; in training (256 chunks) the product is about 10 % faster
    than oneDNN's kernel."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, padding: int = 0):
        super().__init__(cin, cout, kernel, stride=stride, padding=padding)

    def forward(self, x: Tensor) -> Tensor:
        (kernel,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        windows = F.pad(x, (pad, pad)).unfold(2, kernel, stride)  # B × C_in × L_out × k
        batch, cin, length, _ = windows.shape
        rows = windows.transpose(1, 2).reshape(batch * length, cin * kernel)
        out = torch.addmm(self.bias, rows, self.weight.view(self.out_channels, -1).t())
        return out.view(batch, length, self.out_channels).transpose(1, 2)


class ConvBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int):
        super().__init__(Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the condition scales and shifts the first one's output per channel."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.first, self.second = ConvBlock(cin, cout, kernel, groups), ConvBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, shift = self.film(cond)[:, :, None].chunk(2, dim=1)
        return self.second(self.first(x) * scale + shift) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...] = (64, 128, 256),
        step_embed_dim: int = 128,
        kernel: int = 5,
        groups: int = 8,
    ):
        super().__init__()
        self.step_embedding = nn.Sequential(
            SinusoidalEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        c = step_embed_dim + cond_dim
        dims = [action_dim, *down_dims]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == len(down_dims) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResidualBlock(cin, cout, c, kernel, groups),
                        FiLMResidualBlock(cout, cout, c, kernel, groups),
                        nn.Identity() if last else Conv1d(cout, cout, 3, stride=2, padding=1),
                    ]
                )
            )
        mid = down_dims[-1]
        self.middle = nn.ModuleList([FiLMResidualBlock(mid, mid, c, kernel, groups) for _ in range(2)])
        self.up = nn.ModuleList()
        for cout, cin in zip(reversed(down_dims[:-1]), reversed(down_dims[1:]), strict=True):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResidualBlock(2 * cin, cout, c, kernel, groups),
                        FiLMResidualBlock(cout, cout, c, kernel, groups),
                        nn.ConvTranspose1d(cout, cout, 4, stride=2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(
            ConvBlock(down_dims[0], down_dims[0], kernel, groups), Conv1d(down_dims[0], action_dim, 1)
        )

    def forward(self, sample: Tensor, k: Tensor, cond: Tensor) -> Tensor:
        """``sample`` (B, horizon, action_dim), ``k`` (B,) or scalar, ``cond`` (B, cond_dim)."""
        if k.ndim == 0:
            k = k.expand(sample.shape[0])
        c = torch.cat([self.step_embedding(k), cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, c), c)
            skips.append(x)
            x = downsample(x)
        for block in self.middle:
            x = block(x, c)
        for first, second, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(second(first(x, c), c))
        return self.final(x).transpose(1, 2)
