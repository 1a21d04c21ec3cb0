"""Small builders shared by tests: clips with special properties, a short optimisation run."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import torch

from cvd.synth.camera import intrinsics_from_fov, rotation
from cvd.synth.render import Renderer
from cvd.synth.scenes import build_scene


def write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    """Write BGR frames as an mp4v video."""
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def set_mp4_rotation(path: Path, degrees: int = 90) -> None:
    """Set the display matrix of the first track (what phones write for portrait clips)."""
    data = bytearray(path.read_bytes())
    k = data.find(b"tkhd")
    version = data[k + 4]
    offset = k + 8 + (28 if version == 1 else 20) + 16
    c, s = {90: (0, 1), 180: (-1, 0), 270: (0, -1)}[degrees]
    one = 1 << 16
    data[offset:offset + 36] = struct.pack(">9i", c * one, s * one, 0, -s * one, c * one, 0, 0, 0, 1 << 30)
    path.write_bytes(bytes(data))


def render_rotation_only(folder: Path, n: int = 12, size=(240, 136), seed: int = 3) -> Path:
    """Frames of a camera that pans from a fixed point (no parallax)."""
    folder.mkdir(parents=True, exist_ok=True)
    scene = build_scene("room", seed)
    renderer = Renderer(scene)
    K = intrinsics_from_fov(*size, 62)
    c, T0 = scene.path.centre(0.5), scene.path.cam_from_world(0.5)
    for k in range(n):
        R = rotation(np.array([0, np.radians(-10 + 20 * k / (n - 1)), 0])) @ T0[:3, :3]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ c
        v = renderer.render(K, T, *size)
        cv2.imwrite(str(folder / f"{k:06d}.png"), (v.rgb[..., ::-1] * 255).astype(np.uint8))
    return folder


def render_stereo_drive(root: Path, pairs: int, width: int, height: int, seed: int, baseline: float = 0.3) -> Path:
    """Rectified stereo pairs of a rendered street in the KITTI raw layout
    (``root/drive/image_02/data/*.png`` left, ``image_03`` right: the camera moved +baseline along x)."""
    scene = build_scene("street", seed)
    renderer = Renderer(scene, threads=1)
    K = intrinsics_from_fov(width, height, 70.0)
    drive = Path(root) / "2026_01_01" / "2026_01_01_drive_0001_sync"
    for side in ("image_02", "image_03"):
        (drive / side / "data").mkdir(parents=True, exist_ok=True)
    for k in range(pairs):
        s = k / max(pairs - 1, 1)
        left = scene.path.cam_from_world(s)
        right = left.copy()
        right[0, 3] -= baseline
        for side, T in (("image_02", left), ("image_03", right)):
            rgb = renderer.render(K, T, width, height, s).rgb
            cv2.imwrite(str(drive / side / "data" / f"{k:010d}.png"),
                        cv2.cvtColor((np.clip(rgb, 0, 1) * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
    return Path(root)


def adam_losses(params, loss_fn, steps: int, lr: float = 1e-3) -> list[float]:
    """The loss of each of ``steps`` Adam steps on ``loss_fn()`` (a fixed batch)."""
    opt = torch.optim.Adam(params, lr=lr)
    losses = []
    for _ in range(steps):
        loss = loss_fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def rendered_pair_with_true_flow(scene_name: str, seed: int, frames: tuple[int, int], size=(384, 216)):
    """Two frames of a 60-frame rendered clip as uint8 grey images, frame a's depth, the flow that
    the true depth and poses give from a to b and where it is visible in b, all (H, W) numpy."""
    from cvd import geometry
    from cvd.synth.clip import SynthConfig, clip_hfov

    scene = build_scene(scene_name, seed)
    K = intrinsics_from_fov(*size, clip_hfov(SynthConfig(scene=scene_name, seed=seed)))
    renderer = Renderer(scene)
    views = [renderer.render(K, scene.path.cam_from_world(k / 59), *size, k / 59) for k in frames]
    grey = [cv2.cvtColor(np.round(v.rgb * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY) for v in views]
    t = lambda x: torch.from_numpy(np.asarray(x, np.float64))[None]
    truth, _, visible = geometry.rigid_flow(t(views[0].depth), t(views[1].depth), t(K), t(K), geometry.relative_pose(
        *(t(scene.path.cam_from_world(k / 59)) for k in frames)))
    return grey[0], grey[1], views[0].depth, truth[0].numpy(), visible[0].numpy()
