"""DROID's feature and context encoders (``fnet``, ``cnet``): a stride-8 residual CNN.

conv1 7x7/2 (3->32) + norm + ReLU, three stages of two residual blocks (32, 64/2, 128/2 channels)
and a 1x1 output conv.  ``fnet`` uses instance norm without affine parameters (so no norm keys in
the state dict), ``cnet`` no norm at all.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

Tensor = torch.Tensor
Norm = Literal["instance", "none"]

DIM = 32
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize_images(images: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """uint8 RGB ``(B, 3, H, W)`` -> ImageNet-normalised float ``(B, 3, H, W)`` of ``dtype``."""
    x = images.to(dtype) / 255.0
    mean = torch.tensor(IMAGENET_MEAN, dtype=dtype, device=images.device)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=dtype, device=images.device)[:, None, None]
    return (x - mean) / std


def _norm(kind: Norm, channels: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm2d(channels, affine=False, track_running_stats=False)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r}; use 'instance' or 'none'")


class ResidualBlock(nn.Module):
    """conv3x3(stride) - norm - ReLU - conv3x3 - norm - ReLU, plus a (downsampled) skip."""

    def __init__(self, in_planes: int, planes: int, norm: Norm, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1)
        self.norm1, self.norm2 = _norm(norm, planes), _norm(norm, planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = (nn.Sequential(nn.Conv2d(in_planes, planes, 1, stride=stride), _norm(norm, planes))
                           if stride != 1 else None)

    def forward(self, x: Tensor) -> Tensor:
        """``(B, C_in, H, W)`` -> ``(B, planes, H / stride, W / stride)``."""
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class BasicEncoder(nn.Module):
    """Stride-8 encoder ``(B, 3, H, W)`` -> ``(B, output_dim, H/8, W/8)``."""

    def __init__(self, output_dim: int, norm: Norm):
        super().__init__()
        self.conv1 = nn.Conv2d(3, DIM, 7, stride=2, padding=3)
        self.norm1 = _norm(norm, DIM)
        self.relu1 = nn.ReLU(inplace=True)
        self.layer1 = nn.Sequential(ResidualBlock(DIM, DIM, norm), ResidualBlock(DIM, DIM, norm))
        self.layer2 = nn.Sequential(ResidualBlock(DIM, 2 * DIM, norm, 2), ResidualBlock(2 * DIM, 2 * DIM, norm))
        self.layer3 = nn.Sequential(ResidualBlock(2 * DIM, 4 * DIM, norm, 2), ResidualBlock(4 * DIM, 4 * DIM, norm))
        self.conv2 = nn.Conv2d(4 * DIM, output_dim, 1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        x = self.relu1(self.norm1(self.conv1(x)))
        return self.conv2(self.layer3(self.layer2(self.layer1(x))))
