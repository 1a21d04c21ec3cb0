"""Stage 6: test-time fine-tuning of the prior on one clip (Consistent Video Depth).

Depth is ``scale * disparity_to_depth(net(image))`` in SfM units, so the
sigmoid bounds it to [0.1, 100] x scale. Two phases:

1. Warm start (optional): every pixel is triangulated from its flow in each of
   its pairs with the SfM poses; the per-pixel median over pairs with enough
   parallax is the target where enough pairs agree, the scaled prior elsewhere.
   The network is fitted to that target with an L1 loss on log depth.
2. Geometric epochs over the pairs: spatial + lambda * disparity loss in both
   directions (:func:`cvd.losses.geometric_pair_losses`), optionally with a
   sparse-point anchor and an edge-aware smoothness term.

Pairs whose flow is mostly invalid are dropped; gradients are clipped; a
non-finite loss or one far above the starting loss stops the run with a clear
message instead of writing broken depth. Each epoch is checkpointed and a rerun
with the same inputs continues from the last checkpoint.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from .cache import StageDir, fingerprint
from .device import PRECISIONS, autocast_dtype
from .errors import EXIT_RECONSTRUCTION, CvdError
from .flow import FlowStore
from .geometry import (depth_seen_from_other_view, in_image, inverse_depth_normal_terms, pixel_grid, relative_pose,
                       reproject, rescale_intrinsics, sample, transform_points, triangulate_flow, unproject_pixels)
from .losses import edge_aware_smoothness, geometric_pair_losses
from .models.base import MAX_DISP, MIN_DISP, disparity_to_depth, freeze_batch_norm
from .models.weights import save_weights
from .prior import PriorConfig, PriorDepth, load_prior, sparse_depth_samples
from .result import read_image, read_json
from .sfm import Reconstruction

TRAINABLE = ("all", "decoders")


@dataclass
class FinetuneConfig:
    """Test-time training of the prior on the clip: a warm start on triangulated depth, epochs of the CVD
    losses over the pairs, then post-processing of the written depth, with guards that stop a bad run."""

    # warm start: fitting flow-triangulated depth before the epochs
    warm_start_steps: int = 1500
    """Steps fitting the triangulated depth before the epochs (0: start from the prior)."""
    warm_start_steps_per_frame: int = 0
    """At most this many warm-start steps per frame of the clip (0: no such cap), a speed lever for short
    clips (see :func:`warm_start_step_count`)."""
    warm_start_batch: int = 2
    """Frames per warm-start step."""
    warm_start_lr: float = 3e-3
    """Peak Adam learning rate of the warm start (``lr`` is the epochs'; times the prior's
    ``warm_start_lr_scale``, 1/3 for lapdepth-lite), reached after a linear warm-up over the first tenth
    of the steps and decayed by a cosine to 5 %."""
    min_parallax_deg: float = 0.3
    """Triangulated pixels are trusted only from pairs with at least this much parallax."""
    triangulation_max_gap: int = 8
    """Largest pair gap used for triangulation."""
    min_views: int = 2
    """Estimates a triangulated pixel needs, agreeing within ``max_spread``, to be trusted."""
    max_spread: float = 0.1
    """Relative spread of those estimates' depths around their median within which they agree."""
    far_sigma_px: float = 0.2
    """Flow noise (pixels of the flow) behind the far-field bound on untrusted pixels, which keeps them at
    least as far as their flow allows (:func:`far_field_bound`; 0: off)."""
    far_sigmas: float = 2.0
    """The far-field bound is the least-squares inverse depth plus this many standard deviations."""
    far_max_ratio: float = 20.0
    """The far-field bound is capped at this multiple of the frame's median triangulated depth."""
    fit_max_std: float = 0.2
    """Untrusted pixels whose least-squares inverse depth over all their pairs
    (:func:`far_field_inverse_depth`) has a standard deviation below this share of it take that depth as
    a trusted target (0: off)."""
    fill_lambda: float = 32.0
    """Smoothness of the image-guided fill of untrusted pixels from trusted ones (:func:`guided_fill`; 0:
    the fitted prior alone)."""
    fill_sigma_color: float = 8.0
    """Colour scale (0-255) of that fill: pixels whose colours differ by much more do not share depth."""
    prior_weight: float = 0.1
    """Warm-start weight of untrusted pixels."""

    # epochs and their objective (resolution, network, precision and seed hold for the warm start too)
    epochs: int = 3
    """Passes over the kept pairs (0: warm start only)."""
    lr: float = 1e-4
    """Adam learning rate of the epochs."""
    pairs_per_batch: int = 4
    """Pairs per optimiser step (their frames share one forward pass)."""
    epoch_min_gap: int = 2
    """The epochs train on the kept pairs at least this many frames apart (1: all, as in the paper; see
    :func:`epoch_pair_ids`); the loss evaluations in the report use all of them."""
    resolution: float = 0.34
    """Working size as a fraction of the depth resolution."""
    train: str = "all"
    """"all", or "decoders" (encoder frozen)."""
    refine_channels: int = 16
    """Width of the edge refiner trained with the network at the working resolution (0: none, the paper's
    network)."""
    lambda_disparity: float = 0.1
    """Weight of the disparity loss."""
    robust_px: float = 2.0
    """Scale of the robust penalty in pixels (0: plain losses, as in the paper)."""
    min_valid_fraction: float = 0.1
    """Pairs with less valid flow are dropped."""
    anchor_weight: float = 0.0
    """Sparse-point anchor: log-depth L1 to the SfM points (0: off)."""
    smoothness_weight: float = 0.0
    """Edge-aware smoothness of disparity (0: off)."""
    precision: str = "auto"
    """Number format of the training passes: "auto" (bfloat16 autocast where the CPU (AMX, AVX512-BF16) or
    GPU computes it natively, see :func:`cvd.device.native_bf16`; float32 elsewhere), "bf16" or "fp32"
    (evaluation and the written depth are always float32)."""
    seed: int = 0
    """Seed of the pair order and the initial state."""

    # post-processing of the written depth
    edge_steepness: float = 16.0
    """Sharpening of depth edges when the working-resolution depth is upsampled
    (:func:`sharpen_depth_edges`; 0: plain bilinear)."""
    edge_pick_gap: int = 4
    """After that, each depth-edge pixel takes its nearer or farther neighbourhood's depth where that
    explains the colours of the frames 1, 2, 4 ... up to this many before and after it better
    (:func:`pick_edge_depths`; 0: off)."""
    edge_pick_margin: float = 0.2
    """A nearer or farther depth replaces an edge pixel's own only where its colour difference is under
    (1 - this) times the own depth's."""
    fuse_max_gap: int = 16
    """The written depth of each frame is averaged with its neighbours' at gaps 1, 2, 4 ... up to this
    many frames, moved into it with the camera poses, where they agree (:func:`fuse_views`; 0: off)."""
    fuse_tolerance: float = 0.15
    """Relative depth difference up to which a neighbour's depth counts as the same surface in the fusion."""
    fuse_rounds: int = 4
    """Rounds of the fusion, each on the previous round's depth."""

    # guards: checks that stop a run going wrong
    max_flow_residual_px: float = 3.0
    """Stop (exit 3) before training when the flow's median residual to the SfM geometry exceeds this
    (:func:`pose_flow_residual`; a wrong reconstruction; 0: no check)."""
    grad_clip: float = 1.0
    """Gradient-norm limit (0: off)."""
    diverge_factor: float = 10.0
    """Stop (exit 3) when an epoch's loss exceeds this times the starting loss."""
    max_saturated: float = 0.5
    """Stop (exit 3) when more than this share of the depth sits at the network's bounds (the degenerate
    all-far solution, where the disparity loss vanishes)."""

    def validate(self) -> None:
        if self.train not in TRAINABLE:
            raise CvdError(f"finetune.train must be one of {', '.join(TRAINABLE)}, got {self.train!r}")
        if not 0.1 <= self.resolution <= 1.0:
            raise CvdError(f"finetune.resolution must be in [0.1, 1], got {self.resolution}")
        if self.refine_channels < 0:
            raise CvdError(f"finetune.refine_channels must be >= 0 (0: no edge refiner), got {self.refine_channels}")
        if (self.epochs < 0 or self.warm_start_steps < 0 or self.warm_start_steps_per_frame < 0
                or self.pairs_per_batch < 1 or self.warm_start_batch < 1):
            raise CvdError("finetune.epochs, warm_start_steps and warm_start_steps_per_frame must be >= 0, "
                           "batch sizes >= 1")
        if self.epoch_min_gap < 1:
            raise CvdError(f"finetune.epoch_min_gap must be >= 1 (1: all pairs), got {self.epoch_min_gap}")
        if self.precision not in PRECISIONS:
            raise CvdError(f"finetune.precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        weights = {"anchor_weight": self.anchor_weight, "smoothness_weight": self.smoothness_weight,
                   "prior_weight": self.prior_weight}
        negative = [f"{name} = {value}" for name, value in weights.items() if value < 0]
        if negative:
            raise CvdError(f"finetune loss weights must be >= 0 (0: off), got {', '.join(negative)}")
        if self.fuse_max_gap < 0 or not 0 < self.fuse_tolerance < 1 or self.fuse_rounds < 1:
            raise CvdError(f"finetune.fuse_max_gap must be >= 0, fuse_tolerance between 0 and 1 and fuse_rounds "
                           f">= 1, got {self.fuse_max_gap}, {self.fuse_tolerance} and {self.fuse_rounds}",
                           hint="the defaults are fuse_max_gap = 16 (0 turns the fusion off), fuse_tolerance = 0.15 "
                                "and fuse_rounds = 4")
        if self.edge_steepness < 0:
            raise CvdError(f"finetune.edge_steepness must be >= 0 (0: plain bilinear upsampling), got "
                           f"{self.edge_steepness}", hint="the default is 16")
        if self.edge_pick_gap < 0 or not 0 <= self.edge_pick_margin < 1:
            raise CvdError(f"finetune.edge_pick_gap must be >= 0 (0: off) and edge_pick_margin in [0, 1), got "
                           f"{self.edge_pick_gap} and {self.edge_pick_margin}",
                           hint="the defaults are edge_pick_gap = 4 and edge_pick_margin = 0.2")
        if self.fill_lambda < 0 or self.fill_sigma_color <= 0:
            raise CvdError(f"finetune.fill_lambda must be >= 0 and fill_sigma_color > 0, got {self.fill_lambda} "
                           f"and {self.fill_sigma_color}", hint="the defaults are fill_lambda = 32 (0 turns the fill "
                           "off) and fill_sigma_color = 8")
        if self.max_flow_residual_px < 0:
            raise CvdError(f"finetune.max_flow_residual_px must be >= 0 (0: no camera check), got "
                           f"{self.max_flow_residual_px}", hint="the default is 3 px")
        if self.far_sigma_px < 0 or self.far_sigmas < 0 or self.far_max_ratio <= FAR_MIN_RATIO:
            raise CvdError(f"finetune.far_sigma_px and far_sigmas must be >= 0 and finetune.far_max_ratio above "
                           f"{FAR_MIN_RATIO:g}, got {self.far_sigma_px}, {self.far_sigmas} and {self.far_max_ratio}",
                           hint="the defaults are far_sigma_px = 0.2, far_sigmas = 2 and far_max_ratio = 20")
        if self.fit_max_std < 0:
            raise CvdError(f"finetune.fit_max_std must be >= 0 (0: off), got {self.fit_max_std}",
                           hint="it is a share of each pixel's least-squares inverse depth, e.g. 0.2")


@dataclass
class FinetuneResult:
    """(N, H, W) fine-tuned depth at depth resolution, in SfM units, and the stage summary."""

    depth: np.ndarray
    summary: dict
    weights_path: Path  # the fine-tuned network

    @classmethod
    def load(cls, root: Path) -> "FinetuneResult":
        summary = read_json(root / "stage.json", "stage record")["summary"]
        return cls(np.load(root / "depth.npy"), summary, root / "weights.safetensors")


def frame_images(rec: Reconstruction, size: tuple[int, int]) -> torch.Tensor:
    """(N, 3, H, W) uint8 RGB frames of the reconstruction at ``size`` (W, H)."""
    imgs = [read_image(rec.image_path(f.name)) for f in rec.cameras.frames]
    imgs = [im if im.shape[1::-1] == tuple(size) else cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in imgs]
    return torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2)


def working_size(size: tuple[int, int], resolution: float) -> tuple[int, int]:
    """(w, h) the network trains and predicts at: ``resolution`` times the depth resolution ``size`` (W, H)."""
    return max(8, round(size[0] * resolution)), max(8, round(size[1] * resolution))


class ClipTensors:
    """Everything fine-tuning reads, at working resolution, as tensors on ``device``."""

    def __init__(self, rec: Reconstruction, store: FlowStore, prior: PriorDepth, cfg: FinetuneConfig, device):
        cams = rec.cameras
        W0, H0 = cams.width, cams.height
        self.size = working_size((W0, H0), cfg.resolution)
        W, H = self.size
        self.device = device
        self.images = frame_images(rec, self.size).float().div(255).to(device)
        self.K = torch.tensor(np.stack([rescale_intrinsics(f.K, (W0, H0), self.size) for f in cams.frames]),
                              dtype=torch.float32, device=device)
        self.poses = torch.tensor(cams.poses(), dtype=torch.float32, device=device)
        self.prior = torch.from_numpy(np.stack([cv2.resize(d, self.size, interpolation=cv2.INTER_AREA)
                                                for d in prior.depth])).to(device)
        sx, sy = W / W0, H / H0
        self.flow_scale = sx  # working pixels per pixel of the stored flow
        self.pairs, self.dropped = [], []
        flows, masks = [], []
        for i, j in store.pairs:
            if min(store.valid_fraction[(i, j)]) < cfg.min_valid_fraction:
                self.dropped.append((i, j))
                continue
            pf = store.load(i, j)
            for f, m in ((pf.flow_ij, pf.mask_ij), (pf.flow_ji, pf.mask_ji)):
                f = cv2.resize(f, self.size, interpolation=cv2.INTER_AREA) * np.float32([sx, sy])
                m = cv2.resize(m.astype(np.float32), self.size, interpolation=cv2.INTER_AREA) > 0.999
                flows.append(torch.from_numpy(f).half())
                masks.append(torch.from_numpy(m))
            self.pairs.append((i, j))
        if not self.pairs:
            raise CvdError("no frame pair has enough valid optical flow to fine-tune on",
                           hint="the clip has too little overlap between frames or too much motion blur",
                           code=EXIT_RECONSTRUCTION)
        self.flows = torch.stack(flows).to(device)  # (2P, H, W, 2): pair p is i->j at 2p, j->i at 2p+1
        self.masks = torch.stack(masks).to(device)
        self.sparse = []  # per frame (uv, z) of its SfM points, for the anchor term only
        for k in range(len(cams.frames) if cfg.anchor_weight > 0 else 0):
            uv, z = sparse_depth_samples(rec, k)
            uv = uv * np.float32([sx, sy]) + np.float32([0.5 * sx - 0.5, 0.5 * sy - 0.5])
            self.sparse.append((torch.tensor(uv, dtype=torch.float32, device=device),
                                torch.tensor(z, dtype=torch.float32, device=device)))

    def pair_batch(self, pair_ids: list[int]) -> dict:
        """Both directions of the given pairs: index tensors into the frames and (2P, ...) flow/masks."""
        rows = torch.tensor([2 * p + d for p in pair_ids for d in (0, 1)], device=self.device)
        src = [self.pairs[p][d] for p in pair_ids for d in (0, 1)]
        dst = [self.pairs[p][1 - d] for p in pair_ids for d in (0, 1)]
        return {"src": src, "dst": dst, "flow": self.flows[rows].float(), "mask": self.masks[rows]}


def saturated_share(depth: torch.Tensor, scale: float) -> float:
    """Share of (B, H, W) depth within 5 % of the bounds of ``scale * disparity_to_depth``."""
    near, far = scale / (MIN_DISP + (MAX_DISP - MIN_DISP)), scale / MIN_DISP
    return float(((depth > 0.95 * far) | (depth < 1.05 * near)).float().mean())


def network_depth(model, images: torch.Tensor, scale: float, dtype: torch.dtype | None = None) -> torch.Tensor:
    """(B, 3, H, W) -> (B, H, W) float32 depth in SfM units; the network runs under autocast to
    ``dtype`` when given."""
    with torch.autocast(images.device.type, dtype=dtype or torch.bfloat16, enabled=dtype is not None):
        disparity = model.predict_disparity(images)
    return scale * disparity_to_depth(disparity.float())[:, 0]


def pair_losses(depth: torch.Tensor, index: dict, batch: dict, clip: ClipTensors, cfg: FinetuneConfig):
    """Mean spatial and disparity loss of a pair batch; ``depth`` holds the frames in ``index``."""
    src = torch.tensor([index[k] for k in batch["src"]], device=depth.device)
    dst = torch.tensor([index[k] for k in batch["dst"]], device=depth.device)
    gs = torch.tensor(batch["src"], device=depth.device)
    gd = torch.tensor(batch["dst"], device=depth.device)
    dst_from_src = clip.poses[gd] @ torch.linalg.inv(clip.poses[gs])
    spatial, disparity, _ = geometric_pair_losses(depth[src], depth[dst], batch["flow"], batch["mask"],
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


def _combine(estimates: list[torch.Tensor], cfg: FinetuneConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel median of a frame's (H, W) depth estimates (NaN = none) and the trusted mask:
    at least ``min_views`` estimates within ``max_spread`` of the median."""
    stack = torch.stack(estimates)
    med = stack.nanmedian(0).values
    agree = ((stack - med).abs() <= cfg.max_spread * med).sum(0)
    return med, (agree >= min(cfg.min_views, len(estimates))) & torch.isfinite(med)


@torch.no_grad()
def triangulated_targets(clip: ClipTensors, cfg: FinetuneConfig, fit: tuple | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, H, W) depth triangulated from the flow of each frame's pairs, and the trusted mask.

    Each pair up to ``triangulation_max_gap`` gives an estimate per pixel with at least
    ``min_parallax_deg`` of parallax. In the hierarchy only every 2^k-th frame has pairs at
    gap 2^(k+1), so the first pass's trusted depth of every frame j is then moved along the
    flow into each frame i paired with it, as one more estimate for i. The median over all
    estimates is the target where trusted; elsewhere the trusted depth spread along the image
    (:func:`guided_fill`) where enough trusted pixels lie near in space and colour, else the prior,
    fitted per frame to it (:func:`fit_inverse_depth`); in both cases no nearer than the
    far-field bound (:func:`far_field_bound`,
    where it lies between ``FAR_MIN_RATIO`` and ``far_max_ratio`` times the frame's median
    trusted depth). With the bound on, pixels where the prior scaled by its median ratio is
    beyond ``FAR_MIN_RATIO`` times that median are also no nearer than the scaled prior: a
    positive shift in the disparity fit would put them all nearer than 1 / shift (on the
    rendered street 603 the sky at 350 m came out at 0.2x its depth). Where ``fit_max_std`` is
    set, untrusted pixels whose least-squares depth over all their pairs (of every gap) is sure
    to within that share take it instead, and count as trusted (distant content that no single
    pair triangulates). ``fit``: the clip's :func:`flow_depth_fit` when the caller has it already.
    """
    N = len(clip.images)
    H, W = clip.prior.shape[-2:]
    nan = torch.full((H, W), float("nan"), device=clip.images.device)
    direct: list[list[torch.Tensor]] = [[] for _ in range(N)]
    links = []  # (a, b, row): flow row from frame a to frame b
    for p, (i, j) in enumerate(clip.pairs):
        if j - i > cfg.triangulation_max_gap:
            continue
        for d, (a, b) in enumerate(((i, j), (j, i))):
            T = (clip.poses[b] @ torch.linalg.inv(clip.poses[a]))[None]
            depth, parallax = triangulate_flow(clip.flows[2 * p + d][None].float(), clip.K[a][None], clip.K[b][None], T)
            ok = clip.masks[2 * p + d] & (parallax[0] >= cfg.min_parallax_deg) & (depth[0] > 0)
            direct[a].append(torch.where(ok, depth[0], nan))
            links.append((a, b, 2 * p + d))
    first = [_combine(e or [nan], cfg) for e in direct]
    moved: list[list[torch.Tensor]] = [[] for _ in range(N)]
    grid = pixel_grid(H, W, clip.images.device)
    for a, b, row in links:
        med_b, trusted_b = first[b]
        target = grid + clip.flows[row].float()
        at = lambda m: sample(m[None, None].float(), target[None], mode="nearest")[0, 0]
        d_b = at(torch.where(trusted_b, med_b, 0.0))
        a_from_b = relative_pose(clip.poses[b][None], clip.poses[a][None])
        z = transform_points(a_from_b, unproject_pixels(target[None], d_b[None], clip.K[b][None]))[0, ..., 2]
        ok = clip.masks[row] & (at(trusted_b) > 0.5) & (d_b > 0) & (z > 0)
        moved[a].append(torch.where(ok, z, nan))
    if fit is None and (cfg.far_sigma_px > 0 or cfg.fit_max_std > 0):
        fit = flow_depth_fit(clip)  # the far-field bound and the confident fit share it
    far = far_field_bound(clip, cfg, fit)
    fitted = None
    if cfg.fit_max_std > 0:
        inverse_depth, std, n = far_field_inverse_depth(clip, cfg, fit)
        sure = (n >= FAR_MIN_PAIRS) & (inverse_depth > 0) & (std < cfg.fit_max_std * inverse_depth)
        fitted = torch.where(sure, 1.0 / inverse_depth.clamp_min(1e-12), nan)
    target = clip.prior.clone()
    trusted = torch.zeros_like(target, dtype=torch.bool)
    for k in range(N):
        med, ok = _combine(direct[k] + moved[k] or [nan], cfg)
        fill = fit_inverse_depth(clip.prior[k], med, ok)
        if cfg.fill_lambda > 0 and ok.any():
            fill = guided_fill(clip.images[k], med, ok, fill, cfg.fill_lambda, cfg.fill_sigma_color)
        if far is not None:
            typical = med[ok].median() if ok.any() else fill.median()
            bound = far[k].clamp_max(cfg.far_max_ratio * typical)
            if ok.any():  # the fit's shift in disparity caps depth: far pixels also get the scaled prior
                scaled = clip.prior[k] * (med[ok] / clip.prior[k][ok]).median()
                fill = torch.where(scaled >= FAR_MIN_RATIO * typical, torch.maximum(fill, scaled), fill)
            fill = torch.maximum(fill, torch.where(bound >= FAR_MIN_RATIO * typical, bound, 0.0))
        if fitted is not None:
            sure = ~ok & torch.isfinite(fitted[k])
            med, ok = torch.where(sure, fitted[k], med), ok | sure
        target[k] = torch.where(ok, med, fill)
        trusted[k] = ok
    return target, trusted


GUIDED_FILL_SUPPORT = 1e-3  # least smoothed share of trusted pixels behind a guided fill value


def guided_fill(image: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, fallback: torch.Tensor,
                lam: float, sigma_color: float) -> torch.Tensor:
    """(H, W) depth where ``mask`` holds, elsewhere its inverse spread along the (3, H, W) image
    by normalised edge-aware smoothing (OpenCV's fast global smoother of the masked inverse depth
    over that of the mask), so that an untrusted pixel takes the depth of trusted pixels of its
    colour nearby: depth edges follow image edges. ``fallback`` where the smoothed mask is below
    ``GUIDED_FILL_SUPPORT`` (no trusted pixel of that colour within reach)."""
    guide = (image.permute(1, 2, 0) * 255).round().to(torch.uint8).cpu().numpy()
    inverse = torch.where(mask, 1.0 / depth.clamp_min(1e-6), 0.0).float().cpu().numpy()
    support = cv2.ximgproc.fastGlobalSmootherFilter(guide, mask.float().cpu().numpy(), lam, sigma_color)
    spread = cv2.ximgproc.fastGlobalSmootherFilter(guide, inverse, lam, sigma_color) / np.maximum(support, 1e-6)
    support, spread = (torch.from_numpy(a).to(depth.device) for a in (support, spread))
    filled = torch.where((support >= GUIDED_FILL_SUPPORT) & (spread > 0), 1.0 / spread.clamp_min(1e-6), fallback)
    return torch.where(mask, depth, filled)


FAR_MIN_PAIRS = 3  # pair directions a pixel needs for the bound (and for its own noise estimate)
# The bound acts only beyond this multiple of the frame's median triangulated depth: nearer
# untrusted pixels (depth edges, blur) keep the fitted prior. On the shaky rendered room (seed
# 605) the bound without this limit made the untrusted pixels' target worse (AbsRel 0.17 -> 0.25
# at 3.4-4.5 m); with it, indoor clips are unchanged and street keeps its gain.
FAR_MIN_RATIO = 2.0


@torch.no_grad()
def flow_depth_fit(clip: ClipTensors) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, H, W) joint least-squares inverse depth of each pixel over the flow of all its pairs
    (:func:`cvd.geometry.inverse_depth_normal_terms`), the flow's RMS residual to that fit per
    pair direction (working pixels), the fit's normal-equation weight and the number of pair
    directions behind it."""
    aa, ab, bb, n = (torch.zeros_like(clip.prior) for _ in range(4))
    for p, (i, j) in enumerate(clip.pairs):
        for d, (a, b) in enumerate(((i, j), (j, i))):
            T = relative_pose(clip.poses[a][None], clip.poses[b][None])
            terms = inverse_depth_normal_terms(clip.flows[2 * p + d][None].float(), clip.K[a][None], clip.K[b][None], T)
            m = clip.masks[2 * p + d]
            for total, t in zip((aa, ab, bb), terms):
                total[a] += torch.where(m, t[0], 0.0)
            n[a] += m.float()
    bb = bb.clamp_min(1e-12)
    residual = ((aa - ab**2 / bb).clamp_min(0) / (n - 1).clamp_min(1)).sqrt()
    return ab / bb, residual, bb, n


@torch.no_grad()
def far_field_inverse_depth(clip: ClipTensors, cfg: FinetuneConfig,
                            fit: tuple | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, H, W) least-squares inverse depth of each pixel (:func:`flow_depth_fit`, or ``fit``
    when given), its standard deviation and the number of pair directions behind it. The flow
    noise behind the standard deviation is the pixel's own residual, at least ``far_sigma_px``."""
    inverse_depth, residual, bb, n = fit or flow_depth_fit(clip)
    sigma = torch.maximum(residual, torch.tensor(cfg.far_sigma_px * clip.flow_scale))
    return inverse_depth, sigma / bb.sqrt(), n


def _cameras_refused(residual: float, cfg: FinetuneConfig, confidence: dict[str, float | None]) -> CvdError:
    """The camera check's error: the residual when pixels had enough pairs to measure it, else
    that none had, and the frames whose flow agrees least with their poses' epipolar lines."""
    if residual == residual:  # not nan
        what = (f"the flow's median residual to the best depth along the camera geometry is {residual:.2f} px "
                f"(at most {cfg.max_flow_residual_px:g} px where the reconstruction is right)")
    else:
        what = (f"no pixel keeps flow consistent with the camera geometry in {FAR_MIN_PAIRS} or more pairs "
                "(the flow stage drops flow that leaves its epipolar line)")
    worst = sorted((c, name) for name, c in confidence.items() if c is not None)[:5]
    frames = ", ".join(f"{name} ({100 * c:.0f} %)" for c, name in worst)
    return CvdError(f"the SfM cameras do not explain the optical flow: {what}, so the poses or the intrinsics "
                    f"are wrong; the share of each frame's flow on its epipolar lines is lowest at {frames}",
                    hint="give the intrinsics (--intrinsics), or try --set sfm.matching=exhaustive, "
                         "--set sfm.mapper=incremental or another --set sfm.camera_model; the work folder is kept",
                    code=EXIT_RECONSTRUCTION)


def pose_flow_residual(clip: ClipTensors, fit: tuple | None = None) -> float:
    """Median over the pixels seen in at least ``FAR_MIN_PAIRS`` pair directions of the flow's
    RMS residual to the best depth along the SfM geometry (:func:`flow_depth_fit`, or ``fit`` when
    given), in pixels of the stored flow: near the flow's own noise when the poses and intrinsics
    are right."""
    _, residual, _, n = fit or flow_depth_fit(clip)
    seen = n >= FAR_MIN_PAIRS
    return float(residual[seen].median()) / clip.flow_scale if seen.any() else float("nan")


@torch.no_grad()
def far_field_bound(clip: ClipTensors, cfg: FinetuneConfig, fit: tuple | None = None) -> torch.Tensor | None:
    """(N, H, W) lower bound on each pixel's depth from the flow of all its pairs, or None when off.

    Distant points (sky, the end of a street) have too little parallax to triangulate, but
    their flow still says how far they are at least: the least-squares inverse depth plus
    ``far_sigmas`` standard deviations (:func:`far_field_inverse_depth`) is an upper bound on
    the inverse depth. Pixels seen in fewer than ``FAR_MIN_PAIRS`` pair directions get 0 (no
    bound); pixels whose bound on the inverse depth is not positive get infinity (callers cap it).
    ``fit``: as in :func:`far_field_inverse_depth`."""
    if cfg.far_sigma_px <= 0:
        return None
    inverse_depth, std, n = far_field_inverse_depth(clip, cfg, fit)
    upper = inverse_depth + cfg.far_sigmas * std
    bound = torch.where(upper > 0, 1.0 / upper.clamp_min(1e-12), torch.full_like(upper, float("inf")))
    return torch.where(n >= FAR_MIN_PAIRS, bound, 0.0)


def fit_inverse_depth(prior: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, min_pixels: int = 100) -> torch.Tensor:
    """The prior (H, W) mapped by the least-squares affine fit 1/D = a / prior + b to ``depth`` on
    ``mask`` (a scale and a shift in disparity, as for relative-depth networks), so that it
    continues the triangulated depth where there is none; the prior unchanged when the fit
    has too few pixels or is not increasing."""
    if mask.sum() < min_pixels:
        return prior
    x, y = 1.0 / prior[mask], 1.0 / depth[mask]
    A = torch.stack([x, torch.ones_like(x)], 1)
    a, b = torch.linalg.lstsq(A, y[:, None]).solution[:, 0]
    if a <= 0:
        return prior
    inv = a / prior + b
    return torch.where(inv > 0, 1.0 / inv.clamp_min(1e-6), prior.amax())


@torch.no_grad()
def fuse_views(depth: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, max_gap: int,
               tolerance: float, rounds: int = 1, chunk: int = 8) -> tuple[torch.Tensor, float]:
    """Each frame's (N, H, W) depth averaged with the depth of the frames 1, 2, 4 ... ``max_gap``
    before and after it, moved into its camera (:func:`cvd.geometry.depth_seen_from_other_view`;
    K: (N, 3, 3), cam_from_world: (N, 4, 4)), on the pixels where that agrees with its own within
    ``tolerance`` (relative), so occlusions and depth edges keep their own depth; ``rounds`` times,
    each round on the last one's result, so agreement also spreads beyond ``max_gap``. Also returns
    the mean number of views behind a pixel in the last round (1: nothing fused). ``chunk`` frames
    are moved at a time, which bounds the temporary memory (the result does not depend on it)."""
    N = len(depth)
    count = torch.ones_like(depth)
    for _ in range(rounds if max_gap > 0 else 0):
        total, count = depth.clone(), torch.ones_like(depth)
        for gap in (2**k for k in range(max_gap.bit_length())):  # powers of two up to max_gap
            for lo in range(0, N - gap, chunk):
                hi = min(lo + chunk, N - gap)
                for a, b in ((slice(lo + gap, hi + gap), slice(lo, hi)), (slice(lo, hi), slice(lo + gap, hi + gap))):
                    # frames a take the depth of frames b = a -/+ gap
                    z, valid = depth_seen_from_other_view(depth[a], depth[b], K[a], K[b],
                                                          relative_pose(cam_from_world[a], cam_from_world[b]))
                    agree = valid & ((z - depth[a]).abs() <= tolerance * depth[a])
                    total[a] += torch.where(agree, z, 0.0)
                    count[a] += agree.float()
        depth = total / count
    return depth, round(float(count.mean()), 3)


@torch.no_grad()
def _predict_all(model, clip: ClipTensors, scale: float) -> torch.Tensor:
    """(N, H, W) depth of every frame at working resolution, 4 frames a pass, in eval mode."""
    model.eval()
    depth = torch.cat([network_depth(model, clip.images[k:k + 4], scale) for k in range(0, len(clip.images), 4)])
    model.train()
    return depth


EDGE_WINDOW = 5  # working pixels: the neighbourhood whose extremes an edge pixel is pulled towards
EDGE_MIN_RATIO = 1.2  # ... where they differ by more than this factor in depth


def sharpen_depth_edges(depth: torch.Tensor, size: tuple[int, int], steepness: float) -> torch.Tensor:
    """(N, H, W) depth at ``size`` from (N, h, w) depth, upsampled with its soft edges made steep.

    Where the ``EDGE_WINDOW`` neighbourhood of a pixel spans more than ``EDGE_MIN_RATIO`` in depth,
    its log depth v, at t = (v - lo) / (hi - lo) between the neighbourhood's extremes, becomes
    lo + sigmoid(steepness (t - 1/2)) (hi - lo), with v, lo and hi upsampled bilinearly in log
    depth: a ramp (t = 1/2 with a centred window) stays, a blurred step becomes a steep one, so
    fewer pixels float between surfaces. ``steepness`` 0: plain bilinear upsampling of the depth.
    """
    if steepness == 0:
        return _upsample(depth[:, None].float(), size)[:, 0]
    v = _upsample(depth[:, None].float().log(), size)
    lo, hi = (x[:, None].log() for x in depth_edge_extremes(depth, size))
    span = hi - lo
    t = ((v - lo) / span.clamp_min(1e-6)).clamp(0, 1)
    steep = lo + torch.sigmoid(steepness * (t - 0.5)) * span
    return torch.where(span > math.log(EDGE_MIN_RATIO), steep, v)[:, 0].exp()


def _upsample(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False) if x.shape[-2:] != size else x


def depth_edge_extremes(depth: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest and farthest depth of each pixel's ``EDGE_WINDOW`` neighbourhood in the (N, h, w)
    depth, upsampled to ``size`` bilinearly in log depth: two (N, H, W) maps."""
    log_depth = depth[:, None].float().log()
    far = _upsample(F.max_pool2d(log_depth, EDGE_WINDOW, 1, EDGE_WINDOW // 2), size)
    near = _upsample(-F.max_pool2d(-log_depth, EDGE_WINDOW, 1, EDGE_WINDOW // 2), size)
    return near[:, 0].exp(), far[:, 0].exp()


EDGE_PICK_WINDOW = 3  # pixels: the colour difference of a candidate depth is averaged over this window


def pick_edge_depths(depth: torch.Tensor, near: torch.Tensor, far: torch.Tensor, images: torch.Tensor,
                     K: torch.Tensor, cam_from_world: torch.Tensor, max_gap: int, margin: float) -> tuple[torch.Tensor, float]:
    """(N, H, W) depth whose depth-edge pixels take their ``near`` or ``far`` depth (N, H, W each;
    :func:`depth_edge_extremes`, an edge where they differ by more than ``EDGE_MIN_RATIO``)
    wherever that explains the frames better.

    A candidate's cost in frame i is the colour difference between each pixel and where the
    candidate depth puts it in the frames i -/+ 1, 2, 4 ... ``max_gap`` (``images``: (N, 3, H, W);
    K: (N, 3, 3), cam_from_world: (N, 4, 4)), averaged over an ``EDGE_PICK_WINDOW`` window and over
    the views on each side; the side with the lower cost counts, since the background beside an
    object is hidden from the views on one side. A candidate replaces the depth where its cost is
    under (1 - ``margin``) times the depth's own; the choices are then smoothed by a 3x3 majority.
    Also returns the share of pixels changed."""
    N, H, W = depth.shape
    gaps = [2**k for k in range(max_gap.bit_length())]
    window = lambda x, pad: F.avg_pool2d(x[:, None], EDGE_PICK_WINDOW, 1, EDGE_PICK_WINDOW // 2,
                                         count_include_pad=pad)[:, 0]
    out, changed = depth.clone(), 0
    for i in range(N):
        edge = far[i] > EDGE_MIN_RATIO * near[i]
        if not edge.any():
            continue
        candidates = torch.stack([depth[i], torch.where(edge, near[i], depth[i]), torch.where(edge, far[i], depth[i])])
        cost = torch.full_like(candidates, math.inf)
        for side in (-1, 1):
            views = [i + side * g for g in gaps if 0 <= i + side * g < N]
            if not views:
                continue
            j = torch.tensor(views).repeat_interleave(len(candidates))  # view-major, candidates within
            uv, z = reproject(candidates.repeat(len(views), 1, 1), K[i].expand(len(j), 3, 3), K[j],
                              relative_pose(cam_from_world[i].expand(len(j), 4, 4), cam_from_world[j]))
            seen = in_image(uv, H, W) & (z > 0)
            error = torch.where(seen, (sample(images[j].float(), uv) - images[i].float()).abs().mean(1), 0.0)
            total = window(error.view(len(views), -1, H, W).sum(0), False)
            count = window(seen.view(len(views), -1, H, W).sum(0).float(), False)
            cost = torch.minimum(cost, torch.where(count > 0.5, total / count.clamp_min(1e-6), math.inf))
        best = cost.argmin(0)
        better = edge & (cost.gather(0, best[None])[0] < (1 - margin) * cost[0])
        choice = torch.where(better, best, 0)
        votes = window(F.one_hot(choice, len(candidates)).permute(2, 0, 1).float(), True)
        choice = torch.where(votes.max(0).values > 0.5, votes.argmax(0), 0)
        out[i] = candidates.gather(0, choice[None])[0]
        changed += int((choice > 0).sum())
    return out, round(changed / depth.numel(), 4)


def predict_at(model, clip: ClipTensors, scale: float, size: tuple[int, int],
               edge_steepness: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, H, W) float32 CPU depth of every frame at ``size`` (H, W), upsampled from the working
    resolution (:func:`sharpen_depth_edges`), before any view fusion, with the extremes of its
    edges (:func:`depth_edge_extremes`) that :func:`pick_edge_depths` chooses from."""
    work = _predict_all(model, clip, scale).float().cpu()
    return (sharpen_depth_edges(work, size, edge_steepness), *depth_edge_extremes(work, size))


def _evaluate(model, clip: ClipTensors, scale: float, cfg: FinetuneConfig) -> dict:
    """Mean spatial and disparity loss over all kept pairs (no gradients)."""
    depth = _predict_all(model, clip, scale)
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


def _save_checkpoint(path: Path, key: str, model, opt, phase: str, done: int, history: list,
                     lr_scale: float = 1.0, restarts: int = 0) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"key": key, "model": model.state_dict(), "optimizer": opt.state_dict(), "phase": phase,
                "done": done, "history": json.dumps(history), "lr_scale": lr_scale,
                "restarts": restarts}, tmp)
    os.replace(tmp, path)


class LossSpikeGuard:
    """Rolls an optimisation back when its loss climbs.

    The mean loss of each window of ``window`` steps is compared with the best window's. Above
    ``factor`` times it, the model and optimiser return to their state at the end of the best
    window and ``lr_scale`` drops to a third; after ``max_restarts`` such returns the run stops.
    (The rendered orbit 622 took the warm start's peak rate of 3e-3 badly: its loss rose from
    0.15 to 1.6 over 150 steps and the network's output saturated for good. Healthy warm starts
    swing by up to 1.6x between windows while the rate is high, e.g. room 621.)"""

    def __init__(self, model, opt, lr_scale: float = 1.0, restarts: int = 0, window: int = 25,
                 factor: float = 3.0, max_restarts: int = 3):
        self.model, self.opt, self.lr_scale = model, opt, lr_scale
        self.window, self.factor, self.max_restarts = window, factor, max_restarts
        self.losses: list[float] = []
        self.best, self.saved, self.restarts = math.inf, None, restarts

    def update(self, loss: float, done: int) -> int:
        """Record the loss of the step that made ``done`` steps; returns the step count to go on from."""
        self.losses.append(loss)
        if len(self.losses) < self.window:
            return done
        mean, self.losses = sum(self.losses) / self.window, []
        if mean < self.best:
            self.best = mean
            self.saved = (copy.deepcopy(self.model.state_dict()), copy.deepcopy(self.opt.state_dict()), done)
        elif mean > self.factor * self.best and self.saved is not None:
            if self.restarts == self.max_restarts:
                raise _diverged(f"the warm-start loss climbed again ({mean:.3g} against {self.best:.3g}) after "
                                f"{self.restarts} restarts at lower learning rates")
            self.restarts += 1
            self.lr_scale /= 3
            state, opt_state, done = self.saved
            self.model.load_state_dict(state)
            self.opt.load_state_dict(copy.deepcopy(opt_state))  # the optimiser updates its state in place
        return done


FULL_RATE_STEPS = 150  # shorter warm starts get a proportionally lower peak learning rate


def warm_start_step_count(cfg: FinetuneConfig, frames: int) -> int:
    """The warm start's steps for a clip of ``frames`` frames: ``warm_start_steps``, at most
    ``warm_start_steps_per_frame`` per frame when that is set. Off by default: a third of the
    steps served the rendered 12-frame clips but cost one real 16-frame clip 10 % AbsRel
    (docs/notes/2026-12-22-warm-start-steps.md)."""
    if cfg.warm_start_steps_per_frame <= 0:
        return cfg.warm_start_steps
    return min(cfg.warm_start_steps, cfg.warm_start_steps_per_frame * frames)


def warm_start_lr(step: int, steps: int, peak: float) -> float:
    """Learning rate of warm-start step ``step`` of ``steps``: linear warm-up over the first
    tenth, then a cosine decay from the peak to 5 % of it. The peak is ``peak`` from
    ``FULL_RATE_STEPS`` steps on and proportionally lower below: a short warm start at a high
    rate leaves the network far from both the prior and its targets."""
    peak = peak * min(1.0, steps / FULL_RATE_STEPS)
    warmup = max(1, steps // 10)
    if step < warmup:
        return peak * (step + 1) / warmup
    t = (step - warmup) / max(1, steps - warmup)
    return peak * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t)))


def _step(loss: torch.Tensor, opt, params, cfg: FinetuneConfig, where: str) -> None:
    """One optimiser step, refusing a non-finite loss."""
    if not torch.isfinite(loss):
        raise _diverged(f"non-finite loss {where}")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    opt.step()


def epoch_pair_ids(pairs: list[tuple[int, int]], min_gap: int) -> np.ndarray:
    """Indices of the pairs ``(i, j)`` the epochs train on: those at least ``min_gap`` frames apart,
    or, where no pair is that far apart, those at the largest gap there is.

    Consecutive frames see a depth error as a small displacement, so their spatial loss says
    little, and the view fusion makes neighbours agree anyway: without the gap-1 pairs (59 of 166
    on 60 frames) the epochs took about 40 % less time, with AbsRel 4-12 % lower on the rendered room,
    orbit and street clips 691-693 (docs/notes/2026-12-18-epoch-min-gap.md)."""
    gaps = np.array([j - i for i, j in pairs])
    return np.flatnonzero(gaps >= min(min_gap, int(gaps.max())))


def _diverged(message: str) -> CvdError:
    return CvdError(f"fine-tuning diverged: {message}",
                    hint="the flow or poses of this clip are unreliable; try the default preset (robust losses), "
                         "a lower finetune.lr, or fewer large-gap pairs (pairs.max_gap); the work folder is kept",
                    code=EXIT_RECONSTRUCTION)


def run(rec: Reconstruction, store: FlowStore, prior: PriorDepth, prior_cfg: PriorConfig, work: Path,
        cfg: FinetuneConfig, upstream_key: str, device: torch.device, progress: bool = True) -> tuple[FinetuneResult, str]:
    """Run (or reuse, or resume) the fine-tuning stage."""
    cfg.validate()
    stage = StageDir(work, "finetune")
    key = fingerprint("finetune", cfg, upstream_key)
    if stage.is_done(key):
        return FinetuneResult.load(stage.path), key
    ckpt_path = stage.path / "checkpoint.pt"
    resumed = None
    if ckpt_path.is_file():
        try:
            ck = torch.load(ckpt_path, map_location=device, weights_only=True)
            resumed = ck if ck.get("key") == key else None
        except Exception:
            resumed = None
    if resumed is None:
        stage.begin()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    model, _ = load_prior(prior_cfg.weights, device, prior_cfg.name)
    model.train()
    if cfg.refine_channels > 0 and model.refiner is None:
        model.add_refiner(cfg.refine_channels)
    freeze_batch_norm(model)  # PyD-Net has none; the MobileNet priors keep their training statistics
    if cfg.train == "decoders":
        for p in model.encoder.parameters():
            p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr, fused=True)
    clip = ClipTensors(rec, store, prior, cfg, device)
    fit = flow_depth_fit(clip)  # the camera check and the warm start's far-field bound share it
    residual = pose_flow_residual(clip, fit)
    if cfg.max_flow_residual_px > 0 and not residual <= cfg.max_flow_residual_px:
        raise _cameras_refused(residual, cfg, store.pose_confidence(rec.cameras.frames))
    scale = prior.scale
    dtype = autocast_dtype(cfg.precision, device)
    history: list[dict] = []
    phase, done = "warm_start", 0
    if resumed is not None:
        model.load_state_dict(resumed["model"])
        opt.load_state_dict(resumed["optimizer"])
        phase, done, history = resumed["phase"], int(resumed["done"]), json.loads(resumed["history"])
        rng = np.random.default_rng([cfg.seed, done, len(history)])  # resumed batches differ, deterministically
    initial = history[0]["losses"] if history else _evaluate(model, clip, scale, cfg)
    if not history:
        history.append({"phase": "prior", "losses": initial})

    def set_lr(value: float) -> None:
        for group in opt.param_groups:
            group["lr"] = value

    steps = warm_start_step_count(cfg, len(clip.images))
    if phase == "warm_start" and steps > 0:
        target, trusted = triangulated_targets(clip, cfg, fit)
        del fit  # (4, N, H, W) float32, not needed past the targets
        weight = torch.where(trusted, 1.0, cfg.prior_weight)
        log_target = torch.log(target.clamp_min(1e-3))
        N = len(clip.images)
        state = resumed or {}
        guard = LossSpikeGuard(model, opt, state.get("lr_scale", 1.0), state.get("restarts", 0))
        t_phase = time.perf_counter()
        bar = tqdm(total=steps, initial=done, desc="warm start", unit="step", disable=not progress)
        while done < steps:
            set_lr(warm_start_lr(done, steps, cfg.warm_start_lr * model.warm_start_lr_scale * guard.lr_scale))
            frames = rng.choice(N, size=min(cfg.warm_start_batch, N), replace=False)
            idx = torch.from_numpy(frames).to(device)
            depth = network_depth(model, clip.images[idx], scale, dtype)
            loss = (weight[idx] * (torch.log(depth) - log_target[idx]).abs()).mean()
            _step(loss, opt, params, cfg, f"at warm-start step {done}")
            value = loss.item()
            done = guard.update(value, done + 1)
            bar.set_postfix(loss=f"{value:.4f}")
            bar.n = done
            bar.refresh()
            if done % 100 == 0 or done == steps:
                _save_checkpoint(ckpt_path, key, model, opt, "warm_start", done, history, guard.lr_scale,
                                 guard.restarts)
        bar.close()
        history.append({"phase": "warm_start", "losses": _evaluate(model, clip, scale, cfg),
                        "triangulated_fraction": float(trusted.float().mean()), "restarts": guard.restarts,
                        "lr_scale": guard.lr_scale, "seconds": round(time.perf_counter() - t_phase, 2)})
    set_lr(cfg.lr)
    if phase == "warm_start":
        phase, done = "epochs", 0
        _save_checkpoint(ckpt_path, key, model, opt, phase, done, history)

    epoch_pairs = epoch_pair_ids(clip.pairs, cfg.epoch_min_gap)
    P = len(epoch_pairs)
    steps_per_epoch = math.ceil(P / cfg.pairs_per_batch)
    bar = tqdm(total=cfg.epochs * steps_per_epoch, initial=done * steps_per_epoch, desc="fine-tune", unit="step",
               disable=not progress)
    while done < cfg.epochs:
        order = epoch_pairs[rng.permutation(P)]
        t_phase = time.perf_counter()
        sums = {"spatial": 0.0, "disparity": 0.0, "anchor": 0.0, "smoothness": 0.0, "saturated": 0.0}
        for s in range(steps_per_epoch):
            ids = [int(p) for p in order[s * cfg.pairs_per_batch:(s + 1) * cfg.pairs_per_batch]]
            batch = clip.pair_batch(ids)
            frames = sorted(set(batch["src"]))
            index = {k: n for n, k in enumerate(frames)}
            idx = torch.tensor(frames, device=device)
            depth = network_depth(model, clip.images[idx], scale, dtype)
            spatial, disparity = pair_losses(depth, index, batch, clip, cfg)
            loss = spatial + cfg.lambda_disparity * disparity
            terms = {"spatial": spatial, "disparity": disparity}
            if cfg.anchor_weight > 0:
                terms["anchor"] = anchor_loss(depth, frames, clip)
                loss = loss + cfg.anchor_weight * terms["anchor"]
            if cfg.smoothness_weight > 0:
                terms["smoothness"] = smoothness_loss(depth, clip.images[idx])
                loss = loss + cfg.smoothness_weight * terms["smoothness"]
            _step(loss, opt, params, cfg, f"in epoch {done + 1}")
            for name, value in terms.items():
                sums[name] += value.item() / steps_per_epoch
            sums["saturated"] += saturated_share(depth.detach(), scale) / steps_per_epoch
            bar.set_postfix(spatial=f"{spatial.item():.3f}", disparity=f"{disparity.item():.3f}")
            bar.update(1)
        done += 1
        epoch_total = sums["spatial"] + cfg.lambda_disparity * sums["disparity"]
        history.append({"phase": "epoch", "epoch": done, "train": sums, "train_total": epoch_total,
                        "seconds": round(time.perf_counter() - t_phase, 2)})
        if epoch_total > cfg.diverge_factor * max(initial["total"], 1e-6):
            raise _diverged(f"epoch {done} loss {epoch_total:.3g} is over {cfg.diverge_factor:g}x "
                            f"the starting {initial['total']:.3g}")
        if sums["saturated"] > cfg.max_saturated:
            raise _diverged(f"in epoch {done} {100 * sums['saturated']:.0f} % of the depth sits at the network's "
                            "bounds (the degenerate all-far solution)")
        _save_checkpoint(ckpt_path, key, model, opt, "epochs", done, history)
    bar.close()
    final = _evaluate(model, clip, scale, cfg)
    history.append({"phase": "final", "losses": final})

    cams = rec.cameras
    K, poses = torch.from_numpy(cams.intrinsics()).float(), torch.from_numpy(cams.poses()).float()
    depth, near, far = predict_at(model, clip, scale, (cams.height, cams.width), cfg.edge_steepness)
    edge_picked, fused_views = None, None
    if cfg.edge_pick_gap > 0:
        depth, edge_picked = pick_edge_depths(depth, near, far, frame_images(rec, (cams.width, cams.height)), K, poses,
                                              cfg.edge_pick_gap, cfg.edge_pick_margin)
    del near, far
    if cfg.fuse_max_gap > 0:
        depth, fused_views = fuse_views(depth, K, poses, cfg.fuse_max_gap, cfg.fuse_tolerance, cfg.fuse_rounds)
    depth = depth.numpy()
    np.save(stage.path / "depth.npy", depth)
    save_weights(model, stage.path / "weights.safetensors", {"architecture": type(model).__name__, "finetuned_on": str(rec.root)})
    ckpt_path.unlink(missing_ok=True)
    summary = {"pairs": len(clip.pairs), "epoch_pairs": P, "pairs_dropped": len(clip.dropped), "working_size": list(clip.size),
               "initial": initial, "final": final, "history": history, "seconds": round(time.perf_counter() - t0, 2),
               "flow_residual_px": round(residual, 3), "edge_picked": edge_picked, "fused_views": fused_views,
               "resumed": resumed is not None, "training_dtype": "bfloat16" if dtype == torch.bfloat16 else "float32"}
    stage.finish(key, summary)
    return FinetuneResult(depth, summary, stage.path / "weights.safetensors"), key
