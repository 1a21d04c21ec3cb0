"""The camera geometry against plain matrix arithmetic (numpy, homogeneous coordinates)."""

import numpy as np
import torch

from cvd.geometry import depth_seen_from_other_view, project, relative_pose, reproject, transform_points, unproject


def _random_pose(rng) -> np.ndarray:
    """A (4, 4) rigid transform: a rotation of up to about 20 degrees and a translation of up to 0.3."""
    w = rng.uniform(-0.2, 0.2, 3)
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    angle = np.linalg.norm(w)
    R = np.eye(3) + np.sin(angle) / angle * W + (1 - np.cos(angle)) / angle**2 * W @ W
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.uniform(-0.3, 0.3, 3)
    return T


def _camera(rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    B, H, W = 3, 7, 11
    K = np.array([[[rng.uniform(8, 12), 0, rng.uniform(4, 6)], [0, rng.uniform(8, 12), rng.uniform(2, 4)], [0, 0, 1]]
                  for _ in range(B)])
    return rng.uniform(1, 4, (B, H, W)), K, np.stack([_random_pose(rng) for _ in range(B)])


def _reference_reprojection(depth, K_src, K_dst, T):
    """uv and z of every pixel of (B, H, W) depth moved by T, one 3-vector at a time."""
    B, H, W = depth.shape
    uv, z = np.zeros((B, H, W, 2)), np.zeros((B, H, W))
    for b in range(B):
        for y in range(H):
            for x in range(W):
                p = depth[b, y, x] * np.linalg.inv(K_src[b]) @ np.array([x, y, 1.0])
                q = T[b] @ np.append(p, 1.0)
                h = K_dst[b] @ q[:3]
                uv[b, y, x], z[b, y, x] = h[:2] / h[2], q[2]
    return uv, z


def test_reproject_matches_matrix_arithmetic():
    rng = np.random.default_rng(0)
    depth, K, T = _camera(rng)
    K_dst = K[::-1].copy()
    uv_ref, z_ref = _reference_reprojection(depth, K, K_dst, T)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()
    uv, z = reproject(t(depth), t(K), t(K_dst), t(T))
    np.testing.assert_allclose(uv.numpy(), uv_ref, atol=1e-4)
    np.testing.assert_allclose(z.numpy(), z_ref, atol=1e-5)
    # the same through the general functions (points of any shape)
    uv2, z2 = project(transform_points(t(T), unproject(t(depth), t(K))), t(K_dst))
    np.testing.assert_allclose(uv2.numpy(), uv_ref, atol=1e-4)
    np.testing.assert_allclose(z2.numpy(), z_ref, atol=1e-5)


def test_depth_seen_from_other_view_returns_a_consistent_depth_unchanged():
    """Two views of one plane: the other view's depth, moved back, is this view's depth."""
    rng = np.random.default_rng(1)
    H, W = 24, 32
    K = torch.tensor([[[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]] * 2)
    world_from_cam = torch.eye(4).repeat(2, 1, 1)
    world_from_cam[1] = torch.from_numpy(_random_pose(rng)).float()
    world_from_cam[1, :3, 3] = torch.tensor([0.1, -0.05, 0.05])
    cam_from_world = torch.linalg.inv(world_from_cam)
    # plane z = 5 in the world; depth per camera by intersecting each pixel's ray with it
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    rays = torch.stack([(xs - 15.5) / 30, (ys - 11.5) / 30, torch.ones_like(xs)], -1)
    depth = []
    for c in range(2):
        R, o = world_from_cam[c, :3, :3], world_from_cam[c, :3, 3]
        depth.append((5.0 - o[2]) / (rays @ R[2]))
    depth = torch.stack(depth)
    z, valid = depth_seen_from_other_view(depth[:1], depth[1:], K[:1], K[1:],
                                          relative_pose(cam_from_world[:1], cam_from_world[1:]))
    assert valid.float().mean() > 0.5
    torch.testing.assert_close(z[valid], depth[:1][valid], rtol=1e-4, atol=1e-4)
