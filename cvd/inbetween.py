"""Pose and depth for the frames between keyframes, so that a long clip gets depth for every frame.

Keyframes carry SfM, flow and fine-tuning (:mod:`cvd.frames` picks them). Each other frame is placed
by PnP on the dense flow from its nearest keyframe, with 3D points from that keyframe's final depth;
the pose interpolated between the keyframes around it is the starting guess, and the fallback where
PnP finds too few inliers. Its depth comes from the fine-tuned network, upsampled like the
keyframes' and averaged with the keyframes around it where they agree (:func:`cvd.finetune.postprocess.fuse_views`).
Frames are handled one keyframe interval at a time and written as they go, so memory does not grow
with the clip. See docs/pipeline.md ("Frames between keyframes").
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .cache import Stage
from .errors import check_settings
from .finetune import FinetuneConfig, FinetuneResult
from .finetune.clip import working_size
from .finetune.objective import network_depth
from .finetune.postprocess import fuse_views, sharpen_depth_edges
from .flow import FlowConfig, flow_both_ways, flow_estimator, forward_backward_mask
from .frames import Frames
from .progress import progress_bar
from .prior import PriorConfig, PriorDepth, load_prior, predict_depth
from .result import Cameras, FrameCamera, read_json, write_json_atomic
from .sfm import Reconstruction, interpolate_pose, undistorter


@dataclass
class InbetweenConfig:
    """How the frames between keyframes get their poses."""

    min_inlier_share: float = 0.5
    """The PnP pose is kept where at least this share of the flow correspondences are RANSAC inliers;
    else the frame keeps the pose interpolated between its keyframes (``registered: false``)."""
    pnp_px: float = 2.0
    """RANSAC reprojection threshold of the PnP, in pixels at depth resolution."""
    stride: int = 4
    """Correspondences on every ``stride``-th pixel of the keyframe, in both directions."""

    def validate(self) -> None:
        check_settings("inbetween", [
            ("min_inlier_share", self.min_inlier_share, 0 <= self.min_inlier_share <= 1, "in [0, 1]"),
            ("pnp_px", self.pnp_px, self.pnp_px > 0, "> 0"),
            ("stride", self.stride, self.stride >= 1, ">= 1"),
        ])


@dataclass
class Inbetween:
    """What the stage wrote: the cameras of the frames between keyframes, their final and prior depth."""

    root: Path
    cameras: list[FrameCamera]
    summary: dict

    def depth(self, name: str) -> np.ndarray:
        return np.load(self.root / "depth" / f"{name}.npy")

    def prior(self, name: str) -> np.ndarray:
        return np.load(self.root / "prior" / f"{name}.npy").astype(np.float32)

    def image_path(self, name: str) -> Path:
        return self.root / "images" / f"{name}.png"

    @classmethod
    def load(cls, root: Path) -> "Inbetween":
        cams = Cameras.from_json(read_json(root / "cameras.json", "in-between cameras")).frames
        return cls(root, cams, read_json(root / "stage.json", "stage record")["summary"])


def bracketing_keyframes(key_times: list[float], t: float) -> tuple[int, int, float]:
    """Indices (a, b) of the keyframes at or before and at or after time ``t`` in the increasing
    ``key_times`` (the same index twice beyond either end), and ``t``'s weight w in [0, 1] from a to b."""
    b = min(bisect.bisect_left(key_times, t), len(key_times) - 1)
    a = b if key_times[b] <= t else max(b - 1, 0)
    span = key_times[b] - key_times[a]
    return a, b, (t - key_times[a]) / span if span > 0 else 0.0


def pnp_pose(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, flow: np.ndarray, valid: np.ndarray,
             guess: np.ndarray, cfg: InbetweenConfig) -> tuple[np.ndarray | None, float]:
    """The cam_from_world (4, 4) of a frame that a keyframe's flow ``flow`` (H, W, 2) reaches, from the
    keyframe's ``depth`` (H, W), ``K`` (3, 3, shared) and ``cam_from_world``; ``valid`` (H, W) marks the
    flow to use, ``guess`` (4, 4) starts the solver. Returns (pose, inlier share), pose None where
    fewer than ``cfg.min_inlier_share`` of the correspondences are inliers."""
    H, W = depth.shape
    v, u = np.mgrid[0:H:cfg.stride, 0:W:cfg.stride]
    keep = valid[v, u] & (depth[v, u] > 0)
    u, v = u[keep].astype(np.float64), v[keep].astype(np.float64)
    if len(u) < 12:
        return None, 0.0
    z = depth[v.astype(int), u.astype(int)].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    world = (cam - t) @ R  # R^T (x - t), row-wise
    seen = np.stack([u, v], 1) + flow[v.astype(int), u.astype(int)].astype(np.float64)
    rvec, _ = cv2.Rodrigues(guess[:3, :3])
    tvec = guess[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(world, seen, K, None, rvec, tvec, useExtrinsicGuess=True,
                                                 iterationsCount=100, reprojectionError=cfg.pnp_px,
                                                 confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    share = 0.0 if not ok or inliers is None else len(inliers) / len(u)
    if share < cfg.min_inlier_share:
        return None, share
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = cv2.Rodrigues(rvec)[0], tvec[:, 0]
    return pose, share


def _flow_both_ways(estimate, key_grey: np.ndarray, grey: np.ndarray, cfg: FlowConfig) -> tuple[np.ndarray, np.ndarray]:
    """Flow keyframe -> frame (H, W, 2) and where it passes the forward-backward check (H, W)."""
    forward, backward = flow_both_ways(estimate, key_grey, grey, cfg)
    return forward, forward_backward_mask(forward, backward, cfg.fb_abs_px, cfg.fb_rel)


def _network_input(rgb: np.ndarray, size: tuple[int, int], device) -> torch.Tensor:
    """(1, 3, h, w) float RGB in [0, 1] at the working ``size`` (w, h)."""
    small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    return torch.from_numpy(small).permute(2, 0, 1)[None].float().div(255).to(device)


def run(frames: Frames, rec: Reconstruction, tuned: FinetuneResult, prior: PriorDepth, work: Path,
        cfg: InbetweenConfig, finetune_cfg: FinetuneConfig, prior_cfg: PriorConfig, flow_cfg: FlowConfig,
        upstream_key: str, device: torch.device, progress: bool = True) -> tuple[Inbetween, str]:
    """Run (or reuse) the stage: pose, depth and prior depth for each of ``frames.inbetween``."""
    stage = Stage(work, "inbetween", cfg, upstream_key)
    return stage.run(lambda root: place_frames(frames, rec, tuned, prior, root, cfg, finetune_cfg, prior_cfg, flow_cfg,
                                               device, progress), Inbetween.load)


def place_frames(frames: Frames, rec: Reconstruction, tuned: FinetuneResult, prior: PriorDepth, root: Path,
                 cfg: InbetweenConfig, finetune_cfg: FinetuneConfig, prior_cfg: PriorConfig, flow_cfg: FlowConfig,
                 device: torch.device, progress: bool) -> dict:
    """Write each in-between frame's undistorted image, depth, prior depth and camera into ``root``;
    returns the summary."""
    for sub in ("depth", "prior", "images"):
        (root / sub).mkdir()
    cams = rec.cameras
    W, H = cams.width, cams.height
    K = cams.frames[0].K
    undistort = undistorter(K, np.asarray(rec.summary.get("distortion", np.zeros(5))), (W, H))
    key_times = [f.timestamp for f in cams.frames]
    size = working_size((W, H), finetune_cfg.resolution)
    networks = {}  # the fine-tuned network of the window in use (one at a time: frames come in time order)
    prior_model, _ = load_prior(prior_cfg.weights, device, prior_cfg.name)
    estimate = flow_estimator(flow_cfg)
    key_grey = {}
    out, shares = [], []
    for info in progress_bar(frames.inbetween, progress, desc="in-between", unit="frame"):
        bgr = undistort(cv2.imread(str(frames.inbetween_path(info.name)), cv2.IMREAD_COLOR))
        cv2.imwrite(str(root / "images" / f"{info.name}.png"), bgr)
        a, b, w = bracketing_keyframes(key_times, info.timestamp)
        guess = interpolate_pose(cams.frames[a].cam_from_world, cams.frames[b].cam_from_world, w)
        near = a if w <= 0.5 else b
        if near not in key_grey:
            key_grey = {near: cv2.cvtColor(cv2.imread(str(rec.image_path(cams.frames[near].name))), cv2.COLOR_BGR2GRAY)}
        flow, valid = _flow_both_ways(estimate, key_grey[near], cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), flow_cfg)
        pose, share = pnp_pose(tuned.depth[near], K, cams.frames[near].cam_from_world, flow, valid, guess, cfg)
        shares.append(share)
        camera = FrameCamera(info.name, info.source_index, info.timestamp, K, guess if pose is None else pose,
                             registered=pose is not None, keyframe=False)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        weights = tuned.weights_for(near)
        if weights not in networks:
            networks = {weights: load_prior(weights, device, prior_cfg.name)[0]}
        model = networks[weights]
        with torch.no_grad():
            own = sharpen_depth_edges(network_depth(model, _network_input(rgb, size, device), prior.scale).float().cpu(),
                                      (H, W), finetune_cfg.edge_steepness)[0]
        around = sorted({a, b})
        np.save(root / "depth" / f"{info.name}.npy",
                _fused(own, camera, [cams.frames[k] for k in around], [tuned.depth[k] for k in around], finetune_cfg))
        prior_depth = prior.scale * predict_depth(prior_model, [rgb])[0]
        np.save(root / "prior" / f"{info.name}.npy", prior_depth.astype(np.float16))
        out.append(camera)
    write_json_atomic(root / "cameras.json", Cameras(W, H, cams.units, out).to_json())
    registered = sum(c.registered for c in out)
    return {"frames": len(out), "registered": registered, "interpolated": len(out) - registered,
            "median_inlier_share": round(float(np.median(shares)), 3) if shares else None}


def _fused(own: torch.Tensor, camera: FrameCamera, key_cams: list[FrameCamera], key_depth: list[np.ndarray],
           cfg: FinetuneConfig) -> np.ndarray:
    """(H, W) depth of a frame, its own ``own`` averaged with its keyframes' where they agree."""
    if cfg.fuse_max_gap <= 0:
        return own.numpy()
    keys = [torch.tensor(np.asarray(d), dtype=torch.float32) for d in key_depth]  # copies of memory-mapped depth
    depth = torch.stack(keys[:1] + [own] + keys[1:])
    order = key_cams[:1] + [camera] + key_cams[1:]
    K = torch.tensor(np.stack([c.K for c in order]), dtype=torch.float32)
    poses = torch.tensor(np.stack([c.cam_from_world for c in order]), dtype=torch.float32)
    fused, _ = fuse_views(depth, K, poses, 1, cfg.fuse_tolerance, 1)
    return fused[1].numpy()
