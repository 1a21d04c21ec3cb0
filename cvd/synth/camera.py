"""Phone-like intrinsics and hand-held camera paths (world z is up)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

UP = np.array([0.0, 0.0, 1.0])


def intrinsics_from_fov(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """(3, 3) pinhole K with square pixels, principal point at the image centre."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def rotation(axis_angle: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix from an axis-angle vector (Rodrigues)."""
    theta = float(np.linalg.norm(axis_angle))
    if theta < 1e-12:
        return np.eye(3)
    k = np.asarray(axis_angle) / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = UP) -> np.ndarray:
    """(4, 4) cam_from_world of a camera at ``center`` looking at ``target`` (OpenCV axes)."""
    forward = target - center
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def _bezier(points: np.ndarray, s: float) -> np.ndarray:
    """Cubic Bezier through four (3,) control points at s in [0, 1]."""
    b = np.array([(1 - s) ** 3, 3 * s * (1 - s) ** 2, 3 * s**2 * (1 - s), s**3])
    return b @ points


@dataclass
class HandheldPath:
    """A smooth path with parallax plus hand shake; ``s`` in [0, 1] spans the clip.

    centre and target follow cubic Bezier curves; shake is a sum of sinusoids
    (translation in metres, rotation in radians); an optional jerk is a short
    rotation bump centred at ``jerk_at``.
    """

    centre_ctrl: np.ndarray  # (4, 3)
    target_ctrl: np.ndarray  # (4, 3)
    shake_amp_t: np.ndarray  # (3,) metres
    shake_amp_r: np.ndarray  # (3,) radians
    shake_freq: np.ndarray  # (3, 3) cycles per clip, for (translation, rotation, phase seed)
    shake_phase: np.ndarray  # (2, 3)
    jerk_at: float | None = None
    jerk_axis_angle: np.ndarray | None = None
    jerk_width: float = 0.02

    def centre(self, s: float) -> np.ndarray:
        t = np.sin(2 * np.pi * self.shake_freq[0] * s + self.shake_phase[0])
        return _bezier(self.centre_ctrl, s) + self.shake_amp_t * t

    def cam_from_world(self, s: float) -> np.ndarray:
        c = self.centre(s)
        T = look_at(c, _bezier(self.target_ctrl, s))
        aa = self.shake_amp_r * np.sin(2 * np.pi * self.shake_freq[1] * s + self.shake_phase[1])
        if self.jerk_at is not None:
            aa = aa + self.jerk_axis_angle * np.exp(-0.5 * ((s - self.jerk_at) / self.jerk_width) ** 2)
        R = rotation(aa) @ T[:3, :3]
        T[:3, :3] = R
        T[:3, 3] = -R @ c
        return T

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        centre_ctrl: np.ndarray,
        target_ctrl: np.ndarray,
        shake_m: float = 0.004,
        shake_deg: float = 0.4,
        jerk: bool = False,
    ) -> "HandheldPath":
        return cls(
            centre_ctrl=np.asarray(centre_ctrl, float),
            target_ctrl=np.asarray(target_ctrl, float),
            shake_amp_t=shake_m * rng.uniform(0.5, 1.0, 3),
            shake_amp_r=np.radians(shake_deg) * rng.uniform(0.5, 1.0, 3),
            shake_freq=rng.uniform(1.0, 4.0, (3, 3)),
            shake_phase=rng.uniform(0, 2 * np.pi, (2, 3)),
            jerk_at=float(rng.uniform(0.3, 0.7)) if jerk else None,
            jerk_axis_angle=np.radians(rng.uniform(-4, 4, 3)) if jerk else None,
        )


def distort_radial(image: np.ndarray, K: np.ndarray, k: float, iterations: int = 20) -> np.ndarray:
    """The (H, W, C) ``image`` of pinhole camera ``K`` (3, 3) as a lens with one radial coefficient
    ``k`` records it: the ray at normalised image point u lands at u (1 + k |u|^2), COLMAP's
    SIMPLE_RADIAL model with the same focal length and principal point."""
    h, w = image.shape[:2]
    f, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    xd, yd = (xx - cx) / f, (yy - cy) / f
    u, v = xd.copy(), yd.copy()
    for _ in range(iterations):  # invert the distortion: u = x_d / (1 + k |u|^2)
        s = 1 + k * (u * u + v * v)
        u, v = xd / s, yd / s
    return cv2.remap(image, (u * f + cx).astype(np.float32), (v * f + cy).astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT)
