"""A full-resolution edge refiner for priors whose finest head is at half the input resolution.

Fine-tuning adds one (``finetune.refine_channels``): the priors' finest disparity is at half
the working resolution and, upsampled, blurs depth edges over several pixels.
"""

from __future__ import annotations

import torch
import torch.nn as nn


class EdgeRefiner(nn.Module):
    """Corrects a normalised disparity (B, 1, H, W) from the image (B, 3, H, W) it was predicted for,
    at that resolution: a few 3x3 convolutions whose output is added to the disparity's logit. The
    last layer starts at zero, so a new refiner returns its input unchanged."""

    @staticmethod
    def channels_in(state: dict) -> int | None:
        """The ``channels`` of the refiner whose weights are in a model's state dict (keys
        ``refiner.*``), None when it has none."""
        first = state.get("refiner.body.0.weight")
        return None if first is None else int(first.shape[0])

    def __init__(self, channels: int = 16):
        super().__init__()
        c = channels
        self.body = nn.Sequential(
            nn.Conv2d(4, c, 3, padding=1), nn.LeakyReLU(0.2),
            nn.Conv2d(c, c, 3, padding=1), nn.LeakyReLU(0.2),
            nn.Conv2d(c, c, 3, padding=2, dilation=2), nn.LeakyReLU(0.2),
            nn.Conv2d(c, 1, 3, padding=1),
        )
        nn.init.zeros_(self.body[-1].weight)
        nn.init.zeros_(self.body[-1].bias)

    def forward(self, image: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
        logit = torch.logit(disparity.float().clamp(1e-6, 1 - 1e-6))  # float32: in bfloat16 1 - 1e-6 rounds to 1
        return torch.sigmoid(logit + self.body(torch.cat([image - 0.45, disparity.to(image.dtype)], 1)).float())
