"""Building blocks shared by the MobileNet-style priors."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_bn(cin: int, cout: int, kernel: int = 3, stride: int = 1, groups: int = 1, dilation: int = 1,
            act: type[nn.Module] | None = nn.ReLU6) -> nn.Sequential:
    """Convolution (no bias) + BatchNorm + optional activation; 'same' padding."""
    layers = [nn.Conv2d(cin, cout, kernel, stride, dilation * (kernel // 2), dilation=dilation, groups=groups, bias=False),
              nn.BatchNorm2d(cout)]
    if act is not None:
        layers.append(act())
    return nn.Sequential(*layers)


class SqueezeExcite(nn.Module):
    """Channel attention: x * gate(mean over space of x), the gate a 2-layer bottleneck."""

    def __init__(self, channels: int, reduction: int = 4, gate: type[nn.Module] = nn.Sigmoid):
        super().__init__()
        hidden = max(8, channels // reduction)
        self.fc = nn.Sequential(nn.Conv2d(channels, hidden, 1), nn.ReLU(), nn.Conv2d(hidden, channels, 1), gate())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.fc(x.mean((2, 3), keepdim=True))


class InvertedResidual(nn.Module):
    """MobileNetV2/V3 block: 1x1 expansion, depthwise k x k (stride), optional squeeze-excite,
    1x1 linear projection; a residual connection when shapes allow."""

    def __init__(self, cin: int, cout: int, stride: int, expand: int, kernel: int = 3, se: bool = False,
                 act: type[nn.Module] = nn.ReLU6):
        super().__init__()
        hidden = cin * expand
        layers = [] if expand == 1 else [conv_bn(cin, hidden, 1, act=act)]
        layers.append(conv_bn(hidden, hidden, kernel, stride, groups=hidden, act=act))
        if se:
            layers.append(SqueezeExcite(hidden, gate=nn.Hardsigmoid))
        layers.append(conv_bn(hidden, cout, 1, act=None))
        self.body = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.body(x)
        return x + y if self.residual else y


def mobilenet_stages(stem: int, spec: list[list[tuple]], act=nn.ReLU6) -> tuple[nn.ModuleList, list[int]]:
    """Encoder stages from a spec: one list of (cout, stride, expand, kernel, se) blocks per output
    level; the first stage starts with a stride-2 3x3 stem of ``stem`` channels. Returns the stages
    and their output channels."""
    stages, cin = nn.ModuleList(), stem
    channels = []
    for k, blocks in enumerate(spec):
        layers = [conv_bn(3, stem, 3, 2, act=act)] if k == 0 else []
        for cout, stride, expand, kernel, se in blocks:
            layers.append(InvertedResidual(cin, cout, stride, expand, kernel, se, act))
            cin = cout
        stages.append(nn.Sequential(*layers))
        channels.append(cin)
    return stages, channels


def upsample_to(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Bilinear resize of (B, C, h, w) to the spatial size of ``ref``."""
    return F.interpolate(x, size=ref.shape[-2:], mode="bilinear", align_corners=False)


def run_stages(stages: nn.ModuleList, image: torch.Tensor) -> list[torch.Tensor]:
    """The feature of every encoder stage, finest first; the input is centred as for PyD-Net."""
    feats, x = [], image - 0.45
    for stage in stages:
        x = stage(x)
        feats.append(x)
    return feats
