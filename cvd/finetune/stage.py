"""Stage 6 entry: fine-tune the prior on the clip (or reuse, or resume the last run) and write its depth."""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..cache import Stage
from ..device import autocast_dtype, release_free_memory
from ..flow import FlowStore
from ..models.base import DepthNet
from ..models.weights import load_into, save_weights
from ..prior import PriorConfig, PriorDepth
from ..result import read_json, write_json_atomic
from ..sfm import Reconstruction
from .clip import ClipTensors, frame_images
from .config import FinetuneConfig
from .objective import predict_all
from .postprocess import depth_edge_extremes, fuse_views_in_chunks, pick_edge_depths, sharpen_depth_edges
from .targets import check_cameras, flow_depth_fit
from .trainer import (Checkpoint, TrainingSetup, TrainingState, adam, epoch_pair_ids, trainable_prior, train,
                      warm_start_targets)
from .windows import blend_weights, frame_windows, window_owners

log = logging.getLogger(__name__)

UPSAMPLE_CHUNK = 16  # frames upsampled at a time by predict_at


@dataclass
class FinetuneResult:
    """(N, H, W) fine-tuned depth at depth resolution, in SfM units, the stage summary, and the
    network of each window of keyframes (:mod:`cvd.finetune.windows`)."""

    depth: np.ndarray
    summary: dict
    windows: list[range]  # the keyframes each network was fine-tuned on
    weights: list[Path]  # the fine-tuned network of each window

    @functools.cached_property
    def _owners(self) -> np.ndarray:
        return window_owners(self.windows, len(self.depth))

    def weights_for(self, keyframe: int) -> Path:
        """The network of the window that owns ``keyframe`` (:func:`window_owners`)."""
        return self.weights[int(self._owners[keyframe])]

    @classmethod
    def load(cls, root: Path) -> "FinetuneResult":
        summary = read_json(root / "stage.json", "stage record")["summary"]
        windows = [range(*w["frames"]) for w in summary["windows"]]
        return cls(np.load(root / "depth.npy", mmap_mode="r"), summary, windows,
                   [_window_path(root, k, ".safetensors") for k in range(len(windows))])


def _window_path(root: Path, k: int, suffix: str) -> Path:
    return root / "windows" / f"{k}{suffix}"


def run(rec: Reconstruction, store: FlowStore, prior: PriorDepth, prior_cfg: PriorConfig, work: Path,
        cfg: FinetuneConfig, upstream_keys: tuple[str, str], device: torch.device,
        progress: bool = True) -> tuple[FinetuneResult, str]:
    """Run (or reuse, or resume) the fine-tuning stage; ``upstream_keys``: the flow and prior stages' keys.

    The keyframes are fine-tuned in windows of ``cfg.window_frames`` (one for most clips), each from
    the previous one's weights; a rerun continues in the window it stopped in."""
    stage = Stage(work, "finetune", cfg, upstream_keys)
    if stage.done:
        return FinetuneResult.load(stage.path), stage.key
    count = len(rec.cameras.frames)
    windows = frame_windows(count, cfg.window_frames, cfg.window_overlap)
    finished = _finished_windows(stage, len(windows))
    checkpoint = Checkpoint(stage.path / "checkpoint.pt", f"{stage.key}/{len(finished)}")
    if not finished and checkpoint.read(device) is None:
        stage.begin()
    t0 = time.perf_counter()
    model, params, _ = trainable_prior(prior_cfg, cfg, device)
    for k in range(len(finished), len(windows)):
        frames = windows[k]
        if len(windows) > 1:
            log.info("fine-tuning window %d of %d: keyframes %d-%d", k + 1, len(windows), frames.start, frames.stop - 1)
        if k > 0:
            load_into(model, _window_path(stage.path, k - 1, ".safetensors"))
        checkpoint = Checkpoint(stage.path / "checkpoint.pt", f"{stage.key}/{k}")
        depth, summary = fine_tune_window(model, params, rec.window(frames), store.window(frames),
                                          prior.window(frames), cfg, checkpoint, device, progress)
        _window_path(stage.path, k, ".npy").parent.mkdir(exist_ok=True)
        np.save(_window_path(stage.path, k, ".npy"), depth)
        save_weights(model, _window_path(stage.path, k, ".safetensors"),
                     {"architecture": type(model).__name__, "finetuned_on": str(rec.root),
                      "keyframes": [frames.start, frames.stop]})
        summary["frames"] = [frames.start, frames.stop]
        write_json_atomic(_window_path(stage.path, k, ".json"), {"key": stage.key, "summary": summary})
        finished.append(summary)
        checkpoint.path.unlink(missing_ok=True)
        del depth
        release_free_memory()
    fused_views = _write_depth(stage.path, windows, rec, cfg)
    last = finished[-1]
    summary = {key: last[key] for key in ("working_size", "initial", "final", "history", "flow_residual_px",
                                          "training_dtype")}
    picked = [w["edge_picked"] for w in finished]
    summary["edge_picked"] = None if None in picked else round(float(np.mean(picked)), 4)
    summary["fused_views"] = fused_views
    summary.update({"pairs": sum(w["pairs"] for w in finished), "epoch_pairs": sum(w["epoch_pairs"] for w in finished),
                    "pairs_dropped": sum(w["pairs_dropped"] for w in finished),
                    "pairs_across_windows": sum(not any(i in w and j in w for w in windows) for i, j in store.pairs),
                    "seconds": round(time.perf_counter() - t0, 2), "resumed": any(w["resumed"] for w in finished),
                    "windows": [{key: w[key] for key in ("frames", "pairs", "final", "seconds", "flow_residual_px")}
                                for w in finished]})
    stage.finish(summary)
    return FinetuneResult.load(stage.path), stage.key


def _finished_windows(stage: Stage, count: int) -> list[dict]:
    """The summaries of the windows from the first on that a run with this key finished."""
    done = []
    for k in range(count):
        path = _window_path(stage.path, k, ".json")
        record = read_json(path, "window record") if path.is_file() else None
        if record is None or record.get("key") != stage.key:
            break
        done.append(record["summary"])
    return done


def _write_depth(root: Path, windows: list[range], rec: Reconstruction, cfg: FinetuneConfig) -> float | None:
    """Write ``depth.npy``: the windows' depth faded over their shared keyframes (:func:`blend_weights`),
    then fused across views over the whole clip (so window borders fuse like any other frames); the
    mean views fused (None where off). Memory: one window's frames at a time."""
    count = len(rec.cameras.frames)
    blended = _blend_windows(root, windows, count)
    out = np.lib.format.open_memmap(root / "depth.npy.tmp", mode="w+", dtype=np.float32, shape=blended.shape)
    fused_views = None
    if cfg.fuse_max_gap > 0:
        fused_views = fuse_views_in_chunks(blended, out, torch.from_numpy(rec.cameras.intrinsics()).float(),
                                           torch.from_numpy(rec.cameras.poses()).float(), cfg.fuse_max_gap,
                                           cfg.fuse_tolerance, cfg.fuse_rounds, cfg.window_frames)
    else:
        out[:] = blended
    out.flush()
    del out, blended
    (root / "depth.npy.tmp").replace(root / "depth.npy")
    for path in [_window_path(root, k, ".npy") for k in range(len(windows))] + [root / "blended.npy"]:
        path.unlink()
    return fused_views


def _blend_windows(root: Path, windows: list[range], count: int) -> np.ndarray:
    """(count, H, W) memory-mapped ``blended.npy``: the windows' depth faded over their shared keyframes."""
    first = np.load(_window_path(root, 0, ".npy"), mmap_mode="r")
    out = np.lib.format.open_memmap(root / "blended.npy", mode="w+", dtype=np.float32, shape=(count, *first.shape[1:]))
    out[:] = 0
    weights = blend_weights(windows, count)
    for k, frames in enumerate(windows):
        part = np.load(_window_path(root, k, ".npy"), mmap_mode="r")
        for local, frame in enumerate(frames):
            out[frame] += weights[k, frame] * part[local]
    out.flush()
    return out


def fine_tune_window(model: DepthNet, params: list, rec: Reconstruction, store: FlowStore, prior: PriorDepth,
                     cfg: FinetuneConfig, checkpoint: Checkpoint, device: torch.device,
                     progress: bool) -> tuple[np.ndarray, dict]:
    """Fine-tune ``model`` on one window's keyframes (or resume from ``checkpoint``); returns their
    (n, H, W) final depth and the window's summary."""
    t0 = time.perf_counter()
    opt = adam(params, cfg)
    saved = checkpoint.read(device)
    clip = ClipTensors(rec, store, prior, cfg, device)
    fit = flow_depth_fit(clip)  # the camera check and the warm start's far-field bound share it
    residual = check_cameras(clip, fit, cfg, lambda: store.pose_confidence(rec.cameras.frames))
    state = TrainingState.start(cfg.seed) if saved is None else TrainingState.resume(saved, cfg.seed, model, opt)
    targets = warm_start_targets(clip, cfg, fit, state)
    del fit  # (4, N, H, W) float32, not needed past the targets
    setup = TrainingSetup(model, params, opt, clip, prior.scale, autocast_dtype(cfg.precision, device), cfg)
    train(setup, state, targets, checkpoint, progress)
    del targets  # (N, H, W) maps, not needed for the final depth
    release_free_memory()
    depth, edge_picked = final_depth(model, clip, rec, prior.scale, cfg)
    summary = {"pairs": len(clip.pairs), "epoch_pairs": len(epoch_pair_ids(clip.pairs, cfg.epoch_min_gap)),
               "pairs_dropped": len(clip.dropped), "working_size": list(clip.size),
               "initial": state.history[0]["losses"], "final": state.history[-1]["losses"], "history": state.history,
               "seconds": round(time.perf_counter() - t0, 2), "flow_residual_px": round(residual, 3),
               "edge_picked": edge_picked, "resumed": state.resumed,
               "training_dtype": "bfloat16" if setup.dtype == torch.bfloat16 else "float32"}
    return depth, summary


def predict_at(model: DepthNet, clip: ClipTensors, scale: float, size: tuple[int, int],
               edge_steepness: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, H, W) float32 CPU depth of every frame at ``size`` (H, W), upsampled from the working
    resolution (:func:`sharpen_depth_edges`), before any view fusion, with the extremes of its
    edges (:func:`depth_edge_extremes`) that :func:`pick_edge_depths` chooses from. Upsampled
    ``UPSAMPLE_CHUNK`` frames at a time, which bounds the temporary memory."""
    work = predict_all(model, clip, scale).float().cpu()
    parts = [(sharpen_depth_edges(w, size, edge_steepness), *depth_edge_extremes(w, size))
             for w in work.split(UPSAMPLE_CHUNK)]
    return tuple(torch.cat(maps) for maps in zip(*parts))


def final_depth(model: DepthNet, clip: ClipTensors, rec: Reconstruction, scale: float,
                cfg: FinetuneConfig) -> tuple[np.ndarray, float | None]:
    """The (N, H, W) depth of a window's keyframes, at depth resolution: upsampled with steep edges,
    edge pixels picked by the frames' colours (before the fusion across views of :func:`_write_depth`);
    with the share of pixels picked (None where off)."""
    cams = rec.cameras
    K, poses = torch.from_numpy(cams.intrinsics()).float(), torch.from_numpy(cams.poses()).float()
    depth, near, far = predict_at(model, clip, scale, (cams.height, cams.width), cfg.edge_steepness)
    edge_picked = None
    if cfg.edge_pick_gap > 0:
        depth, edge_picked = pick_edge_depths(depth, near, far, frame_images(rec, (cams.width, cams.height)), K, poses,
                                              cfg.edge_pick_gap, cfg.edge_pick_margin)
    return depth.numpy(), edge_picked
