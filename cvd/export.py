"""Stage 7: write the result folder -- depth maps, coloured depth, depth video, point cloud.

Coloured depth is inverse depth with **one normalisation for the whole clip**
(percentiles over all frames), so any flicker left stays visible.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from tqdm import tqdm

from .result import Cameras, ResultFolder


@dataclass
class ExportConfig:
    """vis_percentiles: inverse-depth percentiles mapped to the ends of the colour map;
    video_fps: frame rate of depth.mp4 (None: the clip's own); point_stride: use
    every n-th pixel of every frame_stride-th frame for the point cloud;
    max_depth: drop points farther than this (SfM units; None: the clip's
    ``max_depth_percentile``-th depth percentile); voxel_size: down-sampling
    voxel (None: 1/256 of the median depth); outlier_neighbors / outlier_std:
    Open3D statistical outlier removal (0 neighbours: off)."""

    vis_percentiles: tuple[float, float] = (2.0, 98.0)
    video_fps: float | None = None
    point_stride: int = 2
    frame_stride: int = 1
    max_depth: float | None = None
    max_depth_percentile: float = 95.0
    voxel_size: float | None = None
    outlier_neighbors: int = 20
    outlier_std: float = 2.0


def colorize(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 RGB of inverse depth normalised to [lo, hi] (turbo; near is warm)."""
    inv = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-9), 0.0)
    t = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    bgr = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def inverse_depth_range(depth: np.ndarray, percentiles: tuple[float, float]) -> tuple[float, float]:
    """Clip-wide inverse-depth percentiles of (N, H, W) depth."""
    d = depth[::2, ::4, ::4]
    inv = 1.0 / d[d > 0]
    lo, hi = np.percentile(inv, percentiles)
    return float(lo), float(hi)


def fuse_point_cloud(depth: np.ndarray, images: list[np.ndarray], cameras: Cameras, cfg: ExportConfig) -> o3d.geometry.PointCloud:
    """World-frame coloured point cloud from (N, H, W) depth and (H, W, 3) uint8 frames."""
    valid = depth[depth > 0]
    cap = cfg.max_depth if cfg.max_depth is not None else float(np.percentile(valid, cfg.max_depth_percentile))
    H, W = depth.shape[1:]
    ys, xs = np.mgrid[0:H:cfg.point_stride, 0:W:cfg.point_stride]
    pts, cols = [], []
    for k in range(0, len(depth), cfg.frame_stride):
        cam = cameras.frames[k]
        d = depth[k][ys, xs]
        ok = (d > 0) & (d <= cap)
        K = cam.K
        p = np.stack([(xs[ok] - K[0, 2]) / K[0, 0] * d[ok], (ys[ok] - K[1, 2]) / K[1, 1] * d[ok], d[ok]], -1)
        world_from_cam = np.linalg.inv(cam.cam_from_world)
        pts.append(p @ world_from_cam[:3, :3].T + world_from_cam[:3, 3])
        cols.append(images[k][ys, xs][ok] / 255.0)
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.concatenate(pts).astype(np.float64))
    cloud.colors = o3d.utility.Vector3dVector(np.concatenate(cols).astype(np.float64))
    voxel = cfg.voxel_size if cfg.voxel_size is not None else float(np.median(valid)) / 256
    extent = float(np.max(cloud.get_max_bound() - cloud.get_min_bound()))
    voxel = max(voxel, extent / 2**20)  # Open3D refuses grids of more than ~2^21 cells a side
    cloud = cloud.voxel_down_sample(voxel)
    if cfg.outlier_neighbors > 0 and len(cloud.points) > cfg.outlier_neighbors:
        cloud, _ = cloud.remove_statistical_outlier(cfg.outlier_neighbors, cfg.outlier_std)
    return cloud


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """RGB uint8 frames (even sizes are padded) to an mp4 file."""
    h, w = frames[0].shape[:2]
    H, W = h + h % 2, w + w % 2
    tmp = path.with_suffix(".tmp.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    for f in frames:
        writer.write(cv2.copyMakeBorder(cv2.cvtColor(f, cv2.COLOR_RGB2BGR), 0, H - h, 0, W - w, cv2.BORDER_CONSTANT))
    writer.release()
    tmp.replace(path)


def run(result: ResultFolder, cameras: Cameras, images: list[np.ndarray], prior: np.ndarray, final: np.ndarray,
        cfg: ExportConfig, fps: float, progress: bool = True) -> dict:
    """Write depth/, depth_vis/, depth.mp4 and pointcloud.ply into ``result``; returns a summary."""
    lo, hi = inverse_depth_range(final, cfg.vis_percentiles)
    vis_dir = result.root / "depth_vis"
    vis_dir.mkdir(parents=True, exist_ok=True)
    panels = []
    for k, cam in enumerate(tqdm(cameras.frames, desc="export", unit="frame", disable=not progress)):
        result.write_depth(cam.name, final[k])
        vis = colorize(final[k], lo, hi)
        cv2.imwrite(str(vis_dir / f"{cam.name}.png"), cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))
        panels.append(np.concatenate([images[k], colorize(prior[k], lo, hi), vis], axis=1))
    write_video(result.root / "depth.mp4", panels, cfg.video_fps or fps)
    cloud = fuse_point_cloud(final, images, cameras, cfg)
    tmp = result.root / "pointcloud.tmp.ply"
    o3d.io.write_point_cloud(str(tmp), cloud)
    tmp.replace(result.root / "pointcloud.ply")
    return {"inverse_depth_range": [lo, hi], "points": len(cloud.points), "video_fps": cfg.video_fps or fps}
