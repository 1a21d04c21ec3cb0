"""Light Laplacian-pyramid prior (EFDepth / LapDepth style).

A MobileNetV3-like encoder (hard-swish, squeeze-excitation in the deeper stages) down to
1/16, a multi-dilation context block there, and a decoder that predicts the disparity
level by level on a Laplacian pyramid: the coarse layout at 1/16 first, then at 1/8, 1/4
and 1/2 a residual added to the upsampled coarser estimate (in logit space, so every level
stays a valid sigmoid disparity). Output convention: :mod:`cvd.models.base`.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .base import DepthNet
from .blocks import conv_bn, mobilenet_stages, run_stages, upsample_to

HS = nn.Hardswish
# MobileNetV3-large to its 112-channel stage: (cout, stride, expand, kernel, se) per block.
ENCODER = [
    [(16, 1, 1, 3, False)],                                                  # 1/2
    [(24, 2, 4, 3, False), (24, 1, 3, 3, False)],                            # 1/4
    [(40, 2, 3, 5, True), (40, 1, 3, 5, True), (40, 1, 3, 5, True)],         # 1/8
    [(80, 2, 6, 3, False), (80, 1, 3, 3, False), (80, 1, 3, 3, False),
     (112, 1, 6, 3, True), (112, 1, 6, 3, True)],                            # 1/16
]
CONTEXT_DILATIONS = (1, 2, 4, 8)
CONTEXT_CHANNELS = 256
DECODER_CHANNELS = (256, 128, 64, 32)  # at 1/16, 1/8, 1/4, 1/2


class ContextBlock(nn.Module):
    """Parallel 3x3 convolutions with several dilations plus a global-average branch, fused by 1x1."""

    def __init__(self, cin: int, cout: int, dilations=CONTEXT_DILATIONS):
        super().__init__()
        branch = cout // 2
        self.branches = nn.ModuleList(conv_bn(cin, branch, 3, dilation=d, act=HS) for d in dilations)
        self.pool = nn.Sequential(nn.Conv2d(cin, branch, 1), HS())  # no BatchNorm on a 1x1 map
        self.fuse = conv_bn(branch * (len(dilations) + 1), cout, 1, act=HS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = self.pool(x.mean((2, 3), keepdim=True)).expand(-1, -1, *x.shape[-2:])
        return self.fuse(torch.cat([b(x) for b in self.branches] + [pooled], 1))


class LapDepthLite(DepthNet):
    """MobileNetV3-like encoder, dilated context at 1/16, Laplacian-pyramid residual decoder; 4 output scales."""

    multiple = 16
    # measured on the quick bench room clip: a 3e-3 warm start diverges once BatchNorm is frozen, 1e-3 gives AbsRel 0.027
    warm_start_lr_scale = 1 / 3

    def __init__(self):
        super().__init__()
        self.encoder, enc = mobilenet_stages(16, ENCODER, act=HS)
        self.context = ContextBlock(enc[-1], CONTEXT_CHANNELS)
        self.levels = nn.ModuleList()
        self.heads = nn.ModuleList()
        cin = CONTEXT_CHANNELS
        for k, cout in enumerate(DECODER_CHANNELS):
            skip = 0 if k == 0 else enc[len(enc) - 1 - k]
            self.levels.append(nn.Sequential(conv_bn(cin + skip, cout, act=HS), conv_bn(cout, cout, act=HS)))
            self.heads.append(nn.Conv2d(cout, 1, 3, padding=1))
            cin = cout

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """image: (B, 3, H, W) RGB in [0, 1], H and W multiples of 16 -> 4 disparities, finest (H/2) first."""
        feats = run_stages(self.encoder, image)
        x = self.context(feats[-1])
        logit, outputs = None, []
        for k, (level, head) in enumerate(zip(self.levels, self.heads)):
            if k > 0:
                skip = feats[len(feats) - 1 - k]
                x = torch.cat([upsample_to(x, skip), skip], 1)
            x = level(x)
            residual = head(x)
            logit = residual if logit is None else upsample_to(logit, residual) + residual
            outputs.append(torch.sigmoid(logit))
        return outputs[::-1]
