"""A small pose network for self-supervised training on monocular video (Monodepth2 style)."""

from __future__ import annotations

import torch
import torch.nn as nn
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

CHANNELS = (16, 32, 64, 128, 256, 256, 256)
MOTION_SCALE = 0.01  # small initial motions keep the first warps inside the image


class PoseNet(nn.Module):
    """Relative camera motion from two stacked frames: (B, 3, H, W) target and source ->
    (B, 4, 4) ``source_from_target`` (axis-angle rotation and translation, 6-DoF)."""

    def __init__(self):
        super().__init__()
        layers, cin = [], 6
        for k, c in enumerate(CHANNELS):
            kernel = 7 if k == 0 else 5 if k == 1 else 3
            layers += [nn.Conv2d(cin, c, kernel, 2, kernel // 2), nn.ReLU()]
            cin = c
        self.features = nn.Sequential(*layers)
        self.motion = nn.Conv2d(cin, 6, 1)

    def forward(self, target: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        x = torch.cat([target, source], 1) - 0.45
        v = MOTION_SCALE * self.motion(self.features(x)).mean((2, 3))
        T = torch.eye(4, device=x.device, dtype=x.dtype).repeat(x.shape[0], 1, 1)
        T[:, :3, :3] = axis_angle_to_rotation_matrix(v[:, :3])
        T[:, :3, 3] = v[:, 3:]
        return T
