"""The fine-tuning objective: the network's depth in SfM units, the geometric losses of a batch of
frame pairs, the sparse-point anchor and the smoothness term, and the losses over all pairs."""

from __future__ import annotations

import torch

from ..geometry import sample
from ..losses import edge_aware_smoothness, geometric_pair_losses
from ..models.base import disparity_to_depth
from .clip import ClipTensors, PairBatch
from .config import FinetuneConfig


def network_depth(model, images: torch.Tensor, scale: float, dtype: torch.dtype | None = None) -> torch.Tensor:
    """(B, 3, H, W) -> (B, H, W) float32 depth in SfM units; the network runs under autocast to
    ``dtype`` when given."""
    with torch.autocast(images.device.type, dtype=dtype or torch.bfloat16, enabled=dtype is not None):
        disparity = model.predict_disparity(images)
    return scale * disparity_to_depth(disparity.float())[:, 0]


@torch.no_grad()
def predict_all(model, clip: ClipTensors, scale: float) -> torch.Tensor:
    """(N, H, W) depth of every frame at working resolution, 4 frames a pass, in eval mode."""
    model.eval()
    depth = torch.cat([network_depth(model, clip.images[k:k + 4], scale) for k in range(0, len(clip.images), 4)])
    model.train()
    return depth


def pair_losses(depth: torch.Tensor, index: dict[int, int], batch: PairBatch, clip: ClipTensors,
                cfg: FinetuneConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean spatial and disparity loss of a pair batch; ``depth`` holds the frames in ``index``."""
    src = torch.tensor([index[k] for k in batch.src], device=depth.device)
    dst = torch.tensor([index[k] for k in batch.dst], device=depth.device)
    gs = torch.tensor(batch.src, device=depth.device)
    gd = torch.tensor(batch.dst, device=depth.device)
    dst_from_src = clip.poses[gd] @ torch.linalg.inv(clip.poses[gs])
    spatial, disparity, _ = geometric_pair_losses(depth[src], depth[dst], batch.flow, batch.mask,
                                                  clip.K[gs], clip.K[gd], dst_from_src, cfg.robust_px)
    return spatial.mean(), disparity.mean()


def anchor_loss(depth: torch.Tensor, frames: list[int], clip: ClipTensors) -> torch.Tensor:
    """Mean |log D(uv) - log z| over the SfM points each frame sees."""
    terms = []
    for b, k in enumerate(frames):
        uv, z = clip.sparse[k]
        if len(z):
            d = sample(depth[b:b + 1, None], uv[None, None])[0, 0, 0]
            terms.append((torch.log(d.clamp_min(1e-3)) - torch.log(z)).abs().mean())
    return torch.stack(terms).mean() if terms else depth.new_zeros(())


def smoothness_loss(depth: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised disparity: (B, H, W) depth, (B, 3, H, W) images."""
    disp = 1.0 / depth
    return edge_aware_smoothness((disp / disp.mean(dim=(1, 2), keepdim=True))[:, None], images)


def evaluate_losses(model, clip: ClipTensors, scale: float, cfg: FinetuneConfig) -> dict:
    """Mean spatial and disparity loss over all kept pairs (no gradients)."""
    depth = predict_all(model, clip, scale)
    with torch.no_grad():
        index = {k: k for k in range(len(depth))}
        sp, di = [], []
        for start in range(0, len(clip.pairs), 16):
            s, d = pair_losses(depth, index, clip.pair_batch(list(range(start, min(start + 16, len(clip.pairs))))),
                               clip, cfg)
            n = min(16, len(clip.pairs) - start)
            sp.append(s.item() * n)
            di.append(d.item() * n)
    P = len(clip.pairs)
    spatial, disparity = sum(sp) / P, sum(di) / P
    return {"spatial": spatial, "disparity": disparity, "total": spatial + cfg.lambda_disparity * disparity}
