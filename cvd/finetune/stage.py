"""Stage 6 entry: fine-tune the prior on the clip (or reuse, or resume the last run) and write its depth."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..cache import Stage
from ..device import autocast_dtype
from ..flow import FlowStore
from ..models.base import DepthNet
from ..models.weights import save_weights
from ..prior import PriorConfig, PriorDepth
from ..result import read_json
from ..sfm import Reconstruction
from .clip import ClipTensors, frame_images
from .config import FinetuneConfig
from .objective import predict_all
from .postprocess import depth_edge_extremes, fuse_views, pick_edge_depths, sharpen_depth_edges
from .targets import check_cameras, flow_depth_fit
from .trainer import (Checkpoint, TrainingSetup, TrainingState, epoch_pair_ids, trainable_prior, train,
                      warm_start_targets)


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


def run(rec: Reconstruction, store: FlowStore, prior: PriorDepth, prior_cfg: PriorConfig, work: Path,
        cfg: FinetuneConfig, upstream_keys: tuple[str, str], device: torch.device,
        progress: bool = True) -> tuple[FinetuneResult, str]:
    """Run (or reuse, or resume) the fine-tuning stage; ``upstream_keys``: the flow and prior stages' keys."""
    stage = Stage(work, "finetune", cfg, upstream_keys)
    if stage.done:
        return FinetuneResult.load(stage.path), stage.key
    checkpoint = Checkpoint(stage.path / "checkpoint.pt", stage.key)
    saved = checkpoint.read(device)
    if saved is None:
        stage.begin()
    t0 = time.perf_counter()
    model, params, opt = trainable_prior(prior_cfg, cfg, device)
    clip = ClipTensors(rec, store, prior, cfg, device)
    fit = flow_depth_fit(clip)  # the camera check and the warm start's far-field bound share it
    residual = check_cameras(clip, fit, cfg, lambda: store.pose_confidence(rec.cameras.frames))
    state = TrainingState.start(cfg.seed) if saved is None else TrainingState.resume(saved, cfg.seed, model, opt)
    targets = warm_start_targets(clip, cfg, fit, state)
    del fit  # (4, N, H, W) float32, not needed past the targets
    setup = TrainingSetup(model, params, opt, clip, prior.scale, autocast_dtype(cfg.precision, device), cfg)
    train(setup, state, targets, checkpoint, progress)
    depth, edge_picked, fused_views = final_depth(model, clip, rec, prior.scale, cfg)
    np.save(stage.path / "depth.npy", depth)
    save_weights(model, stage.path / "weights.safetensors", {"architecture": type(model).__name__, "finetuned_on": str(rec.root)})
    checkpoint.path.unlink(missing_ok=True)
    summary = {"pairs": len(clip.pairs), "epoch_pairs": len(epoch_pair_ids(clip.pairs, cfg.epoch_min_gap)),
               "pairs_dropped": len(clip.dropped), "working_size": list(clip.size),
               "initial": state.history[0]["losses"], "final": state.history[-1]["losses"], "history": state.history,
               "seconds": round(time.perf_counter() - t0, 2), "flow_residual_px": round(residual, 3),
               "edge_picked": edge_picked, "fused_views": fused_views, "resumed": state.resumed,
               "training_dtype": "bfloat16" if setup.dtype == torch.bfloat16 else "float32"}
    stage.finish(summary)
    return FinetuneResult(depth, summary, stage.path / "weights.safetensors"), stage.key


def predict_at(model: DepthNet, clip: ClipTensors, scale: float, size: tuple[int, int],
               edge_steepness: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, H, W) float32 CPU depth of every frame at ``size`` (H, W), upsampled from the working
    resolution (:func:`sharpen_depth_edges`), before any view fusion, with the extremes of its
    edges (:func:`depth_edge_extremes`) that :func:`pick_edge_depths` chooses from."""
    work = predict_all(model, clip, scale).float().cpu()
    return (sharpen_depth_edges(work, size, edge_steepness), *depth_edge_extremes(work, size))


def final_depth(model: DepthNet, clip: ClipTensors, rec: Reconstruction, scale: float,
                cfg: FinetuneConfig) -> tuple[np.ndarray, float | None, float | None]:
    """The (N, H, W) depth the stage writes, at depth resolution: upsampled with steep edges, edge
    pixels picked by the frames' colours, fused across views; with the share of pixels picked and
    the mean views fused (None where off)."""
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
    return depth.numpy(), edge_picked, fused_views
