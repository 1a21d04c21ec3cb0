"""FastMDE-style prior: a MobileNetV2 encoder and a light decoder with squeeze-excitation.

Decoder, coarse to fine (1/32 -> 1/2): a fused dense block (4 layers of growth 32, fused
back to the input width by a 1x1 convolution), 2x upsampling, the skip connection from
the encoder through an eSE block (squeeze-excitation over that level and the next coarser
one, then a 1x1 convolution), a 3x3 fusion, and at 1/16, 1/8, 1/4 and 1/2 a dSE block
(squeeze-excitation of the decoder features) before the sigmoid disparity head. About 4.1 M
parameters. Output convention: :mod:`cvd.models.base`.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .base import DepthNet
from .blocks import SqueezeExcite, conv_bn, mobilenet_stages, run_stages, upsample_to

# MobileNetV2 up to its 160-channel stage: (cout, stride, expand, kernel, se) per block.
ENCODER = [
    [(16, 1, 1, 3, False)],                                              # 1/2
    [(24, 2, 6, 3, False), (24, 1, 6, 3, False)],                        # 1/4
    [(32, 2, 6, 3, False)] + [(32, 1, 6, 3, False)] * 2,                 # 1/8
    [(64, 2, 6, 3, False)] + [(64, 1, 6, 3, False)] * 3,                 # 1/16
    [(160, 2, 6, 3, False)] + [(160, 1, 6, 3, False)] * 2,               # 1/32
]
DECODER_CHANNELS = (256, 160, 96, 64)  # at 1/16, 1/8, 1/4, 1/2
DENSE_LAYERS, DENSE_GROWTH = 4, 32


class FusedDenseBlock(nn.Module):
    """Dense block: each 3x3 layer sees all previous outputs; a 1x1 convolution fuses them back to the input width."""

    def __init__(self, channels: int, layers: int = DENSE_LAYERS, growth: int = DENSE_GROWTH):
        super().__init__()
        self.layers = nn.ModuleList(conv_bn(channels + k * growth, growth, act=nn.ReLU) for k in range(layers))
        self.fuse = conv_bn(channels + layers * growth, channels, 1, act=nn.ReLU)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = [x]
        for layer in self.layers:
            feats.append(layer(torch.cat(feats, 1)))
        return self.fuse(torch.cat(feats, 1))


class EncoderSE(nn.Module):
    """eSE: squeeze-excitation over an encoder level and the next coarser one (upsampled), then 1x1 to ``cout``."""

    def __init__(self, fine: int, coarse: int, cout: int):
        super().__init__()
        self.se = SqueezeExcite(fine + coarse)
        self.proj = conv_bn(fine + coarse, cout, 1, act=nn.ReLU)

    def forward(self, fine: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
        return self.proj(self.se(torch.cat([fine, upsample_to(coarse, fine)], 1)))


class FastMDE(DepthNet):
    """MobileNetV2 encoder (16/24/32/64/160 channels at 1/2 ... 1/32) with an eSE/dSE decoder; 4 output scales."""

    multiple = 32

    def __init__(self):
        super().__init__()
        self.encoder, enc = mobilenet_stages(32, ENCODER)
        self.dense = nn.ModuleList()
        self.skips = nn.ModuleList()
        self.fuse = nn.ModuleList()
        self.dse = nn.ModuleList()
        self.heads = nn.ModuleList()
        cin = enc[-1]
        for k, cout in enumerate(DECODER_CHANNELS):
            level = len(enc) - 2 - k  # encoder level of this decoder step's skip
            self.dense.append(FusedDenseBlock(cin))
            self.skips.append(EncoderSE(enc[level], enc[level + 1], cout))
            self.fuse.append(conv_bn(cin + cout, cout, act=nn.ReLU))
            self.dse.append(SqueezeExcite(cout))
            self.heads.append(nn.Conv2d(cout, 1, 3, padding=1))
            cin = cout

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """image: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32 -> 4 disparities, finest (H/2) first."""
        feats = run_stages(self.encoder, image)
        x, outputs = feats[-1], []
        for k in range(len(DECODER_CHANNELS)):
            level = len(feats) - 2 - k
            skip = self.skips[k](feats[level], feats[level + 1])
            x = self.fuse[k](torch.cat([upsample_to(self.dense[k](x), skip), skip], 1))
            x = self.dse[k](x)
            outputs.append(torch.sigmoid(self.heads[k](x)))
        return outputs[::-1]
