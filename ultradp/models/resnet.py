"""The image trunk: ResNet-18's topology with GroupNorm and a chosen base width.

Stem (7×7 convolution, stride 2, and 3×3 max-pool, stride 2), then four stages of two basic
residual blocks (torchvision's ``BasicBlock``) with strides 1, 2, 2, 2 and widths w, 2w, 4w,
8w: a 128×128 image becomes an (8w × 4 × 4) feature map. ResNet-18 proper is w = 64; GroupNorm
replaces BatchNorm because BatchNorm and the EMA of diffusion-policy training do not mix
(Chi et al.), and it makes the trunk indifferent to batch size.
"""

from __future__ import annotations

from functools import partial

from torch import Tensor, nn
from torchvision.models.resnet import BasicBlock, conv1x1


def group_norm(channels: int, groups: int = 8) -> nn.GroupNorm:
    return nn.GroupNorm(min(groups, channels), channels)


class ResNet18Trunk(nn.Module):
    """Images (B, in_channels, H, W) → feature maps (B, 8·width, H/32, W/32)."""

    def __init__(self, in_channels: int = 1, width: int = 32, norm_groups: int = 8):
        super().__init__()
        norm = partial(group_norm, groups=norm_groups)
        self.out_channels = 8 * width
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, width, kernel_size=7, stride=2, padding=3, bias=False),
            norm(width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
        )
        stages, channels = [], width
        for k, stride in enumerate((1, 2, 2, 2)):
            planes = width * 2**k
            downsample = None
            if stride != 1 or channels != planes:
                downsample = nn.Sequential(conv1x1(channels, planes, stride), norm(planes))
            stages.append(
                nn.Sequential(
                    BasicBlock(channels, planes, stride, downsample, norm_layer=norm),
                    BasicBlock(planes, planes, norm_layer=norm),
                )
            )
            channels = planes
        self.stages = nn.Sequential(*stages)
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, images: Tensor) -> Tensor:
        return self.stages(self.stem(images))
