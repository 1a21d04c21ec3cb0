"""PyD-Net (Poggi et al., 2018): a ~2 M parameter pyramidal monocular depth network.

Output: normalised disparities as described in :mod:`cvd.models.base`.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .base import DepthNet

ENCODER_CHANNELS = (16, 32, 64, 96, 128, 192)
DECODER_CHANNELS = (96, 64, 32, 8)


def _conv(cin: int, cout: int, stride: int = 1, act: bool = True) -> nn.Module:
    layers = [nn.Conv2d(cin, cout, 3, stride, 1)]
    if act:
        layers.append(nn.LeakyReLU(0.2))
    return nn.Sequential(*layers)


class PyDNet(DepthNet):
    """Six-level feature pyramid; a small decoder per level refines the coarser estimate.

    ``forward`` returns the multi-scale normalised disparities, finest first:
    a list of 6 tensors (B, 1, H/2, W/2) ... (B, 1, H/64, W/64).
    """

    multiple = 2 ** len(ENCODER_CHANNELS)

    def __init__(self):
        super().__init__()
        cin = 3
        self.encoder = nn.ModuleList()
        for c in ENCODER_CHANNELS:
            self.encoder.append(nn.Sequential(_conv(cin, c, stride=2), _conv(c, c)))
            cin = c
        self.decoders = nn.ModuleList()
        self.upsample = nn.ModuleList()
        feed = DECODER_CHANNELS[-1]
        for level, c in enumerate(ENCODER_CHANNELS):
            coarsest = level == len(ENCODER_CHANNELS) - 1
            chans = [c if coarsest else c + feed, *DECODER_CHANNELS]
            self.decoders.append(nn.Sequential(
                *[_conv(a, b, act=k < len(DECODER_CHANNELS) - 1) for k, (a, b) in enumerate(zip(chans[:-1], chans[1:]))]
            ))
            if level > 0:
                self.upsample.append(nn.ConvTranspose2d(feed, feed, 2, stride=2))

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """image: (B, 3, H, W) RGB in [0, 1], H and W multiples of 64."""
        feats = []
        x = image - 0.45
        for stage in self.encoder:
            x = stage(x)
            feats.append(x)
        outputs = [None] * len(feats)
        up = None
        for level in reversed(range(len(feats))):
            x = feats[level] if up is None else torch.cat([feats[level], up], dim=1)
            x = self.decoders[level](x)
            outputs[level] = torch.sigmoid(x[:, :1])
            if level > 0:
                up = F.leaky_relu(self.upsample[level - 1](x), 0.2)
        return outputs
