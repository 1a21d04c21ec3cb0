"""Post-processing of the fine-tuned depth, pure functions of tensors: upsampling from the working
resolution with steep depth edges, picking each edge pixel's side by the frames' colours, and
fusing each frame's depth with its neighbours' where they agree."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import depth_seen_from_other_view, in_image, relative_pose, reproject, sample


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
        return upsample(depth[:, None].float(), size)[:, 0]
    v = upsample(depth[:, None].float().log(), size)
    lo, hi = (x[:, None].log() for x in depth_edge_extremes(depth, size))
    span = hi - lo
    t = ((v - lo) / span.clamp_min(1e-6)).clamp(0, 1)
    steep = lo + torch.sigmoid(steepness * (t - 0.5)) * span
    return torch.where(span > math.log(EDGE_MIN_RATIO), steep, v)[:, 0].exp()


def upsample(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, C, h, w) -> (B, C, H, W) at ``size`` (H, W), bilinear; ``x`` itself when it has that size."""
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False) if x.shape[-2:] != size else x


def depth_edge_extremes(depth: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest and farthest depth of each pixel's ``EDGE_WINDOW`` neighbourhood in the (N, h, w)
    depth, upsampled to ``size`` bilinearly in log depth: two (N, H, W) maps."""
    log_depth = depth[:, None].float().log()
    far = upsample(F.max_pool2d(log_depth, EDGE_WINDOW, 1, EDGE_WINDOW // 2), size)
    near = upsample(-F.max_pool2d(-log_depth, EDGE_WINDOW, 1, EDGE_WINDOW // 2), size)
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
        depth = total.div_(count)
    return depth, round(float(count.mean()), 3)


def fuse_views_in_chunks(depth: np.ndarray, out: np.ndarray, K: torch.Tensor, cam_from_world: torch.Tensor,
                         max_gap: int, tolerance: float, rounds: int, chunk_frames: int) -> float:
    """:func:`fuse_views` of the (N, H, W) ``depth`` (an array or memory map) written into ``out``,
    ``chunk_frames`` frames at a time, each with the ``rounds * max_gap`` frames on either side that
    its result depends on, so the result is that of one call on all frames; returns the mean views
    fused of the written frames' chunks (K: (N, 3, 3), cam_from_world: (N, 4, 4))."""
    n, margin, views = len(depth), rounds * max_gap, 0.0
    for lo in range(0, n, chunk_frames):
        hi = min(lo + chunk_frames, n)
        a, b = max(0, lo - margin), min(n, hi + margin)
        part = np.asarray(depth[a:b], np.float32)  # a writable memory map is read in place
        part = torch.from_numpy(part if part.flags.writeable else part.copy())
        fused, mean_views = fuse_views(part, K[a:b], cam_from_world[a:b],
                                       max_gap, tolerance, rounds)
        out[lo:hi] = fused[lo - a:hi - a].numpy()
        views += mean_views * (hi - lo)
    return round(views / n, 3)
