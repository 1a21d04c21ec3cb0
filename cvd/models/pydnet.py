"""PyD-Net (Poggi et al., 2018): a ~2 M parameter pyramidal monocular depth network.

Output convention: each head's sigmoid is a *normalised disparity* ``s`` in (0, 1),
and :func:`disparity_to_depth` maps it to depth ``1 / (MIN_DISP + (MAX_DISP - MIN_DISP) s)``,
i.e. depth in [0.1, 100] in network units. The shipped prior is trained so that
the median depth of an image is about 1 network unit; the true scale is unknown
and is fixed later from structure from motion.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

ENCODER_CHANNELS = (16, 32, 64, 96, 128, 192)
DECODER_CHANNELS = (96, 64, 32, 8)
MIN_DISP, MAX_DISP = 0.01, 10.0
MULTIPLE = 2 ** len(ENCODER_CHANNELS)  # input sizes are padded to a multiple of this


def _conv(cin: int, cout: int, stride: int = 1, act: bool = True) -> nn.Module:
    layers = [nn.Conv2d(cin, cout, 3, stride, 1)]
    if act:
        layers.append(nn.LeakyReLU(0.2))
    return nn.Sequential(*layers)


def disparity_to_depth(disp: torch.Tensor) -> torch.Tensor:
    """Normalised disparity (sigmoid output) to depth in network units."""
    return 1.0 / (MIN_DISP + (MAX_DISP - MIN_DISP) * disp)


def depth_to_disparity(depth: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`disparity_to_depth` (clamped into the valid range)."""
    return ((1.0 / depth - MIN_DISP) / (MAX_DISP - MIN_DISP)).clamp(1e-6, 1 - 1e-6)


class PyDNet(nn.Module):
    """Six-level feature pyramid; a small decoder per level refines the coarser estimate.

    ``forward`` returns the multi-scale normalised disparities, finest first:
    a list of 6 tensors (B, 1, H/2, W/2) ... (B, 1, H/64, W/64).
    """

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

    def predict_disparity(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) any size -> (B, 1, H, W) normalised disparity (finest head, upsampled)."""
        H, W = image.shape[-2:]
        ph, pw = (-H) % MULTIPLE, (-W) % MULTIPLE
        x = F.pad(image, (0, pw, 0, ph), mode="replicate") if ph or pw else image
        disp = self.forward(x.contiguous(memory_format=torch.channels_last))[0]
        disp = F.interpolate(disp, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return disp[..., :H, :W]

    def predict_depth(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, H, W) depth in network units."""
        return disparity_to_depth(self.predict_disparity(image))[:, 0]
