"""Camera poses from dense optical flow, for clips COLMAP cannot map (``sfm.poses`` "flow" or "auto").

In the spirit of Robust CVD (Kopf et al. 2021), the tracks come from the flow, not from features:
every ``SAMPLE_STRIDE``-th pixel of a frame whose flow to a frame of its pairs (gaps 1, 2, 4, 8) passes
the forward-backward check is one point, seen where the flow puts it. The poses start from PnP along
the clip (the prior's depth lifting each frame's pixels onto the next frame's flow), the points from
the prior's depth; COLMAP's bundle adjustment then refines poses, points and (without
``--intrinsics``) the focal length, from the field-of-view guess ``sfm.initial_fov``. Where the
rotations alone explain the flow as well (a pan from one spot), depth cannot be seen from motion: the
translations are zero, the summary says ``rotation_only``, and the points keep the prior's depth.

Writes the SfM stage's folder in the same format (``cameras.json``, ``images/``, ``points.npz``),
scaled so that the median depth of the points is 1 (docs/pipeline.md#poses-from-the-flow).
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from .errors import EXIT_RECONSTRUCTION, CvdError
from .flow import FlowConfig, flow_both_ways, flow_estimator, forward_backward_mask
from .frames import Frames
from .geometry import fov_intrinsics, rescale_intrinsics
from .inbetween import InbetweenConfig, pnp_pose
from .interop.colmap import build_reconstruction
from .pairs import hierarchical_pairs
from .result import Cameras, FrameCamera, read_image, write_json_atomic
from .sfm import FocalCheck, SfmConfig, pycolmap, quiet_colmap, unit_median_depth_scale  # cvd/sfm.py imports cv2 before pycolmap (the other order crashes OpenCV)

log = logging.getLogger(__name__)

MAX_GAP = 8  # pairs at gaps 1, 2, 4, 8: the consecutive ones start the chain, the longer ones hold it together
SAMPLE_STRIDE = 16  # one track every this many depth-resolution pixels (docs/notes/2026-12-22-flow-poses.md)
ROBUST_PX = 1.0  # scale of the Cauchy loss on the reprojection residual
# Below this median parallax (the pixels the translation moves a point, beyond what the rotation
# does) depth cannot be seen from motion (docs/notes/2026-12-22-flow-poses.md)
MIN_PARALLAX_PX = 1.0


@dataclass
class Matches:
    """Correspondences of one pair direction: pixels ``uv_i`` (M, 2) of frame ``i``, the ``cell`` (M,) of
    its sample grid each is, seen at ``uv_j`` (M, 2) in frame ``j``."""

    i: int
    j: int
    cell: np.ndarray
    uv_i: np.ndarray
    uv_j: np.ndarray


@dataclass
class FlowPoses:
    """Cameras and sparse points from the flow: K (3, 3), cam_from_world (N, 4, 4), points xyz (P, 3)
    seen as obs_frame, obs_point (M,), and the median reprojection residual in px."""

    K: np.ndarray
    cam_from_world: np.ndarray
    xyz: np.ndarray
    obs_frame: np.ndarray
    obs_point: np.ndarray
    residual_px: float


def sample_grid(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixel columns u and rows v (C,) of the sample grid of a (W, H) image: every ``SAMPLE_STRIDE``-th pixel."""
    W, H = size
    s = SAMPLE_STRIDE
    v, u = np.mgrid[s // 2:H:s, s // 2:W:s]
    return u.reshape(-1), v.reshape(-1)


def sample_matches(i: int, j: int, flow_ij: np.ndarray, valid: np.ndarray) -> Matches:
    """The sample grid's pixels of frame i whose flow (H, W, 2) to j is ``valid`` (H, W)."""
    u, v = sample_grid(valid.shape[::-1])
    cell = np.flatnonzero(valid[v, u])
    uv_i = np.stack([u[cell], v[cell]], 1).astype(np.float64)
    return Matches(i, j, cell, uv_i, uv_i + flow_ij[v[cell], u[cell]].astype(np.float64))


def pair_matches(greys: list[np.ndarray], pairs: list[tuple[int, int]], cfg: FlowConfig) -> list[Matches]:
    """Both directions of each pair's forward-backward-consistent flow, sampled (:func:`sample_matches`)."""
    estimate, out = flow_estimator(cfg), []
    for i, j in pairs:
        f_ij, f_ji = flow_both_ways(estimate, greys[i], greys[j], cfg)
        out.append(sample_matches(i, j, f_ij, forward_backward_mask(f_ij, f_ji, cfg.fb_abs_px, cfg.fb_rel)))
        out.append(sample_matches(j, i, f_ji, forward_backward_mask(f_ji, f_ij, cfg.fb_abs_px, cfg.fb_rel)))
    return out


def chain_poses(depth: list[np.ndarray], K: np.ndarray, matches: list[Matches]) -> tuple[np.ndarray, list[bool]]:
    """(N, 4, 4) cam_from_world along the clip by PnP of each frame's lifted pixels on the next frame's
    flow (frame 0 at the origin), and whether PnP placed each frame (else it keeps the previous pose)."""
    n, H, W = len(depth), *depth[0].shape
    step = {m.i: m for m in matches if m.j == m.i + 1}
    poses, placed = [np.eye(4)], [True]
    for k in range(n - 1):
        pose = None
        if k in step:
            m = step[k]
            flow, valid = np.zeros((H, W, 2), np.float32), np.zeros((H, W), bool)
            u, v = m.uv_i[:, 0].astype(int), m.uv_i[:, 1].astype(int)
            flow[v, u], valid[v, u] = m.uv_j - m.uv_i, True
            pose, _ = pnp_pose(depth[k], K, poses[-1], flow, valid, poses[-1], InbetweenConfig(stride=1))
        poses.append(pose if pose is not None else poses[-1].copy())
        placed.append(pose is not None)
    return np.stack(poses), placed


def pair_rotation(m: Matches, K: np.ndarray, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The rotation (3, 3) from frame m.i's camera to m.j's that best maps the matches' rays onto each
    other (Kabsch, reweighted by a Cauchy loss of the pixel residual), and the residuals (M,) in px."""
    rays = lambda uv: (np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T)
    a, b = rays(m.uv_i), rays(m.uv_j)
    a, b = a / np.linalg.norm(a, axis=1, keepdims=True), b / np.linalg.norm(b, axis=1, keepdims=True)
    weight = np.ones(len(a))
    for _ in range(iterations):
        U, _, Vt = np.linalg.svd((b * weight[:, None]).T @ a)
        R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
        p = a @ R.T @ K.T
        residual = np.linalg.norm(p[:, :2] / np.maximum(p[:, 2:], 1e-9) - m.uv_j, axis=1)
        weight = 1 / (1 + (residual / ROBUST_PX) ** 2)
    return R, residual


def rotation_only(matches: list[Matches], K: np.ndarray, n: int) -> tuple[np.ndarray, float]:
    """cam_from_world (N, 4, 4) of a camera that only turns, chained from the consecutive pairs'
    rotations (:func:`pair_rotation`), and the median residual in px of every pair's own rotation."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    fitted = {(m.i, m.j): pair_rotation(m, K) for m in matches}
    for k in range(1, n):
        R = fitted.get((k - 1, k), (np.eye(3), None))[0]
        poses[k, :3, :3] = R @ poses[k - 1, :3, :3]
    return poses, float(np.median(np.concatenate([r for _, r in fitted.values()])))


def bundle_adjust(start: np.ndarray, grid_depth: np.ndarray, K: np.ndarray, matches: list[Matches],
                  size: tuple[int, int], fit_focal: bool) -> FlowPoses:
    """COLMAP's bundle adjustment (Ceres, Cauchy loss) of the poses ``start`` (N, 4, 4), the sample-grid
    points of (W, H) ``size`` images lifted with the prior's depth on the grid ``grid_depth`` (N, C)
    (:func:`lifted_points`) and, with ``fit_focal``, the focal length of ``K`` (3, 3)."""
    xyz, obs_frame, obs_point, obs_uv = lifted_points(start, K, grid_depth, matches, size)
    cams = Cameras(*size, "sfm", [FrameCamera(str(k), k, float(k), K, P, True) for k, P in enumerate(start)])
    observations = [(obs_point[obs_frame == k], obs_uv[obs_frame == k] + 0.5) for k in range(len(start))]
    rec = build_reconstruction(cams, [f"{k}.png" for k in range(len(start))], xyz, np.zeros((len(xyz), 3)), observations)
    options = pycolmap.BundleAdjustmentOptions(refine_focal_length=fit_focal, refine_principal_point=False,
                                               refine_extra_params=False, print_summary=False)
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = ROBUST_PX
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    with quiet_colmap():  # the adjuster itself, not pycolmap.bundle_adjustment: that logs its header at any level
        pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    poses = np.tile(np.eye(4), (len(start), 1, 1))
    for k in range(len(start)):
        poses[k, :3] = rec.image(k + 1).cam_from_world().matrix()
    K_out = K.copy()
    K_out[0, 0], K_out[1, 1] = rec.camera(1).params[:2]
    xyz = np.array([rec.point3D(i).xyz for i in sorted(rec.point3D_ids())])  # ids follow the order added
    residual = float(np.median(observation_residuals(K_out, poses, xyz, obs_frame, obs_point, obs_uv)))
    return FlowPoses(K_out, poses, xyz, obs_frame, obs_point, residual)


def flow_matches(images: list[np.ndarray], flow_cfg: FlowConfig) -> list[Matches]:
    """The sampled consistent flow of the pairs at gaps up to ``MAX_GAP`` of the RGB ``images``, both ways."""
    greys = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images]
    matches = [m for m in pair_matches(greys, hierarchical_pairs(len(images), MAX_GAP), flow_cfg) if len(m.uv_i) >= 12]
    if not matches:
        raise CvdError("poses from flow: no frame pair has consistent optical flow", code=EXIT_RECONSTRUCTION,
                       hint="the frames share too little content; pass a clip that moves more slowly")
    return matches


def estimate(matches: list[Matches], depth: list[np.ndarray], K: np.ndarray, fit_focal: bool,
             turning: bool | None = None) -> tuple[FlowPoses, dict]:
    """Poses from the ``matches`` and the prior's ``depth`` (N of (H, W)): rotation and translation, or
    rotation only where the translation moves the points less than ``MIN_PARALLAX_PX`` (or as
    ``turning`` says: the decision of an earlier estimate with the focal length fitted, which a wrong
    focal length does not fake). Returns the poses with their points, and the summary's figures."""
    start, placed = chain_poses(depth, K, matches)
    size = depth[0].shape[::-1]
    u, v = sample_grid(size)
    grid_depth = np.stack([d[v, u] for d in depth])
    full = bundle_adjust(start, grid_depth, K, matches, size, fit_focal)
    parallax = translation_parallax(full)
    turning = bool(parallax < MIN_PARALLAX_PX) if turning is None else turning
    figures = {"rotation_only": turning, "parallax_px": round(parallax, 3), "residual_px": round(full.residual_px, 3),
               "pnp_placed": int(sum(placed)), "matches": int(sum(len(m.uv_i) for m in matches))}
    if not turning:
        return full, {**figures, "focal_parallax_deg": round(triangulation_angle(full), 2)}
    turned, residual = rotation_only(matches, full.K, len(depth))
    figures["residual_px"] = round(residual, 3)
    xyz, obs_frame, obs_point, _ = lifted_points(turned, full.K, grid_depth, matches, size)
    # a turning camera's focal length shows in how far the frames' view directions turn
    span = np.degrees(np.arccos(np.clip(np.einsum("nij,ij->n", turned[:, :3, :3], turned[0, :3, :3]) - 1, -2, 2) / 2).max())
    poses = FlowPoses(full.K, turned, xyz, obs_frame, obs_point, figures["residual_px"])
    return poses, {**figures, "focal_parallax_deg": round(float(span), 2)}


def triangulation_angle(poses: FlowPoses) -> float:
    """90th percentile over the points of the angle in degrees between the ray from a point's own
    frame and the ray from another frame that sees it, the widest of those (as
    :func:`cvd.sfm.triangulation_angles` for COLMAP's maps)."""
    P, T = len(poses.xyz), poses.cam_from_world
    centres = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])  # -R^T t
    own, seen, point = poses.obs_frame[:P], poses.obs_frame[P:], poses.obs_point[P:]
    ray = lambda c, x: (c - x) / np.linalg.norm(c - x, axis=1, keepdims=True)
    cos = np.einsum("mi,mi->m", ray(centres[own[point]], poses.xyz[point]), ray(centres[seen], poses.xyz[point]))
    widest = np.full(P, 1.0)
    np.minimum.at(widest, point, cos)
    return float(np.percentile(np.degrees(np.arccos(np.clip(widest, -1, 1))), 90))


def translation_parallax(poses: FlowPoses) -> float:
    """Median over the observations of a point by another frame than its own (:func:`lifted_points`:
    the first P observations are the points' own frames) of the pixels the relative translation moves
    it beyond where the relative rotation alone puts it."""
    P, K, T = len(poses.xyz), poses.K, poses.cam_from_world
    own, seen, point = poses.obs_frame[:P], poses.obs_frame[P:], poses.obs_point[P:]
    x_own = np.einsum("pij,pj->pi", T[own, :3, :3], poses.xyz) + T[own, :3, 3]
    R = T[seen, :3, :3] @ T[own[point], :3, :3].transpose(0, 2, 1)  # own camera -> seeing camera
    t = T[seen, :3, 3] - np.einsum("mij,mj->mi", R, T[own[point], :3, 3])
    turned = np.einsum("mij,mj->mi", R, x_own[point])
    px = lambda x: (x @ K.T)[:, :2] / np.maximum((x @ K.T)[:, 2:], 1e-9)
    return float(np.median(np.linalg.norm(px(turned + t) - px(turned), axis=1))) if len(seen) else 0.0


def observation_residuals(K: np.ndarray, poses: np.ndarray, xyz: np.ndarray, obs_frame: np.ndarray,
                          obs_point: np.ndarray, obs_uv: np.ndarray) -> np.ndarray:
    """(M,) pixel distance between each observation ``obs_uv`` (M, 2) and its point projected by its frame."""
    cam = np.einsum("mij,mj->mi", poses[obs_frame, :3, :3], xyz[obs_point]) + poses[obs_frame, :3, 3]
    p = cam @ K.T
    return np.linalg.norm(p[:, :2] / np.maximum(p[:, 2:], 1e-9) - obs_uv, axis=1)


def lifted_points(poses: np.ndarray, K: np.ndarray, depth: np.ndarray, matches: list[Matches],
                  size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One point per sample-grid pixel that has a match: lifted with its ``depth`` (N, C) by its frame's
    pose (``poses`` (N, 4, 4) cam_from_world, ``K`` (3, 3)), seen at that pixel by its own frame and where
    the flow puts it in the frames its matches reach. Returns xyz (P, 3), obs_frame, obs_point (M,) and
    the observed pixels obs_uv (M, 2)."""
    u, v = sample_grid(size)
    point_of = np.full(depth.shape, -1)
    for m in matches:
        point_of[m.i, m.cell] = 0
    frame, cell = np.nonzero(point_of == 0)
    point_of[frame, cell] = np.arange(len(frame))
    cam = (np.c_[u[cell], v[cell], np.ones(len(cell))] @ np.linalg.inv(K).T) * depth[frame, cell][:, None]
    xyz = np.einsum("pki,pk->pi", poses[frame, :3, :3], cam - poses[frame, :3, 3])  # R^T (x - t)
    obs_frame = [frame] + [np.full(len(m.cell), m.j) for m in matches]
    obs_point = [np.arange(len(frame))] + [point_of[m.i, m.cell] for m in matches]
    obs_uv = [np.c_[u[cell], v[cell]].astype(np.float64)] + [m.uv_j for m in matches]
    return xyz, np.concatenate(obs_frame), np.concatenate(obs_point), np.concatenate(obs_uv)


def reconstruct(frames: Frames, cfg: SfmConfig, flow_cfg: FlowConfig,
                prior_depth: Callable[[list[np.ndarray]], list[np.ndarray]], root: Path) -> dict:
    """Write the SfM stage's folder ``root`` with poses from the flow (module docstring); returns the
    summary. The focal length follows ``cfg`` as for COLMAP's maps: ``intrinsics`` held fixed, else
    fitted from ``initial_fov``, and held at that guess where the points' triangulation angle stays under
    ``min_focal_parallax`` (with ``weak_focal`` "fov"); ``prior_depth``: the prior's depth (H, W) of each
    RGB image."""
    if len(frames.frames) < 3:
        raise CvdError(f"poses from flow need at least 3 frames, the clip has {len(frames.frames)}",
                       hint="pass a longer clip (or a higher --fps)")
    W, H = frames.depth_size
    guess = fov_intrinsics(frames.input_size, cfg.initial_fov)
    if cfg.intrinsics is not None:
        fx, fy, cx, cy = cfg.intrinsics
        guess = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    K = rescale_intrinsics(guess, frames.input_size, (W, H))
    images = [read_image(frames.depth_path(f.name)) for f in frames.frames]
    depth = [np.asarray(d, np.float64) for d in prior_depth(images)]
    matches = flow_matches(images, flow_cfg)
    poses, figures = estimate(matches, depth, K, fit_focal=cfg.intrinsics is None)
    to_input = frames.input_size[0] / W
    angle = figures["focal_parallax_deg"]
    focal = FocalCheck(float(poses.K[0, 0]) * to_input, angle, angle >= cfg.min_focal_parallax,
                       "given" if cfg.intrinsics is not None else "flow", float(poses.K[0, 0]) * to_input)
    if cfg.intrinsics is None and not focal.determined and cfg.weak_focal == "fov":
        poses, figures = estimate(matches, depth, K, fit_focal=False, turning=figures["rotation_only"])
        focal = replace(focal, source="field of view", px=float(K[0, 0]) * to_input,
                        intrinsics=(guess[0, 0], guess[1, 1], guess[0, 2], guess[1, 2]))
    _write(frames, poses, root)
    log.info("sfm: poses from the flow for %d frames (%s, median residual %.2f px)", len(frames.frames),
             "rotation only" if figures["rotation_only"] else "rotation and translation", figures["residual_px"])
    n = len(frames.frames)
    return {"poses": "flow", "mapper": "flow", "frames": n, "registered": n, "interpolated": 0, "dropped": 0,
            "points": int(len(poses.xyz)), "path_breaks": [], "cut_off": [], "flow_poses": figures,
            "focal": asdict(focal), "camera_model": "PINHOLE"}


def _write(frames: Frames, poses: FlowPoses, root: Path) -> None:
    """The SfM stage's files (cvd/sfm.py), scaled so that the median depth of the points is 1."""
    P = poses.cam_from_world.copy()
    scale = unit_median_depth_scale(P, poses.xyz, poses.obs_frame, poses.obs_point)
    xyz, P[:, :3, 3] = poses.xyz * scale, P[:, :3, 3] * scale
    (root / "images").mkdir()
    out_frames = []
    for k, f in enumerate(frames.frames):
        shutil.copyfile(frames.depth_path(f.name), root / "images" / f"{f.name}.png")
        out_frames.append(FrameCamera(f.name, f.source_index, f.timestamp, poses.K, P[k], True))
    write_json_atomic(root / "cameras.json", Cameras(*frames.depth_size, "sfm", out_frames).to_json())
    np.savez(root / "points.npz", xyz=xyz, obs_frame=poses.obs_frame, obs_point=poses.obs_point)
