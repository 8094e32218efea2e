"""The ResNet encoder of the BEV rasters (paper: ResNet-18 with 6 input channels), written here so the
project does not depend on torchvision."""

from __future__ import annotations

import torch
from torch import nn

from tiwm_data.core.errors import ConfigError


class BasicBlock(nn.Module):
    """Two 3×3 conv-BN layers with an identity (or 1×1 conv-BN) shortcut, then ReLU.

    Shapes: (B, in_channels, H, W) -> (B, out_channels, H / stride, W / stride).
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        # No conv bias: the BatchNorm that follows has its own shift, a bias would be redundant.
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        activated: torch.Tensor = self.relu(out + self.shortcut(x))
        return activated


class ResNetEncoder(nn.Module):
    """ResNet stem + BasicBlock stages, without the classification head.

    ResNet-18 (He et al., 2016) is a 7×7 stride-2 stem convolution, a 3×3 stride-2 max-pool, then
    four stages of two BasicBlocks each with widths 64, 128, 256, 512; every stage after the first
    halves the resolution in its first block. The classification head (global pool + fc) is
    dropped: the token learner needs the spatial map, so a 256×256 raster becomes a (512, 8, 8)
    map (total stride 32). Widths and block counts are arguments so that the reduced profiles
    shrink the network without changing its topology.

    Args:
        in_channels: raster channels (6 for tiwm6).
        widths: output channels of each stage; ResNet-18 is (64, 128, 256, 512). The stem has
            widths[0] channels.
        blocks_per_stage: BasicBlocks per stage; ResNet-18 is (2, 2, 2, 2).

    Shapes: (B, in_channels, H, W) float -> (B, widths[-1], H / stride, W / stride) with
    `stride` = 4 · 2^(len(widths) - 1) (32 for four stages).
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...], blocks_per_stage: tuple[int, ...]) -> None:
        super().__init__()
        if len(widths) != len(blocks_per_stage) or not widths:
            raise ConfigError(
                f"ResNetEncoder: widths {widths} and blocks_per_stage {blocks_per_stage} must be non-empty "
                "and of the same length (one entry per stage)"
            )
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, widths[0], 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(widths[0]),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        stages = []
        channels = widths[0]
        for index, (width, blocks) in enumerate(zip(widths, blocks_per_stage, strict=True)):
            stride = 1 if index == 0 else 2
            layers = [BasicBlock(channels, width, stride)]
            layers += [BasicBlock(width, width) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layers))
            channels = width
        self.stages = nn.Sequential(*stages)
        self.out_channels = channels
        self.stride = 4 * 2 ** (len(widths) - 1)
        self._init_weights()

    def _init_weights(self) -> None:
        # He init (fan-out) for the ReLU convs, BN as identity: the usual ResNet recipe. The
        # residual branches' last BN is not zero-initialised, so every weight gets a gradient
        # from the first step.
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, widths[-1], H / stride, W / stride)."""
        features: torch.Tensor = self.stages(self.stem(x))
        return features
