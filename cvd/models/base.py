"""What every depth prior shares: the disparity convention and size-agnostic prediction.

Output convention: each head's sigmoid is a *normalised disparity* ``s`` in (0, 1),
and :func:`disparity_to_depth` maps it to depth ``1 / (MIN_DISP + (MAX_DISP - MIN_DISP) s)``,
i.e. depth in [0.1, 100] in network units. The shipped priors are trained so that
the median depth of an image is about 1 network unit; the true scale is unknown
and is fixed later from structure from motion.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

MIN_DISP, MAX_DISP = 0.01, 10.0


def disparity_to_depth(disp: torch.Tensor) -> torch.Tensor:
    """Normalised disparity (sigmoid output) to depth in network units."""
    return 1.0 / disparity_to_inverse_depth(disp)


def disparity_to_inverse_depth(disp: torch.Tensor) -> torch.Tensor:
    """Normalised disparity to inverse depth (1 / network units); the reciprocal of :func:`disparity_to_depth`."""
    return MIN_DISP + (MAX_DISP - MIN_DISP) * disp


def depth_to_disparity(depth: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`disparity_to_depth` (clamped into the valid range)."""
    return ((1.0 / depth - MIN_DISP) / (MAX_DISP - MIN_DISP)).clamp(1e-6, 1 - 1e-6)


class DepthNet(nn.Module):
    """A monocular depth prior.

    Subclasses set ``multiple`` (input sides must be multiples of it), keep their
    encoder in ``self.encoder`` (fine-tuning can freeze it) and return from
    ``forward`` the multi-scale normalised disparities, finest first, the finest
    at half the input resolution: a list of (B, 1, H/2, W/2), (B, 1, H/4, W/4), ...
    Fine-tuning may add an :class:`~cvd.models.refine.EdgeRefiner` (:meth:`add_refiner`),
    which corrects the upsampled finest head at the input resolution.
    """

    multiple: int = 64
    encoder: nn.Module
    frozen_batch_norm: bool = False
    warm_start_lr_scale: float = 1.0  # multiplies finetune.warm_start_lr: some architectures need a gentler warm start

    def __init__(self):
        super().__init__()
        self.refiner: nn.Module | None = None

    def train(self, mode: bool = True) -> "DepthNet":
        """As :meth:`nn.Module.train`, except that BatchNorm layers stay in eval mode after :func:`freeze_batch_norm`."""
        super().train(mode)
        if self.frozen_batch_norm:
            for m in batch_norm_layers(self):
                m.eval()
        return self

    def predict_disparity(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1], any size -> (B, 1, H, W) normalised disparity (finest head, upsampled).

        The image is resized to the nearest multiple of ``multiple`` on each side rather than
        padded: padding shows the network content it never saw in training (at 384x216, 40
        replicated rows raised the shipped PyD-Net's sequence AbsRel from 0.31 to 0.38; see
        docs/model_card.md)."""
        H, W = int(image.shape[-2]), int(image.shape[-1])  # ints also while tracing (ONNX export is at a fixed size)
        m = self.multiple
        size = (max(m, (H + m // 2) // m * m), max(m, (W + m // 2) // m * m))
        x = F.interpolate(image, size=size, mode="bilinear", align_corners=False) if size != (H, W) else image
        disp = self.forward(x.contiguous(memory_format=torch.channels_last))[0]
        disp = F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False)
        return disp if self.refiner is None else self.refiner(image, disp)

    def add_refiner(self, channels: int) -> None:
        """Attach a new :class:`~cvd.models.refine.EdgeRefiner` (which starts as the identity), on the
        model's device and in its channels-last layout."""
        from .refine import EdgeRefiner
        device = next(self.parameters()).device
        self.refiner = EdgeRefiner(channels).to(device, memory_format=torch.channels_last)

    def predict_depth(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, H, W) depth in network units."""
        return disparity_to_depth(self.predict_disparity(image))[:, 0]


def freeze_batch_norm(model: DepthNet) -> None:
    """Keep every BatchNorm layer in eval mode, also across later ``model.train()`` calls, with
    frozen affine parameters: fine-tuning on one video in small batches must not overwrite
    statistics learnt from many scenes."""
    model.frozen_batch_norm = True
    model.train(model.training)
    for m in batch_norm_layers(model):
        for p in m.parameters():
            p.requires_grad_(False)


def batch_norm_layers(model: nn.Module) -> list[nn.Module]:
    """The BatchNorm layers of ``model`` (none in PyD-Net)."""
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
