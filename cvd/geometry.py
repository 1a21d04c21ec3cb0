"""Pinhole camera geometry: pure, batched torch functions (plus numpy helpers for intrinsics and quaternions).

Conventions: OpenCV camera axes (x right, y down, z forward); pixel centres at
integer coordinates; poses are ``cam_from_world`` (4, 4) matrices; depth is z
along the optical axis and 0 marks an invalid pixel.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(H, W, 2) pixel coordinates (x, y)."""
    y, x = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([x, y], dim=-1)


def _per_batch(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) values shaped to broadcast against (B, ...) ``like``."""
    return values.view((values.shape[0],) + (1,) * (like.dim() - 1))


def _unproject_xyz(u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor, K: torch.Tensor):
    """x, y, z planes (each broadcast to (B, ...)) of pixels (u, v) at ``depth`` with (B, 3, 3) K."""
    x = (u - _per_batch(K[:, 0, 2], depth)) / _per_batch(K[:, 0, 0], depth) * depth
    y = (v - _per_batch(K[:, 1, 2], depth)) / _per_batch(K[:, 1, 1], depth) * depth
    return x, y, depth


def _transform_xyz(T: torch.Tensor, x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, rows=(0, 1, 2),
                   translate: bool = True) -> list:
    """The given rows (0: x, 1: y, 2: z) of (B, 4, 4) rigid transforms (their rotation alone unless
    ``translate``) applied to point planes x, y, z (broadcasting to (B, ...)): plane arithmetic, on
    CPUs several times faster than a matrix product over (B, N, 3) points."""
    c = lambda k, j: _per_batch(T[:, k, j], z)
    return [c(k, 0) * x + c(k, 1) * y + c(k, 2) * z + (c(k, 3) if translate else 0) for k in rows]


def _project_xyz(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, K: torch.Tensor,
                 eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, ..., 2) pixel coordinates of point planes x, y, z (each (B, ...)) with (B, 3, 3) K."""
    zs = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    u = _per_batch(K[:, 0, 0], z) * x / zs + _per_batch(K[:, 0, 2], z)
    v = _per_batch(K[:, 1, 1], z) * y / zs + _per_batch(K[:, 1, 2], z)
    return torch.stack([u, v], dim=-1), z


def unproject_pixels(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Back-project pixel coordinates at given depths.

    Args:
        uv: (B, ..., 2) pixel coordinates; depth: (B, ...) z-depth; K: (B, 3, 3) intrinsics.
    Returns:
        (B, ..., 3) points in the camera frame.
    """
    return torch.stack(_unproject_xyz(uv[..., 0], uv[..., 1], depth, K), dim=-1)


def unproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Back-project every pixel of (B, H, W) depth with (B, 3, 3) K; returns (B, H, W, 3) camera points."""
    B, H, W = depth.shape
    return unproject_pixels(pixel_grid(H, W, depth.device, depth.dtype).expand(B, H, W, 2), depth, K)


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply (B, 4, 4) rigid transforms to (B, ..., 3) points."""
    return torch.stack(_transform_xyz(T, *points.unbind(-1)), dim=-1)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Project (B, ..., 3) camera-frame points with (B, 3, 3) intrinsics.

    Returns:
        uv: (B, ..., 2) pixel coordinates; z: (B, ...) depth of each point.
    """
    return _project_xyz(*points.unbind(-1), K, eps)


def relative_pose(cam_from_world_src: torch.Tensor, cam_from_world_dst: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) transform taking source-camera points into the destination camera."""
    return cam_from_world_dst @ torch.linalg.inv(cam_from_world_src)


def reproject(
    depth_src: torch.Tensor, K_src: torch.Tensor, K_dst: torch.Tensor, dst_from_src: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Move every source pixel into the destination camera.

    Args:
        depth_src: (B, H, W); K_src, K_dst: (B, 3, 3); dst_from_src: (B, 4, 4).
    Returns:
        uv: (B, H, W, 2) destination pixel coordinates; z: (B, H, W) depth there.
    """
    B, H, W = depth_src.shape
    u = torch.arange(W, device=depth_src.device, dtype=depth_src.dtype).view(1, 1, W)
    v = torch.arange(H, device=depth_src.device, dtype=depth_src.dtype).view(1, H, 1)
    # each pixel's ray (its point at z = 1) turned into the destination's axes, (B, H, W) per axis;
    # the point there is the translation plus the ray times the pixel's depth
    ray = _transform_xyz(dst_from_src, *_unproject_xyz(u, v, torch.ones_like(depth_src[:, :1, :1]), K_src),
                         translate=False)
    x, y, z = (torch.addcmul(_per_batch(dst_from_src[:, k, 3], depth_src), r, depth_src) for k, r in enumerate(ray))
    return _project_xyz(x, y, z, K_dst)


def sample(image: torch.Tensor, uv: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Sample (B, C, H, W) images at (B, h, w, 2) pixel coordinates.

    Returns (B, C, h, w); samples outside the image are 0.
    """
    H, W = image.shape[-2:]
    grid = torch.stack(
        [2.0 * uv[..., 0] / max(W - 1, 1) - 1.0, 2.0 * uv[..., 1] / max(H - 1, 1) - 1.0], dim=-1
    ).to(image.dtype)
    return F.grid_sample(image, grid, mode=mode, padding_mode="zeros", align_corners=True)


def _sample_depth_and_validity(depth: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, H', W') depth and its validity (depth > 0 as 0/1) bilinearly sampled at (B, h, w, 2)
    pixel coordinates in one pass; each (B, h, w)."""
    return sample(torch.stack([depth, (depth > 0).to(depth.dtype)], 1), uv).unbind(1)


def in_image(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, ...) mask of pixel coordinates inside an image of the given size."""
    x, y = uv[..., 0], uv[..., 1]
    return (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)


def rigid_flow(
    depth_src: torch.Tensor,
    depth_dst: torch.Tensor,
    K_src: torch.Tensor,
    K_dst: torch.Tensor,
    dst_from_src: torch.Tensor,
    rel_tol: float = 0.02,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Optical flow induced by depth and camera motion, with a visibility mask.

    A source pixel is visible in the destination when it lands inside the image
    in front of the camera and its reprojected depth agrees with the
    destination depth (bilinearly sampled) within ``rel_tol``.

    Args:
        depth_src: (B, H, W); depth_dst: (B, H', W').
    Returns:
        flow: (B, H, W, 2); z: (B, H, W) reprojected depth; visible: (B, H, W) bool.
    """
    uv, z = reproject(depth_src, K_src, K_dst, dst_from_src)
    H, W = depth_src.shape[-2:]
    flow = uv - pixel_grid(H, W, depth_src.device, depth_src.dtype)
    Hd, Wd = depth_dst.shape[-2:]
    d_at, v_at = _sample_depth_and_validity(depth_dst, uv)
    visible = (
        (depth_src > 0)
        & (z > 0)
        & in_image(uv, Hd, Wd)
        & (v_at > 0.999)
        & ((z - d_at).abs() <= rel_tol * d_at)
    )
    return flow, z, visible


def depth_seen_from_other_view(
    depth: torch.Tensor, depth_other: torch.Tensor, K: torch.Tensor, K_other: torch.Tensor, other_from_cam: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The other view's depth map moved into this camera, pixel by pixel.

    Each pixel is moved into the other camera with its own ``depth``; the other view's depth
    there (bilinearly sampled) gives a point, whose depth in this camera is returned.

    Args:
        depth: (B, H, W); depth_other: (B, H', W'); K, K_other: (B, 3, 3); other_from_cam: (B, 4, 4).
    Returns:
        z: (B, H, W) depth in this camera; valid: (B, H, W) where the pixel lands inside the
        other image on positive depth.
    """
    uv, z = reproject(depth, K, K_other, other_from_cam)
    Ho, Wo = depth_other.shape[-2:]
    d_at, v_at = _sample_depth_and_validity(depth_other, uv)
    back, = _transform_xyz(torch.linalg.inv(other_from_cam), *_unproject_xyz(uv[..., 0], uv[..., 1], d_at, K_other),
                           rows=(2,))
    valid = (depth > 0) & (z > 0) & in_image(uv, Ho, Wo) & (v_at > 0.999) & (back > 0)
    return back, valid


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) of a (3, 3) rotation matrix."""
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def matrix_from_quaternion(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix of a quaternion (w, x, y, z), normalised first."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def fov_intrinsics(size: tuple[int, int], fov_deg: float) -> np.ndarray:
    """(3, 3) pinhole K of a ``size`` (W, H) image whose long side spans ``fov_deg`` degrees."""
    W, H = size
    f = 0.5 * max(W, H) / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])


def rescale_intrinsics(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """(3, 3) K of an image resized from ``src_size`` to ``dst_size`` (W, H), pixel centres at integers."""
    sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    A = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    return A @ K


def _flow_ray_equations(flow_ij: torch.Tensor, K_i: torch.Tensor, K_j: torch.Tensor, j_from_i: torch.Tensor):
    """Per pixel x of camera i, the two linear equations ``A_k d = B_k`` (one per image axis) that
    put the point at depth d on the ray of x onto x + flow_ij(x) in camera j; also the projective
    factor ``n`` (with rho = 1/d, ``(A_k - rho B_k) / n`` is, to first order in rho, the image
    distance along axis k) and the rays in camera j.
    Shapes: flow (B, H, W, 2) in; (B, H*W) each out, rays (B, H*W, 3)."""
    B, H, W = flow_ij.shape[:3]
    grid = pixel_grid(H, W, flow_ij.device, flow_ij.dtype).expand(B, H, W, 2)
    rays = unproject_pixels(grid, torch.ones_like(grid[..., 0]), K_i).reshape(B, -1, 3)  # z = 1
    rays_j = rays @ j_from_i[:, :3, :3].transpose(1, 2)
    a = rays_j @ K_j.transpose(1, 2)
    b = (K_j @ j_from_i[:, :3, 3:])[:, None, :, 0]  # (B, 1, 3)
    target = (grid + flow_ij).reshape(B, -1, 2)
    u, v = target[..., 0], target[..., 1]
    A1, B1 = a[..., 0] - u * a[..., 2], u * b[..., 2] - b[..., 0]
    A2, B2 = a[..., 1] - v * a[..., 2], v * b[..., 2] - b[..., 1]
    return A1, B1, A2, B2, a[..., 2], rays_j


def triangulate_flow(
    flow_ij: torch.Tensor, K_i: torch.Tensor, K_j: torch.Tensor, j_from_i: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth in camera i of every pixel from its flow correspondence in camera j.

    Least-squares depth d along the ray of x such that K_j (d R K_i^-1 x + t)
    projects onto x + flow_ij(x), and the parallax angle between the two rays.

    Args:
        flow_ij: (B, H, W, 2); K_i, K_j: (B, 3, 3); j_from_i: (B, 4, 4).
    Returns:
        depth: (B, H, W) (<= 0 where the geometry is degenerate); parallax: (B, H, W) degrees.
    """
    B, H, W = flow_ij.shape[:3]
    A1, B1, A2, B2, _, rays_j = _flow_ray_equations(flow_ij, K_i, K_j, j_from_i)
    depth = (A1 * B1 + A2 * B2) / (A1**2 + A2**2).clamp_min(1e-12)
    point_j = depth[..., None] * rays_j + j_from_i[:, None, :3, 3]
    cos = F.cosine_similarity(rays_j, point_j, dim=-1).clamp(-1, 1)
    parallax = torch.rad2deg(torch.acos(cos))
    return depth.reshape(B, H, W), parallax.reshape(B, H, W)


def inverse_depth_normal_terms(
    flow_ij: torch.Tensor, K_i: torch.Tensor, K_j: torch.Tensor, j_from_i: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normal-equation terms of every pixel's inverse depth rho in camera i from its flow.

    The image distance between x + flow_ij(x) and the projection of the point at inverse
    depth rho is, to first order in rho, |a - rho b| (pixels, a and b 2-vectors). Summed over
    pairs, ``ab / bb`` is the joint least-squares rho, well defined also for distant points (rho
    near 0, where depth triangulation breaks down); ``aa - ab^2 / bb`` is its squared residual
    and ``sigma / sqrt(bb)`` its standard deviation for flow noise of sigma pixels.

    Args:
        flow_ij: (B, H, W, 2); K_i, K_j: (B, 3, 3); j_from_i: (B, 4, 4).
    Returns:
        aa, ab, bb: (B, H, W).
    """
    B, H, W = flow_ij.shape[:3]
    A1, B1, A2, B2, n, _ = _flow_ray_equations(flow_ij, K_i, K_j, j_from_i)
    n2 = (n * n).clamp_min(1e-12)
    return tuple(t.reshape(B, H, W) / n2.reshape(B, H, W)
                 for t in (A1**2 + A2**2, A1 * B1 + A2 * B2, B1**2 + B2**2))


# OpenCV camera axes (x right, y down, z forward: cvd, COLMAP) and OpenGL ones (x right, y up, z back:
# nerfstudio, NeRF, Blender, glTF) differ by this flip of y and z; it is its own inverse.
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def opengl_camera_to_world(cam_from_world: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-world transform with OpenGL camera axes of an OpenCV-axes ``cam_from_world``
    (4, 4); the world frame is unchanged."""
    return np.linalg.inv(np.asarray(cam_from_world, np.float64)) @ OPENGL_FROM_OPENCV


def opencv_cam_from_world(camera_to_world: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opengl_camera_to_world`: OpenCV-axes (4, 4) ``cam_from_world`` of an
    OpenGL-axes (4, 4) camera-to-world transform."""
    return np.linalg.inv(np.asarray(camera_to_world, np.float64) @ OPENGL_FROM_OPENCV)


def corner_origin_principal_point(K: np.ndarray) -> tuple[float, float]:
    """(cx, cy) of (3, 3) K (pixel centres at integers, as in cvd and OpenCV) in the convention of COLMAP,
    nerfstudio and OpenGL, where the image's top-left corner is (0, 0) and the first pixel's centre (0.5, 0.5)."""
    return float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
