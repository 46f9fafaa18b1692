"""Per-pixel colour features of an RGB crop: a small GroupNorm encoder-decoder."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from selfpose.pose.layers import ConvGN


class RGBFeatureNet(nn.Module):
    """U-Net-like CNN, GroupNorm throughout (crop sizes and batch sizes vary).

    ``(B, 3, S, S)`` float in [0, 1] -> ``(B, out_channels, S/2, S/2)``; S a multiple of 8.
    :attr:`stride` (2) maps crop pixels to feature pixels.
    """

    stride = 2

    def __init__(self, out_channels: int = 32, widths: tuple[int, int, int] = (16, 32, 64)) -> None:
        super().__init__()
        a, b, c = widths
        self.enc1 = ConvGN(3, a, stride=2)
        self.enc2 = ConvGN(a, b, stride=2)
        self.enc3 = nn.Sequential(ConvGN(b, c, stride=2), ConvGN(c, c))
        self.dec2 = ConvGN(c + b, b)
        self.dec1 = nn.Sequential(ConvGN(b + a, out_channels), nn.Conv2d(out_channels, out_channels, 1))
        self.out_channels = out_channels

    def forward(self, rgb: Tensor) -> Tensor:
        x = (rgb - 0.45) / 0.25
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(torch.cat((F.interpolate(e3, size=e2.shape[-2:], mode="bilinear", align_corners=False), e2), dim=1))
        return self.dec1(torch.cat((F.interpolate(d2, size=e1.shape[-2:], mode="bilinear", align_corners=False), e1), dim=1))

