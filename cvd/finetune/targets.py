"""The warm start's depth targets: each pixel triangulated from its flow in its pairs with the SfM
poses where enough pairs agree, elsewhere the trusted depth spread along the image or the prior
fitted to it, kept no nearer than the far-field bound that the flow of all pairs sets."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..errors import EXIT_RECONSTRUCTION, CvdError
from ..geometry import (inverse_depth_normal_terms, pixel_grid, relative_pose, sample, transform_points,
                        triangulate_flow, unproject_pixels)
from .clip import ClipTensors
from .config import FAR_MIN_RATIO, FinetuneConfig

def _combine(estimates: list[torch.Tensor], cfg: FinetuneConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel median of a frame's (H, W) depth estimates (NaN = none) and the trusted mask:
    at least ``min_views`` estimates within ``max_spread`` of the median."""
    stack = torch.stack(estimates)
    med = stack.nanmedian(0).values
    agree = ((stack - med).abs() <= cfg.max_spread * med).sum(0)
    return med, (agree >= min(cfg.min_views, len(estimates))) & torch.isfinite(med)


@torch.no_grad()
def triangulated_targets(clip: ClipTensors, cfg: FinetuneConfig,
                         fit: FlowDepthFit | None = None) -> tuple[torch.Tensor, torch.Tensor]:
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
    H, W = clip.prior.shape[-2:]
    nan = torch.full((H, W), float("nan"), device=clip.images.device)
    direct, links = _pair_estimates(clip, cfg, nan)
    moved = _moved_estimates(clip, [_combine(e or [nan], cfg) for e in direct], links, nan)
    if fit is None and (cfg.far_sigma_px > 0 or cfg.fit_max_std > 0):
        fit = flow_depth_fit(clip)  # the far-field bound and the confident fit share it
    far = far_field_bound(clip, cfg, fit)
    fitted = _confident_fit_depth(clip, cfg, fit, nan) if cfg.fit_max_std > 0 else None
    target = clip.prior.clone()
    trusted = torch.zeros_like(target, dtype=torch.bool)
    for k in range(len(clip.images)):
        med, ok = _combine(direct[k] + moved[k] or [nan], cfg)
        fill = _untrusted_fill(clip, cfg, k, med, ok, far)
        if fitted is not None:
            sure = ~ok & torch.isfinite(fitted[k])
            med, ok = torch.where(sure, fitted[k], med), ok | sure
        target[k] = torch.where(ok, med, fill)
        trusted[k] = ok
    return target, trusted


def _pair_estimates(clip: ClipTensors, cfg: FinetuneConfig,
                    nan: torch.Tensor) -> tuple[list[list[torch.Tensor]], list[tuple[int, int, int]]]:
    """Per frame, the (H, W) depth triangulated in each of its pairs up to ``triangulation_max_gap``
    (NaN where the flow is invalid or the parallax under ``min_parallax_deg``), and the flow rows
    used as (a, b, row): the row holds the flow from frame a to frame b."""
    direct: list[list[torch.Tensor]] = [[] for _ in range(len(clip.images))]
    links = []
    for p, (i, j) in enumerate(clip.pairs):
        if j - i > cfg.triangulation_max_gap:
            continue
        for d, (a, b) in enumerate(((i, j), (j, i))):
            T = (clip.poses[b] @ torch.linalg.inv(clip.poses[a]))[None]
            depth, parallax = triangulate_flow(clip.flows[2 * p + d][None].float(), clip.K[a][None], clip.K[b][None], T)
            ok = clip.masks[2 * p + d] & (parallax[0] >= cfg.min_parallax_deg) & (depth[0] > 0)
            direct[a].append(torch.where(ok, depth[0], nan))
            links.append((a, b, 2 * p + d))
    return direct, links


def _moved_estimates(clip: ClipTensors, first: list[tuple[torch.Tensor, torch.Tensor]],
                     links: list[tuple[int, int, int]], nan: torch.Tensor) -> list[list[torch.Tensor]]:
    """Per frame a, the trusted depth of each frame b it is linked to (``first``: per frame the
    median and trusted mask of :func:`_combine`), moved along the flow into a: (H, W) each, NaN
    where b has none or the flow is invalid."""
    moved: list[list[torch.Tensor]] = [[] for _ in range(len(clip.images))]
    H, W = nan.shape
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
    return moved


def _confident_fit_depth(clip: ClipTensors, cfg: FinetuneConfig, fit: FlowDepthFit | None,
                         nan: torch.Tensor) -> torch.Tensor:
    """(N, H, W) least-squares depth over all pairs where its standard deviation is below
    ``fit_max_std`` of it (:func:`far_field_inverse_depth`), NaN elsewhere."""
    inverse_depth, std, n = far_field_inverse_depth(clip, cfg, fit)
    sure = (n >= FAR_MIN_PAIRS) & (inverse_depth > 0) & (std < cfg.fit_max_std * inverse_depth)
    return torch.where(sure, 1.0 / inverse_depth.clamp_min(1e-12), nan)


def _untrusted_fill(clip: ClipTensors, cfg: FinetuneConfig, k: int, med: torch.Tensor, ok: torch.Tensor,
                    far: torch.Tensor | None) -> torch.Tensor:
    """(H, W) target of frame k's untrusted pixels, from its median depth ``med`` trusted on ``ok``:
    the prior fitted to it, spread along the image where the guided fill is on, no nearer than the
    far-field bound ``far`` (N, H, W; None: off) and, with it, than the prior scaled to ``med``."""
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
    return fill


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


@dataclass(frozen=True)
class FlowDepthFit:
    """The joint least-squares inverse depth of each pixel over the flow of all its pairs
    (:func:`flow_depth_fit`); each field is (N, H, W) at working resolution."""

    inverse_depth: torch.Tensor  # the fit, in inverse SfM units
    residual: torch.Tensor  # the flow's RMS residual to the fit per pair direction, in working pixels
    weight: torch.Tensor  # the fit's normal-equation weight: its standard deviation is noise / sqrt(weight)
    directions: torch.Tensor  # float count of the pair directions behind the fit


@torch.no_grad()
def flow_depth_fit(clip: ClipTensors) -> FlowDepthFit:
    """Each pixel's joint least-squares inverse depth over the flow of all its pairs
    (:func:`cvd.geometry.inverse_depth_normal_terms`), with its residual, weight and support."""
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
    return FlowDepthFit(ab / bb, residual, bb, n)


@torch.no_grad()
def far_field_inverse_depth(clip: ClipTensors, cfg: FinetuneConfig,
                            fit: FlowDepthFit | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, H, W) least-squares inverse depth of each pixel (:func:`flow_depth_fit`, or ``fit``
    when given), its standard deviation and the number of pair directions behind it. The flow
    noise behind the standard deviation is the pixel's own residual, at least ``far_sigma_px``."""
    fit = fit or flow_depth_fit(clip)
    sigma = torch.maximum(fit.residual, torch.tensor(cfg.far_sigma_px * clip.flow_scale))
    return fit.inverse_depth, sigma / fit.weight.sqrt(), fit.directions


def check_cameras(clip: ClipTensors, fit: FlowDepthFit, cfg: FinetuneConfig,
                  confidence: Callable[[], dict[str, float | None]]) -> float:
    """The flow's residual to the SfM geometry (:func:`pose_flow_residual`), refused (exit 3) over
    ``max_flow_residual_px``; ``confidence``: gives each frame's share of flow on its epipolar lines."""
    residual = pose_flow_residual(clip, fit)
    if cfg.max_flow_residual_px > 0 and not residual <= cfg.max_flow_residual_px:
        raise _cameras_refused(residual, cfg, confidence())
    return residual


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


def pose_flow_residual(clip: ClipTensors, fit: FlowDepthFit | None = None) -> float:
    """Median over the pixels seen in at least ``FAR_MIN_PAIRS`` pair directions of the flow's
    RMS residual to the best depth along the SfM geometry (:func:`flow_depth_fit`, or ``fit`` when
    given), in pixels of the stored flow: near the flow's own noise when the poses and intrinsics
    are right."""
    fit = fit or flow_depth_fit(clip)
    seen = fit.directions >= FAR_MIN_PAIRS
    return float(fit.residual[seen].median()) / clip.flow_scale if seen.any() else float("nan")


@torch.no_grad()
def far_field_bound(clip: ClipTensors, cfg: FinetuneConfig, fit: FlowDepthFit | None = None) -> torch.Tensor | None:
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
