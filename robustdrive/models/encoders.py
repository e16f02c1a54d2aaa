"""Image and BEV backbones, written by hand (torchvision is not a dependency).

* :func:`resnet_lite` is the ``cpu`` preset's encoder (models.md §2.7): a 3x3 stride-2 stem without
  max-pool, then four stages of one BasicBlock each (strides 1, 2, 2, 2; overall stride 16).
* :func:`resnet18`, :func:`resnet34`, :func:`resnet50` are the ``paper`` preset's encoders: the
  standard ImageNet ResNets (7x7 stride-2 stem, max-pool, BasicBlock or Bottleneck stages), with
  any number of input channels (2 for the LiDAR BEV). Trained from scratch: no pretrained weights
  are downloaded.

Weights and activations use the channels-last memory layout (faster on CPU); values and
gradients are those of the usual layout. Every encoder exposes ``stem_forward`` (the stem),
``stages`` (a ModuleList of four stages) and ``channels`` (the four stage widths), so TransFuser
can fuse between stages; ``forward`` returns the list of the four stage outputs.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def _norm(channels: int, kind: str) -> nn.Module:
    """BatchNorm (default) or GroupNorm (for small batches) over ``channels``."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(min(8, channels), channels)
    raise ValueError(f"unknown norm {kind!r}; valid: batch, group")


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (ResNet-18/34)."""

    expansion = 1

    def __init__(self, c_in: int, c_out: int, stride: int = 1, norm: str = "batch"):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = _norm(c_out, norm)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = _norm(c_out, norm)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _norm(c_out, norm))

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (strided), 1x1 expand by 4, with a residual connection (ResNet-50)."""

    expansion = 4

    def __init__(self, c_in: int, width: int, stride: int = 1, norm: str = "batch"):
        super().__init__()
        c_out = width * self.expansion
        self.conv1 = nn.Conv2d(c_in, width, 1, bias=False)
        self.bn1 = _norm(width, norm)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = _norm(width, norm)
        self.conv3 = nn.Conv2d(width, c_out, 1, bias=False)
        self.bn3 = _norm(c_out, norm)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _norm(c_out, norm))

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = torch.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class ResNet(nn.Module):
    """A four-stage residual encoder; ``forward`` returns the four stage feature maps."""

    def __init__(self, in_channels: int, widths: tuple[int, int, int, int], blocks: tuple[int, int, int, int],
                 block: type[BasicBlock | Bottleneck], stem: str, strides: tuple[int, int, int, int], norm: str = "batch"):
        super().__init__()
        c0 = widths[0]
        if stem == "imagenet":
            self.stem = nn.Sequential(nn.Conv2d(in_channels, c0, 7, 2, 3, bias=False), _norm(c0, norm), nn.ReLU(inplace=True),
                                      nn.MaxPool2d(3, 2, 1))
        elif stem == "lite":
            self.stem = nn.Sequential(nn.Conv2d(in_channels, c0, 3, 2, 1, bias=False), _norm(c0, norm), nn.ReLU(inplace=True))
        else:
            raise ValueError(f"unknown stem {stem!r}; valid: imagenet, lite")
        stages = []
        c_in = c0
        for width, n, stride in zip(widths, blocks, strides):
            layers = []
            for i in range(n):
                layers.append(block(c_in, width, stride if i == 0 else 1, norm))
                c_in = width * block.expansion
            stages.append(nn.Sequential(*layers))
        self.stages = nn.ModuleList(stages)
        self.channels = [w * block.expansion for w in widths]
        self.stride = (4 if stem == "imagenet" else 2) * math.prod(strides)  # input px per output cell
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        self.to(memory_format=torch.channels_last)  # ~20% faster convolutions on CPU (oneDNN)

    @property
    def out_channels(self) -> int:
        return self.channels[-1]

    def stem_forward(self, x: Tensor) -> Tensor:
        """The stem on ``x`` (B, C, H, W), in channels-last layout; the stages follow."""
        return self.stem(x.contiguous(memory_format=torch.channels_last))

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem_forward(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


def resnet_lite(in_channels: int, widths: tuple[int, int, int, int] = (16, 32, 64, 128), norm: str = "batch") -> ResNet:
    """The ``cpu`` preset encoder: 3x3 stride-2 stem, one BasicBlock per stage, overall stride 16."""
    return ResNet(in_channels, widths, (1, 1, 1, 1), BasicBlock, "lite", (1, 2, 2, 2), norm)


def resnet18(in_channels: int = 3) -> ResNet:
    """ResNet-18 (11.2 M parameters at 3 input channels), overall stride 32."""
    return ResNet(in_channels, (64, 128, 256, 512), (2, 2, 2, 2), BasicBlock, "imagenet", (1, 2, 2, 2))


def resnet34(in_channels: int = 3) -> ResNet:
    """ResNet-34 (21.3 M parameters), overall stride 32."""
    return ResNet(in_channels, (64, 128, 256, 512), (3, 4, 6, 3), BasicBlock, "imagenet", (1, 2, 2, 2))


def resnet50(in_channels: int = 3) -> ResNet:
    """ResNet-50 (23.5 M parameters without the classifier), overall stride 32, 2048 output channels."""
    return ResNet(in_channels, (64, 128, 256, 512), (3, 4, 6, 3), Bottleneck, "imagenet", (1, 2, 2, 2))


ENCODERS = {"resnet18": resnet18, "resnet34": resnet34, "resnet50": resnet50}


def make_encoder(kind: str, in_channels: int, widths: tuple[int, int, int, int] = (16, 32, 64, 128)) -> ResNet:
    """``"lite"`` (with ``widths``) or one of ``resnet18/34/50``."""
    if kind == "lite":
        return resnet_lite(in_channels, widths)
    if kind not in ENCODERS:
        raise ValueError(f"unknown encoder {kind!r}; valid: lite, {', '.join(ENCODERS)}")
    return ENCODERS[kind](in_channels)


class PooledEncoder(nn.Module):
    """An encoder, global average pooling and a linear projection to a ``dim`` embedding."""

    def __init__(self, encoder: ResNet, dim: int):
        super().__init__()
        self.encoder = encoder
        self.fc = nn.Linear(encoder.out_channels, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.encoder(x)[-1].mean(dim=(2, 3)))
