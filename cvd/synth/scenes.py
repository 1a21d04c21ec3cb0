"""Textured scenes made of boxes, quads, spheres and cylinders, plus their camera paths.

Three kinds, each random for a seed: ``room`` (seen from inside), ``orbit``
(an object on a table, the camera circles it) and ``street`` (forward motion
between buildings, far background).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from .camera import HandheldPath, rotation
from .textures import KINDS, make_texture, mip_pyramid

SCENES = ("room", "orbit", "street")


@dataclass
class Shape:
    """A triangle mesh in its local frame; ``normals`` says how shading normals are found."""

    vertices: np.ndarray  # (V, 3)
    triangles: np.ndarray  # (F, 3) int
    normals: str = "flat"  # "flat" | "sphere" | "cylinder"

    def face_normals(self) -> np.ndarray:
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def box(size) -> Shape:
    """Axis-aligned box centred at the origin."""
    m = o3d.geometry.TriangleMesh.create_box(*size)
    v = np.asarray(m.vertices) - np.asarray(size) / 2
    return Shape(v, np.asarray(m.triangles))


def quad(corner, edge_u, edge_v) -> Shape:
    """A parallelogram ``corner + a*edge_u + b*edge_v`` for a, b in [0, 1]."""
    c, u, w = (np.asarray(x, float) for x in (corner, edge_u, edge_v))
    v = np.stack([c, c + u, c + u + w, c + w])
    return Shape(v, np.array([[0, 1, 2], [0, 2, 3]]))


def sphere(radius: float) -> Shape:
    m = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=32)
    return Shape(np.asarray(m.vertices), np.asarray(m.triangles), "sphere")


def cylinder(radius: float, height: float) -> Shape:
    """Upright cylinder centred at the origin."""
    m = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=48, split=1)
    return Shape(np.asarray(m.vertices), np.asarray(m.triangles), "cylinder")


def pose(translation=(0, 0, 0), yaw: float = 0.0) -> np.ndarray:
    """(4, 4) world_from_local: rotation about world z, then translation."""
    T = np.eye(4)
    T[:3, :3] = rotation(np.array([0, 0, yaw]))
    T[:3, 3] = translation
    return T


@dataclass
class Motion:
    """Rigid motion over the clip: world_from_local(s) for s in [0, 1]."""

    start: np.ndarray  # (4, 4)
    displacement: np.ndarray  # (3,) metres over the clip
    spin: float  # radians about z over the clip

    def at(self, s: float) -> np.ndarray:
        T = self.start.copy()
        T[:3, :3] = rotation(np.array([0, 0, self.spin * s])) @ T[:3, :3]
        T[:3, 3] = T[:3, 3] + self.displacement * s
        return T


@dataclass
class SceneObject:
    shape: Shape
    texture: int
    texels_per_meter: float
    world_from_local: np.ndarray = field(default_factory=lambda: np.eye(4))
    motion: Motion | None = None
    tint: np.ndarray = field(default_factory=lambda: np.ones(3))
    texture_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def moving(self) -> bool:
        return self.motion is not None

    def pose_at(self, s: float) -> np.ndarray:
        return self.motion.at(s) if self.motion is not None else self.world_from_local


@dataclass
class Scene:
    kind: str
    objects: list[SceneObject]
    textures: list[list[np.ndarray]]  # mip pyramids
    light_dir: np.ndarray  # (3,) unit vector towards the light
    ambient: float = 0.35
    diffuse: float = 0.75
    exposure: float = 1.7
    path: HandheldPath | None = None


class _Builder:
    """Accumulates objects and textures for one random scene."""

    def __init__(self, rng: np.random.Generator, texture_size: int):
        self.rng = rng
        self.texture_size = texture_size
        self.objects: list[SceneObject] = []
        self.textures: list[list[np.ndarray]] = []

    def texture(self, kind: str | None = None) -> int:
        kind = kind or str(self.rng.choice(KINDS[:4]))
        self.textures.append(mip_pyramid(make_texture(kind, self.rng, self.texture_size)))
        return len(self.textures) - 1

    def add(self, shape: Shape, T=None, kind: str | None = None, tpm: float | None = None, motion=None):
        rng = self.rng
        obj = SceneObject(
            shape=shape,
            texture=self.texture(kind),
            texels_per_meter=tpm if tpm is not None else float(rng.uniform(120, 300)),
            world_from_local=np.eye(4) if T is None else T,
            motion=motion,
            tint=rng.uniform(0.8, 1.0, 3),
            texture_offset=rng.uniform(0, 50, 3),
        )
        self.objects.append(obj)
        return obj

    def scene(self, kind: str, path: HandheldPath) -> Scene:
        rng = self.rng
        azimuth, elevation = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(30, 60))
        light = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
        return Scene(kind, self.objects, self.textures, light,
                     ambient=float(rng.uniform(0.35, 0.5)), diffuse=float(rng.uniform(0.6, 0.8)),
                     exposure=float(rng.uniform(1.8, 2.4)), path=path)


def _room_box(b: _Builder, size, wall_kinds) -> None:
    """Six inward-seen quads: floor, ceiling and four walls of a room centred on x=y=0."""
    W, D, H = size
    x0, y0 = -W / 2, -D / 2
    b.add(quad((x0, y0, 0), (W, 0, 0), (0, D, 0)), kind="tiles", tpm=float(b.rng.uniform(100, 200)))
    b.add(quad((x0, y0, H), (W, 0, 0), (0, D, 0)), kind="plain")
    walls = [
        quad((x0, -y0, 0), (W, 0, 0), (0, 0, H)),
        quad((x0, y0, 0), (W, 0, 0), (0, 0, H)),
        quad((x0, y0, 0), (0, D, 0), (0, 0, H)),
        quad((-x0, y0, 0), (0, D, 0), (0, 0, H)),
    ]
    for wall, kind in zip(walls, wall_kinds):
        b.add(wall, kind=kind)


def _furniture(b: _Builder, xr, yr, count: int, floor_z: float = 0.0, scale: float = 1.0) -> None:
    """``count`` random boxes, spheres and cylinders standing on ``floor_z``."""
    rng = b.rng
    for _ in range(count):
        x, y = rng.uniform(*xr), rng.uniform(*yr)
        kind = rng.choice(["box", "box", "sphere", "cylinder"])
        if kind == "box":
            s = rng.uniform([0.3, 0.3, 0.3], [1.3, 0.9, 1.4]) * scale
            b.add(box(s), pose((x, y, floor_z + s[2] / 2), rng.uniform(0, np.pi)))
        elif kind == "sphere":
            r = rng.uniform(0.15, 0.45) * scale
            b.add(sphere(r), pose((x, y, floor_z + r)))
        else:
            r, h = rng.uniform(0.1, 0.3) * scale, rng.uniform(0.3, 1.2) * scale
            b.add(cylinder(r, h), pose((x, y, floor_z + h / 2)))


def build_room(b: _Builder, jerk: bool) -> HandheldPath:
    rng = b.rng
    W, D, H = rng.uniform(4.0, 6.5), rng.uniform(4.0, 6.5), rng.uniform(2.5, 3.0)
    kinds = list(rng.permutation(["noise", "stripes", "gradient", "noise"]))
    _room_box(b, (W, D, H), kinds)
    _furniture(b, (-W / 2 + 0.5, W / 2 - 0.5), (0.0, D / 2 - 0.5), int(rng.integers(4, 8)))
    x0 = rng.uniform(-W / 5, W / 5)
    y0 = -D / 2 + rng.uniform(0.8, 1.2)
    h0 = rng.uniform(1.2, 1.7)
    side = rng.choice([-1.0, 1.0])
    travel = rng.uniform(0.8, 1.4)
    start = np.array([x0 - side * travel / 2, y0, h0])
    end = start + np.array([side * travel, rng.uniform(-0.1, 0.4), rng.uniform(-0.1, 0.1)])
    mids = [start + (end - start) * t + rng.normal(0, 0.08, 3) for t in (1 / 3, 2 / 3)]
    target0 = np.array([x0 + rng.uniform(-0.5, 0.5), D / 2 - 0.3, rng.uniform(0.6, 1.1)])
    target1 = target0 + np.array([rng.uniform(-0.4, 0.4), 0, rng.uniform(-0.2, 0.2)])
    return HandheldPath.random(rng, [start, *mids, end],
                               [target0, target0 * 0.67 + target1 * 0.33, target0 * 0.33 + target1 * 0.67, target1],
                               jerk=jerk)


def build_orbit(b: _Builder, jerk: bool) -> HandheldPath:
    rng = b.rng
    _room_box(b, (rng.uniform(6, 9), rng.uniform(6, 9), 3.0), list(rng.permutation(["noise", "stripes", "gradient", "tiles"])))
    tw, td, th = rng.uniform(1.0, 1.4), rng.uniform(0.7, 1.0), rng.uniform(0.7, 0.8)
    b.add(box((tw, td, th)), pose((0, 0, th / 2)), kind="noise")
    _furniture(b, (-tw / 3, tw / 3), (-td / 3, td / 3), int(rng.integers(2, 5)), floor_z=th, scale=0.4)
    centre = np.array([0, 0, th + 0.1])
    radius, height = rng.uniform(1.2, 1.7), th + rng.uniform(0.4, 0.8)
    a0 = rng.uniform(0, 2 * np.pi)
    sweep = np.radians(rng.uniform(60, 110)) * rng.choice([-1, 1])
    ctrl = []
    for t in np.linspace(0, 1, 4):
        a = a0 + sweep * t
        r = radius + rng.uniform(-0.1, 0.1)
        ctrl.append([r * np.cos(a), r * np.sin(a), height + rng.uniform(-0.05, 0.05)])
    targets = [centre + rng.normal(0, 0.04, 3) for _ in range(4)]
    return HandheldPath.random(rng, ctrl, targets, jerk=jerk)


def build_street(b: _Builder, jerk: bool) -> HandheldPath:
    rng = b.rng
    b.add(quad((-40, -30, 0), (80, 0, 0), (0, 400, 0)), kind="noise", tpm=float(rng.uniform(60, 120)))
    road_half = rng.uniform(3.5, 5.0)
    for side in (-1, 1):
        b.add(box((2.0, 400, 0.15)), pose((side * (road_half + 1.0), 170, 0.075)), kind="tiles")
        y = -15.0
        while y < 170:
            w, d, h = rng.uniform(5, 12), rng.uniform(8, 15), rng.uniform(4, 18)
            x = side * (road_half + 2.5 + rng.uniform(0, 2) + d / 2)
            b.add(box((d, w, h)), pose((x, y + w / 2, h / 2)), tpm=float(rng.uniform(40, 120)))
            y += w + rng.uniform(0.5, 4)
        for _ in range(int(rng.integers(3, 7))):
            yy = rng.uniform(0, 60)
            if rng.random() < 0.5:
                b.add(cylinder(0.12, 4.0), pose((side * (road_half + 0.6), yy, 2.0)))
            else:
                s = rng.uniform([1.6, 3.5, 1.2], [2.0, 4.8, 1.6])
                b.add(box(s), pose((side * (road_half - 1.0), yy, s[2] / 2)))
    sky = 350.0
    for corner, eu, ev in [((-sky, sky, 0), (2 * sky, 0, 0), (0, 0, sky)),
                           ((-sky, -sky, 0), (0, 2 * sky, 0), (0, 0, sky)),
                           ((sky, -sky, 0), (0, 2 * sky, 0), (0, 0, sky)),
                           ((-sky, -sky, 0), (2 * sky, 0, 0), (0, 0, sky)),
                           ((-sky, -sky, sky), (2 * sky, 0, 0), (0, 2 * sky, 0))]:
        b.add(quad(corner, eu, ev), kind="gradient", tpm=2.0)
    x0, h0 = rng.uniform(-1.5, 1.5), rng.uniform(1.3, 1.7)
    dist = rng.uniform(4.0, 8.0)
    ctrl = [[x0 + rng.normal(0, 0.15), dist * t, h0 + rng.normal(0, 0.03)] for t in np.linspace(0, 1, 4)]
    yaw = rng.uniform(-0.15, 0.15)
    look = np.array([np.sin(yaw), np.cos(yaw), -rng.uniform(0.03, 0.08)]) * 20
    targets = [np.array(c) + look + rng.normal(0, 0.2, 3) for c in ctrl]
    return HandheldPath.random(rng, ctrl, targets, shake_m=0.01, jerk=jerk)


_BUILDERS = {"room": build_room, "orbit": build_orbit, "street": build_street}


def _add_moving_objects(b: _Builder, path: HandheldPath, count: int, street: bool) -> None:
    """Rigid objects crossing the middle of the view, each with its own motion
    (in a random direction with a vertical part, so that it leaves the epipolar lines
    of a sideways-moving camera)."""
    rng = b.rng
    T = path.cam_from_world(0.5)
    centre, forward, right = path.centre(0.5), T[2, :3], T[0, :3]
    for _ in range(count):
        dist = rng.uniform(6, 14) if street else rng.uniform(1.3, 2.5)
        p = centre + forward * dist + right * rng.uniform(-0.4, 0.4) * dist * 0.5
        size = rng.uniform(1.0, 2.0) if street else rng.uniform(0.25, 0.5)
        p[2] = max(p[2] + rng.uniform(-0.3, 0.3), size / 2 + 0.05)
        shape = box((size,) * 3) if rng.random() < 0.6 else sphere(size / 2)
        direction = rng.normal(size=3)
        direction[2] = np.sign(direction[2] or 1.0) * max(abs(direction[2]), 0.6 * np.linalg.norm(direction[:2]))
        move = direction / np.linalg.norm(direction) * rng.uniform(0.25, 0.5) * dist * 0.6
        start = p - move / 2
        start[2] += max(0.0, size / 2 + 0.05 - min(start[2], start[2] + move[2]))  # stay above the floor
        motion = Motion(start=pose(start), displacement=move, spin=float(rng.uniform(-1.5, 1.5)))
        b.add(shape, motion=motion, kind="noise")


def build_scene(kind: str, seed: int, moving_objects: int = 0, jerk: bool = False, texture_size: int = 512) -> Scene:
    """A random scene of ``kind`` with its hand-held camera path; deterministic for ``seed``."""
    if kind not in _BUILDERS:
        raise ValueError(f"unknown scene {kind!r}; choose from {SCENES}")
    b = _Builder(np.random.default_rng(seed), texture_size)
    path = _BUILDERS[kind](b, jerk)
    if moving_objects:
        _add_moving_objects(b, path, moving_objects, street=kind == "street")
    return b.scene(kind, path)
