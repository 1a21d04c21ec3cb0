"""CPU ray casting of a :class:`Scene` with Open3D: RGB, exact z-depth, object ids."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .scenes import Scene
from .textures import sample_mip

_INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID
_MACRO_SCALE = 7.3  # second, incommensurate texture scale that breaks visible repetition


@dataclass
class View:
    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1]
    depth: np.ndarray  # (H, W) float32 z-depth, 0 where nothing was hit
    object_id: np.ndarray  # (H, W) int32 index into scene.objects, -1 where nothing was hit


def camera_rays(K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H*W, 6) rays (origin, direction) whose direction has unit z in the camera,
    so the hit distance is the z-depth."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    d_world = d_cam @ R
    origin = np.broadcast_to(-R.T @ t, d_world.shape)
    return np.concatenate([origin, d_world], axis=1).astype(np.float32)


class Renderer:
    """Renders views of one scene; the ray-casting structure is reused while nothing moves."""

    def __init__(self, scene: Scene, threads: int = 0):
        self.scene = scene
        self.threads = threads
        self._static: o3d.t.geometry.RaycastingScene | None = None
        self._any_moving = any(o.moving for o in scene.objects)

    def _raycaster(self, s: float) -> o3d.t.geometry.RaycastingScene:
        if self._static is not None:
            return self._static
        rc = o3d.t.geometry.RaycastingScene()
        for obj in self.scene.objects:
            T = obj.pose_at(s)
            v = obj.shape.vertices @ T[:3, :3].T + T[:3, 3]
            rc.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(obj.shape.triangles.astype(np.uint32)))
        if not self._any_moving:
            self._static = rc
        return rc

    def distance_to_surface(self, points: np.ndarray, s: float = 0.0) -> np.ndarray:
        """(P,) distance of (P, 3) world points to the scene's nearest surface at clip time ``s``."""
        query = o3d.core.Tensor(np.asarray(points, np.float32))
        return self._raycaster(s).compute_distance(query, nthreads=self.threads).numpy()

    def render(self, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int, s: float = 0.0) -> View:
        """Render at clip time ``s`` in [0, 1] (it only matters for moving objects)."""
        rays = camera_rays(K, cam_from_world, width, height)
        hit = self._raycaster(s).cast_rays(o3d.core.Tensor(rays), nthreads=self.threads)
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        ok = (gid != _INVALID) & np.isfinite(t)
        n = t.shape[0]
        rgb = np.zeros((n, 3), np.float32)
        depth = np.where(ok, t, 0).astype(np.float32)
        object_id = np.where(ok, gid, -1).astype(np.int32)

        idx_all = np.nonzero(ok)[0]
        order = idx_all[np.argsort(gid[idx_all], kind="stable")]
        ids, starts = np.unique(gid[order], return_index=True)
        bounds = list(starts[1:]) + [len(order)]
        origin = rays[0, :3].astype(np.float64)
        dirs = rays[:, 3:].astype(np.float64)
        f = 0.5 * (K[0, 0] + K[1, 1])
        sc = self.scene
        for g, a, b in zip(ids, starts, bounds):
            idx = order[a:b]
            obj = sc.objects[int(g)]
            T = obj.pose_at(s)
            R = T[:3, :3]
            p_local = (origin + t[idx, None] * dirs[idx] - T[:3, 3]) @ R
            n_local = obj.shape.face_normals()[prim[idx]]
            if obj.shape.normals == "sphere":
                n_local = p_local / np.linalg.norm(p_local, axis=1, keepdims=True)
            elif obj.shape.normals == "cylinder":
                side = np.abs(n_local[:, 2]) < 0.9
                radial = p_local[:, :2] / np.maximum(np.linalg.norm(p_local[:, :2], axis=1, keepdims=True), 1e-9)
                n_local[side] = np.concatenate([radial[side], np.zeros((side.sum(), 1))], axis=1)
            n_world = n_local @ R.T
            view = dirs[idx] / np.linalg.norm(dirs[idx], axis=1, keepdims=True)
            cos_view = np.einsum("ij,ij->i", n_world, view)
            n_world[cos_view > 0] *= -1  # two-sided: face the camera
            # texture coordinates on the plane most facing the normal
            axis = np.argmax(np.abs(n_local), axis=1)
            q = (p_local + obj.texture_offset) * obj.texels_per_meter
            uu = np.where(axis == 0, q[:, 1], q[:, 0])
            vv = np.where(axis == 2, q[:, 1], q[:, 2])
            footprint = obj.texels_per_meter * t[idx] / f / np.maximum(np.abs(cos_view), 0.2)
            lod = np.log2(np.maximum(footprint, 1e-6))
            pyr = sc.textures[obj.texture]
            albedo = sample_mip(pyr, uu, vv, lod)
            macro = sample_mip(pyr, uu / _MACRO_SCALE + 101.0, vv / _MACRO_SCALE + 57.0, lod - np.log2(_MACRO_SCALE))
            albedo = albedo * (0.65 + 0.35 * macro.mean(axis=1, keepdims=True)) * obj.tint
            n_dot_l = n_world @ sc.light_dir
            light = sc.exposure * (sc.ambient + sc.diffuse * (np.maximum(n_dot_l, 0.0) + 0.3 * np.maximum(-n_dot_l, 0.0)))
            rgb[idx] = albedo * light[:, None]
        return View(
            rgb=np.clip(rgb, 0, 1).reshape(height, width, 3),
            depth=depth.reshape(height, width),
            object_id=object_id.reshape(height, width),
        )
