"""The small 2D U-Net that inpaints input KAPLAN descriptors into those of the complete surface.

All k planes are stacked as channels, so the first convolution already mixes the planes (this is
how KAPLAN "encodes the planes jointly" without 3D convolutions). Output: k valid logits and
k depths (tanh, in units of the radius), plane-major like the input.
"""
from __future__ import annotations

import torch
from torch import nn


def _block(cin: int, cout: int) -> nn.Sequential:
    layers = []
    for c in (cin, cout):
        layers += [nn.Conv2d(c, cout, 3, padding=1), nn.GroupNorm(8, cout), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class KaplanUNet(nn.Module):
    """4-stage encoder (w, 2w, 4w, 8w), 3-stage decoder with skips, 1x1 head."""

    def __init__(self, planes: int = 3, width: int = 16):
        super().__init__()
        self.planes, self.width = planes, width
        widths = [width, 2 * width, 4 * width, 8 * width]
        self.encoders = nn.ModuleList()
        cin = 2 * planes
        for w in widths:
            self.encoders.append(_block(cin, w))
            cin = w
        self.ups = nn.ModuleList(nn.ConvTranspose2d(w, w // 2, 2, stride=2) for w in widths[:0:-1])
        self.decoders = nn.ModuleList(_block(w, w // 2) for w in widths[:0:-1])
        self.head = nn.Conv2d(width, 2 * planes, 1)
        self.pool = nn.MaxPool2d(2)

    def forward(self, x: torch.Tensor):
        """x: (B, 2k, n, n) -> (valid logits (B, k, n, n), depth (B, k, n, n) in [-1, 1])."""
        skips = []
        for i, enc in enumerate(self.encoders):
            x = enc(x if i == 0 else self.pool(x))
            skips.append(x)
        for up, dec, skip in zip(self.ups, self.decoders, reversed(skips[:-1])):
            x = dec(torch.cat([up(x), skip], 1))
        out = self.head(x)
        return out[:, :self.planes], torch.tanh(out[:, self.planes:])
