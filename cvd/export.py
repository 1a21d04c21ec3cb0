"""Stage 7: write the result folder -- depth maps, coloured depth, depth video, point cloud.

Coloured depth is inverse depth with **one normalisation for the whole clip**
(percentiles over all frames), so any flicker left stays visible.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import torch

from .errors import CvdError, check_settings
from .geometry import transform_points, unproject
from .inbetween import Inbetween
from .progress import progress_bar
from .result import Cameras, ResultFolder, read_image


@dataclass
class ExportConfig:
    """The depth video's colours and the point cloud's sampling and filtering."""

    vis_percentiles: tuple[float, float] = (2.0, 98.0)
    """Inverse-depth percentiles mapped to the ends of the colour map (one normalisation for the clip)."""
    video_fps: float | None = None
    """Frame rate of depth.mp4 (None: the clip's own)."""
    point_stride: int = 2
    """Every n-th pixel in x and y goes into the point cloud."""
    frame_stride: int = 1
    """Every n-th frame goes into the point cloud."""
    max_depth: float | None = None
    """Drop points farther than this, in SfM units (None: the clip's ``max_depth_percentile``-th depth
    percentile)."""
    max_depth_percentile: float = 95.0
    """Depth percentile that ``max_depth`` None stands for."""
    voxel_size: float | None = None
    """Down-sampling voxel, in SfM units (None: 1/256 of the median depth)."""
    outlier_neighbors: int = 20
    """Neighbours of Open3D's statistical outlier removal (0: off)."""
    outlier_std: float = 2.0
    """Standard deviations beyond which the outlier removal drops a point."""

    def validate(self) -> None:
        """Raise CvdError for settings no clip can satisfy (before any stage runs)."""
        lo, hi = self.vis_percentiles if len(self.vis_percentiles) == 2 else (0, -1)
        positive_or_none = lambda v: v is None or v > 0
        check_settings("export", [
            ("vis_percentiles", self.vis_percentiles, 0 <= lo < hi <= 100, "two percentiles 0 <= low < high <= 100"),
            ("video_fps", self.video_fps, positive_or_none(self.video_fps), "none or > 0"),
            ("point_stride", self.point_stride, self.point_stride >= 1, ">= 1"),
            ("frame_stride", self.frame_stride, self.frame_stride >= 1, ">= 1"),
            ("max_depth", self.max_depth, positive_or_none(self.max_depth), "none or > 0"),
            ("max_depth_percentile", self.max_depth_percentile, 0 < self.max_depth_percentile <= 100, "in (0, 100]"),
            ("voxel_size", self.voxel_size, positive_or_none(self.voxel_size), "none or > 0"),
            ("outlier_neighbors", self.outlier_neighbors, self.outlier_neighbors >= 0, ">= 0 (0: off)"),
            ("outlier_std", self.outlier_std, self.outlier_std > 0, "> 0"),
        ])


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


@dataclass(frozen=True)
class DepthLevels:
    """Clip-wide depth levels the geometry exports scale with (:func:`depth_levels`)."""

    median: float
    cap: float  # the farthest depth kept in point clouds and meshes


def depth_levels(depth: np.ndarray, cfg: ExportConfig) -> DepthLevels:
    """The median and the cap (``max_depth``, else the ``max_depth_percentile``-th percentile) of the
    valid depths of every 2nd pixel in each direction of (N, H, W) ``depth`` (an array or memory map):
    enough for its percentiles, at a quarter of the memory."""
    sample = np.asarray(depth[:, ::2, ::2])
    valid = sample[sample > 0]
    median, cap = np.percentile(valid, [50, cfg.max_depth_percentile]) if len(valid) else (np.nan, np.nan)
    return DepthLevels(float(median), cfg.max_depth if cfg.max_depth is not None else float(cap))


def frame_points(depth: np.ndarray, image: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, cap: float,
                 stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World points (P, 3) and colours (P, 3) in [0, 1] of every ``stride``-th pixel of one (H, W) depth map
    whose depth lies in (0, cap]."""
    d = torch.from_numpy(np.ascontiguousarray(depth[::stride, ::stride], np.float32))[None]
    S = np.diag([1.0 / stride, 1.0 / stride, 1.0])  # pixel (x, y) of the strided grid is (stride x, stride y)
    cam_points = unproject(d, torch.from_numpy((S @ K).astype(np.float32))[None])
    world = transform_points(torch.linalg.inv(torch.from_numpy(cam_from_world.astype(np.float32)))[None], cam_points)
    ok = ((d > 0) & (d <= cap))[0].numpy()
    return world[0].numpy()[ok].astype(np.float64), image[::stride, ::stride][ok] / 255.0


POINT_CLOUD_CHUNK = 16  # frames unprojected and down-sampled together, which bounds the memory


def point_cloud(depth: np.ndarray, images: list[np.ndarray], cameras: Cameras, cfg: ExportConfig,
                frames: range | None = None, normals: bool = False,
                levels: DepthLevels | None = None) -> o3d.geometry.PointCloud:
    """Coloured world-frame point cloud fused over ``frames`` (every ``frame_stride``-th by default) of
    (N, H, W) depth and (H, W, 3) uint8 frames: voxel down-sampling (``POINT_CLOUD_CHUNK`` frames at a
    time, each joined to the cloud so far and down-sampled again), then statistical outlier removal.
    ``levels``: the clip's :func:`depth_levels`, computed here when not given."""
    levels = levels or depth_levels(depth, cfg)
    cap = levels.cap
    frames = frames if frames is not None else range(0, len(depth), cfg.frame_stride)
    voxel = cfg.voxel_size if cfg.voxel_size is not None else levels.median / 256
    cloud = o3d.geometry.PointCloud()
    for start in range(0, len(frames), POINT_CLOUD_CHUNK):
        parts = [frame_points(depth[k], images[k], cameras.frames[k].K, cameras.frames[k].cam_from_world, cap,
                              cfg.point_stride) for k in frames[start:start + POINT_CLOUD_CHUNK]]
        part = o3d.geometry.PointCloud()
        part.points = o3d.utility.Vector3dVector(np.concatenate([p for p, _ in parts]))
        part.colors = o3d.utility.Vector3dVector(np.concatenate([c for _, c in parts]))
        cloud = _voxel_down_sample(cloud + _voxel_down_sample(part, voxel), voxel)  # bounded by the scene's voxels
    if len(cloud.points) == 0:
        return cloud
    if cfg.outlier_neighbors > 0 and len(cloud.points) > cfg.outlier_neighbors:
        cloud, _ = cloud.remove_statistical_outlier(cfg.outlier_neighbors, cfg.outlier_std)
    if normals:
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=8 * voxel, max_nn=30))
        cloud.orient_normals_towards_camera_location(cameras.frames[frames[len(frames) // 2]].centre())
    return cloud


def _voxel_down_sample(cloud: o3d.geometry.PointCloud, voxel: float) -> o3d.geometry.PointCloud:
    if len(cloud.points) == 0:
        return cloud
    extent = float(np.max(cloud.get_max_bound() - cloud.get_min_bound()))
    return cloud.voxel_down_sample(max(voxel, extent / 2**20))  # Open3D refuses grids of more than ~2^21 cells a side


def tsdf_mesh(depth: np.ndarray, images: list[np.ndarray], cameras: Cameras, cfg: ExportConfig,
              frames: range | None = None, voxel: float | None = None,
              levels: DepthLevels | None = None) -> o3d.geometry.TriangleMesh:
    """Triangle mesh by TSDF fusion of the depth maps and marching cubes, with vertex colours.

    Open3D's sparse voxel-block grid; voxel: None = median depth / 128; truncation 4 voxels;
    depth beyond the cap is ignored; a vertex needs weight from 3 frames (fewer if fewer are fused);
    ``levels``: the clip's :func:`depth_levels`, computed here when not given.
    (Open3D 0.20's legacy ``ScalableTSDFVolume`` returned empty meshes here, even for a flat wall.)
    """
    levels = levels or depth_levels(depth, cfg)
    cap = levels.cap
    voxel = voxel or levels.median / 128
    frames = frames if frames is not None else range(0, len(depth), cfg.frame_stride)
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3d.core.float32,) * 3, attr_channels=(1, 1, 3),
        voxel_size=voxel, block_resolution=8, block_count=50_000)
    for k in frames:
        K = o3d.core.Tensor(cameras.frames[k].K.astype(np.float64))
        pose = o3d.core.Tensor(cameras.frames[k].cam_from_world.astype(np.float64))
        d = o3d.t.geometry.Image(np.ascontiguousarray(depth[k], np.float32))
        colour = o3d.t.geometry.Image(np.ascontiguousarray(images[k], np.float32) / 255.0)
        blocks = grid.compute_unique_block_coordinates(d, K, pose, 1.0, cap, 4.0)
        grid.integrate(blocks, d, colour, K, K, pose, 1.0, cap, 4.0)
    mesh = grid.extract_triangle_mesh(weight_threshold=float(min(3, len(frames)))).to_legacy()
    mesh.compute_vertex_normals()
    return mesh


def write_geometry(path: Path, geometry) -> None:
    """Write a point cloud (.ply, .pcd, .xyz) or mesh (.ply, .obj) atomically."""
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(geometry, o3d.geometry.TriangleMesh):
        ok = o3d.io.write_triangle_mesh(str(tmp), geometry)
    else:
        ok = o3d.io.write_point_cloud(str(tmp), geometry)
    if not ok:
        tmp.unlink(missing_ok=True)
        raise CvdError(f"Open3D could not write {path}", hint="check the folder is writable and the suffix is .ply, .pcd, .xyz or .obj")
    if path.suffix == ".obj":  # Open3D names the material file after the temporary name
        for side in tmp.parent.glob(f".{path.stem}.tmp.mtl"):
            side.unlink()
    tmp.replace(path)


def render_preview(geometry, cameras: Cameras, median_depth: float, path: Path, size: tuple[int, int] = (960, 540)) -> None:
    """A PNG of a point cloud or mesh from Open3D's offscreen renderer (CPU, no display): seen from
    behind, above and to the right of the clip's middle camera, along its optical axis."""
    import open3d.visualization.rendering as rendering

    cam = cameras.frames[len(cameras.frames) // 2]
    R = cam.cam_from_world[:3, :3]
    centre = cam.centre()
    forward, down, right = R.T @ np.array([0, 0, 1.0]), R.T @ np.array([0, 1.0, 0]), R.T @ np.array([1.0, 0, 0])
    eye = centre - median_depth * (0.6 * forward + 0.3 * down - 0.5 * right)
    renderer = rendering.OffscreenRenderer(*size)
    material = rendering.MaterialRecord()
    is_mesh = isinstance(geometry, o3d.geometry.TriangleMesh)
    material.shader = "defaultLit" if is_mesh else "defaultUnlit"
    material.point_size = 2.0
    renderer.scene.set_background([1, 1, 1, 1])
    renderer.scene.add_geometry("geometry", geometry, material)
    fov = float(np.degrees(2 * np.arctan(cameras.height / (2 * cam.K[1, 1]))))
    renderer.setup_camera(fov * 1.2, (centre + median_depth * forward).astype(np.float32), eye.astype(np.float32),
                          (-down).astype(np.float32))
    path.parent.mkdir(parents=True, exist_ok=True)
    o3d.io.write_image(str(path), renderer.render_to_image())


VIDEO_CODECS = ("libx264", "mpeg4")  # tried in order with PyAV; OpenCV's mp4v is the last resort


def write_video(path: Path, frames, fps: float) -> str:
    """RGB uint8 frames (an iterable, read once) to an mp4 file (odd sizes padded to even); returns the codec used.

    H.264 (yuv420p, what browsers and phones play) through PyAV's libx264; where that encoder is
    missing, MPEG-4 part 2 through PyAV, and without PyAV OpenCV's mp4v. Written to a temporary
    name and renamed, so an interrupted run leaves no half file."""
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise CvdError(f"no frames to write to {path}", hint="the clip has no frames")
    h, w = first.shape[:2]
    H, W = h + h % 2, w + w % 2
    padded = (cv2.copyMakeBorder(np.ascontiguousarray(f[..., :3], np.uint8), 0, H - h, 0, W - w, cv2.BORDER_CONSTANT)
              for f in itertools.chain([first], frames))
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        codec = _write_video_av(tmp, padded, fps, (W, H), path)
        if codec is None:
            codec = _write_video_cv(tmp, padded, fps, (W, H), path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)
    return codec


def _write_video_av(path: Path, frames, fps: float, size: tuple[int, int], final: Path) -> str | None:
    """H.264 or MPEG-4 through PyAV; None where PyAV or both encoders are missing."""
    try:
        import av
    except ImportError:  # pragma: no cover - a declared dependency
        return None
    from fractions import Fraction

    codec = next((c for c in VIDEO_CODECS if c in av.codecs_available), None)
    if codec is None:
        return None
    rate = Fraction(fps).limit_denominator(1001)
    try:
        with av.open(str(path), mode="w", format="mp4") as container:
            stream = container.add_stream(codec, rate=rate)
            stream.width, stream.height = size
            stream.pix_fmt = "yuv420p"
            if codec == "libx264":
                stream.options = {"crf": "18", "preset": "medium"}
            else:
                stream.bit_rate = 8_000_000
            for rgb in frames:
                container.mux(stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")))
            container.mux(stream.encode())
    except av.FFmpegError as exc:
        raise CvdError(f"cannot write video {final}: {exc}", hint="check free disk space and permissions")
    return "h264" if codec == "libx264" else codec


def _write_video_cv(path: Path, frames, fps: float, size: tuple[int, int], final: Path) -> str:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise CvdError(f"cannot write video {final}", hint="check free disk space and permissions")
    for rgb in frames:
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    return "mpeg4"


def run(result: ResultFolder, cameras: Cameras, images: list[np.ndarray], prior: np.ndarray, final: np.ndarray,
        cfg: ExportConfig, fps: float, progress: bool = True, inbetween: Inbetween | None = None) -> dict:
    """Write depth/, depth_vis/, depth.mp4 and pointcloud.ply into ``result``; returns a summary.

    ``cameras``, ``images``, ``prior`` and ``final`` are the keyframes'; the frames of ``inbetween``
    (read one at a time) join them in time order in depth/ and the video; the point cloud is the keyframes'."""
    cfg.validate()
    lo, hi = inverse_depth_range(final, cfg.vis_percentiles)
    vis_dir = result.root / "depth_vis"
    vis_dir.mkdir(parents=True, exist_ok=True)
    keyframes = [(cam, lambda k=k: (images[k], prior[k], final[k])) for k, cam in enumerate(cameras.frames)]
    between = [(cam, lambda cam=cam: (read_image(inbetween.image_path(cam.name)), inbetween.prior(cam.name),
                                      inbetween.depth(cam.name))) for cam in (inbetween.cameras if inbetween else [])]
    in_order = sorted(keyframes + between, key=lambda entry: entry[0].source_index)

    def panels():
        for cam, read in progress_bar(in_order, progress, desc="export", unit="frame"):
            image, prior_depth, depth = read()
            result.write_depth(cam.name, depth)
            vis = colorize(depth, lo, hi)
            cv2.imwrite(str(vis_dir / f"{cam.name}.png"), cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))
            yield np.concatenate([image, colorize(prior_depth, lo, hi), vis], axis=1)

    write_video(result.root / "depth.mp4", panels(), cfg.video_fps or fps)
    cloud = point_cloud(final, images, cameras, cfg)
    write_geometry(result.root / "pointcloud.ply", cloud)
    return {"inverse_depth_range": [lo, hi], "points": len(cloud.points), "video_fps": cfg.video_fps or fps,
            "frames": len(in_order)}


GEOMETRY_FORMATS = ("ply", "pcd", "xyz", "mesh")


RESULT_INPUTS = ("frames", "depth", "depth_vis", "work", "cameras.json", "report.json", "depth.mp4")


def check_export_request(result: ResultFolder, out: Path | None) -> None:
    """Raise CvdError (exit 2) before anything is written: for a result whose run is not complete
    (``--stop-after`` or interrupted), and for an ``out`` that is the result folder itself or one
    of its inputs (:data:`RESULT_INPUTS`) or lies inside one."""
    result.require()
    report = result.read_report()
    if report is not None and report.get("status") != "complete":
        stopped = report.get("stopped_after")
        raise CvdError(f"{result.root} is not a complete result (status {report.get('status')!r}"
                       + (f", stopped after {stopped}" if stopped else "") + ")",
                       hint="finish it first: cvd process INPUT --out RESULT --resume (without --stop-after)")
    if out is None:
        return
    out, root = Path(out).resolve(), result.root.resolve()
    for taken in [root] + [root / name for name in RESULT_INPUTS]:
        if out == taken or (taken != root and taken in out.parents):
            raise CvdError(f"--out {out} would write over the result's own {'folder' if taken == root else taken.name}",
                           hint="choose another --out, e.g. RESULT/exports/NAME (or leave it out for the default)")


@dataclass
class GeometryExport:
    """What ``cvd export`` writes: format ply | pcd | xyz (point clouds) or mesh (TSDF fusion, .ply or
    .obj by ``out``'s suffix); frames: a Python-style [start, stop) range of frame indices;
    per_frame: one cloud per frame instead of one fused cloud; tsdf_voxel: None = median depth / 128."""

    format: str = "ply"
    out: Path | None = None
    frames: tuple[int | None, int | None] = (None, None)
    per_frame: bool = False
    normals: bool = False
    tsdf_voxel: float | None = None
    preview: Path | None = None
    scale: float = 1.0  # --scale-from: metres per result unit (depth and translations are multiplied by it)


def export_geometry(result_dir: Path, req: GeometryExport, cfg: ExportConfig) -> list[Path]:
    """Point clouds or a mesh from a result folder's depth, frames and cameras; returns the written paths."""
    cfg.validate()
    if req.format not in GEOMETRY_FORMATS:
        raise CvdError(f"unknown format {req.format!r}", hint=f"use one of {', '.join(GEOMETRY_FORMATS)}")
    if req.per_frame and req.format == "mesh":
        raise CvdError("--per-frame is for point clouds", hint="a mesh is always fused over the frames")
    result = ResultFolder(result_dir).require()
    cameras = result.read_cameras()
    selected = range(len(cameras.frames))[slice(*req.frames)]
    if len(selected) == 0:
        raise CvdError(f"--frames selects none of the {len(cameras.frames)} frames", hint="use START:STOP, e.g. 0:30")
    depth = np.stack([result.read_depth(f.name) for f in cameras.frames])
    images = [result.read_frame(f.name) for f in cameras.frames]
    if images[0].shape[:2] != depth.shape[1:]:
        raise CvdError(f"frames are {images[0].shape[1]}x{images[0].shape[0]} but depth is "
                       f"{depth.shape[2]}x{depth.shape[1]}", hint="the result folder is inconsistent; rerun cvd process")
    if req.scale != 1.0:
        from .interop.scale import scale_cameras

        depth, cameras = depth * np.float32(req.scale), scale_cameras(cameras, req.scale)
    written = []
    levels = depth_levels(depth, cfg)  # once for every frame's cloud and the preview
    if req.format == "mesh":
        geometry = tsdf_mesh(depth, images, cameras, cfg, selected, req.tsdf_voxel, levels)
        path = req.out or result.root / "mesh.ply"
        if path.suffix not in (".ply", ".obj"):
            raise CvdError(f"a mesh is written as .ply or .obj, not {path.suffix or 'no suffix'}", hint="e.g. --out mesh.obj")
        write_geometry(path, geometry)
        written.append(path)
    elif req.per_frame:
        folder = req.out or result.root / "pointclouds"
        for k in selected:
            geometry = point_cloud(depth, images, cameras, cfg, range(k, k + 1), req.normals, levels)
            path = folder / f"{cameras.frames[k].name}.{req.format}"
            write_geometry(path, geometry)
            written.append(path)
    else:
        geometry = point_cloud(depth, images, cameras, cfg, selected, req.normals, levels)
        path = req.out or result.root / f"pointcloud.{req.format}"
        if path.suffix != f".{req.format}":
            raise CvdError(f"--out {path} does not end in .{req.format}", hint=f"name the file *.{req.format}")
        write_geometry(path, geometry)
        written.append(path)
    if req.preview is not None:
        render_preview(geometry, cameras, levels.median, req.preview)
        written.append(req.preview)
    return written
