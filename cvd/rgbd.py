"""Real RGB-D sequences (sensor depth + camera poses) as ground truth for ``cvd eval`` and
``cvd bench --suite real``.

Two layouts are read (docs/benchmarks.md, "Real RGB-D"):

- ``frames`` (7-Scenes and its redistributions): ``rgb/NAME.*.{jpg,png}``,
  ``depth/NAME.*.png`` (16-bit, millimetres, 0 = none), ``pose/NAME.*.txt`` (4x4
  camera-to-world, metres), ``camera-intrinsics.txt`` (3x3 K of the depth camera). Files are
  matched by ``NAME``, the file name up to its first dot.
- ``tum`` (TUM RGB-D): ``rgb.txt``, ``depth.txt`` and ``groundtruth.txt`` (``t tx ty tz qx
  qy qz qw``, camera-to-world); depth 16-bit at 5000 per metre; depth and poses matched to each
  colour frame by the nearest timestamp. TUM ships no intrinsics file: pass them.

Depth from a second sensor that is not registered to the colour camera (``depth_intrinsics``
differs from ``color_intrinsics``) is resampled into the colour camera along the rays of a
shared centre and orientation; the baseline between the sensors is unknown and ignored, so
expect offsets of a few pixels at depth edges.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import CvdError
from .geometry import matrix_from_quaternion
from .result import Cameras, FrameCamera, ResultFolder, frame_name, read_image

LAYOUTS = ("auto", "frames", "tum")
DEPTH_UNITS_PER_METRE = {"frames": 1000.0, "tum": 5000.0}
INTRINSICS_FILES = ("camera-intrinsics.txt", "intrinsics.txt")
TIMESTAMP_TOLERANCE_S = 0.02  # TUM's own association tolerance
FRAMES_LAYOUT_FPS = 30.0  # the frames layout has no timestamps; 7-Scenes records at 30 fps
PLAUSIBLE_MEDIAN_DEPTH_M = (0.1, 100.0)  # a hand-held capture's median depth, for the scale check


@dataclass
class RgbdConfig:
    """How to read an RGB-D folder.

    layout: "frames", "tum" or "auto" (whichever the folder holds); depth_scale: depth file
    units per metre (None: the layout's, 1000 for ``frames``, 5000 for ``tum``); color_intrinsics:
    ``fx, fy, cx, cy`` of the colour camera (None: the depth camera's, i.e. registered depth);
    depth_intrinsics: the depth camera's (None: the folder's intrinsics file)."""

    layout: str = "auto"
    depth_scale: float | None = None
    color_intrinsics: tuple[float, float, float, float] | None = None
    depth_intrinsics: tuple[float, float, float, float] | None = None

    def validate(self) -> None:
        if self.layout not in LAYOUTS:
            raise CvdError(f"unknown RGB-D layout {self.layout!r}", hint=f"choose one of {', '.join(LAYOUTS)}")
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise CvdError(f"--depth-scale must be positive (depth units per metre), got {self.depth_scale}",
                           hint="1000 for millimetres, 5000 for TUM RGB-D, 1 for metres")


@dataclass
class RgbdSequence:
    """A read RGB-D sequence: colour frame ``k`` has ``depth[k]`` and ``world_from_cam[k]`` (4, 4)."""

    root: Path
    layout: str
    color: list[Path]
    depth: list[Path]
    world_from_cam: np.ndarray  # (N, 4, 4)
    timestamps: np.ndarray  # (N,) seconds
    K_color: np.ndarray  # (3, 3)
    K_depth: np.ndarray  # (3, 3)
    color_size: tuple[int, int]  # (W, H)
    depth_size: tuple[int, int]
    depth_scale: float  # depth file units per metre

    def __len__(self) -> int:
        return len(self.color)

    @property
    def registered(self) -> bool:
        return self.color_size == self.depth_size and np.allclose(self.K_color, self.K_depth)

    def read_depth(self, k: int) -> np.ndarray:
        """Frame ``k``'s depth in metres on the colour camera's grid, (H, W) float32, 0 = none."""
        raw = cv2.imread(str(self.depth[k]), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2:
            raise CvdError(f"cannot read depth image {self.depth[k]}", hint="depth is a single-channel 16-bit PNG")
        depth = raw.astype(np.float32) / self.depth_scale
        depth[(raw <= 0) | (raw == 65535)] = 0  # 0 and 65535: no measurement (7-Scenes writes both)
        return depth if self.registered else depth_in_color_camera(depth, self.K_depth, self.K_color, self.color_size)


def depth_in_color_camera(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray,
                          color_size: tuple[int, int]) -> np.ndarray:
    """(H_d, W_d) depth resampled (nearest) onto a (H_c, W_c) colour grid of the same centre and
    orientation: colour pixel u looks along K_color^-1 u, which the depth camera sees at
    K_depth K_color^-1 u; z is the same in both. Pixels outside the depth camera's view are 0."""
    W, H = color_size
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    map_x = K_depth[0, 0] * (u - K_color[0, 2]) / K_color[0, 0] + K_depth[0, 2]
    map_y = K_depth[1, 1] * (v - K_color[1, 2]) / K_color[1, 1] + K_depth[1, 2]
    return cv2.remap(depth, map_x.astype(np.float32), map_y.astype(np.float32), cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _K(values) -> np.ndarray:
    fx, fy, cx, cy = values
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float)


def _read_intrinsics_file(root: Path) -> np.ndarray | None:
    path = next((root / n for n in INTRINSICS_FILES if (root / n).is_file()), None)
    if path is None:
        return None
    try:
        values = np.loadtxt(path, dtype=float).ravel()
    except ValueError as exc:
        raise CvdError(f"cannot read {path}: {exc}", hint="write the 3x3 K, or one line fx fy cx cy")
    if values.size == 9:
        return values.reshape(3, 3)
    if values.size == 4:
        return _K(values)
    raise CvdError(f"{path} holds {values.size} numbers", hint="write the 3x3 K, or one line fx fy cx cy")


def looks_like_rgbd(root: Path) -> bool:
    """Whether a folder holds one of the RGB-D layouts (not whether it is complete)."""
    try:
        detect_layout(Path(root))
    except CvdError:
        return False
    return True


def detect_layout(root: Path) -> str:
    if (root / "rgb.txt").is_file() and (root / "depth.txt").is_file():
        return "tum"
    if (root / "rgb").is_dir() and (root / "depth").is_dir():
        return "frames"
    raise CvdError(f"{root} is not an RGB-D folder in a known layout",
                   hint="expected rgb/, depth/, pose/ and camera-intrinsics.txt (7-Scenes), "
                        "or rgb.txt, depth.txt and groundtruth.txt (TUM RGB-D); see docs/benchmarks.md")


def _stem(path: Path) -> str:
    return path.name.split(".")[0]


def _by_stem(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    files = sorted(p for p in folder.glob("*") if p.suffix.lower() in suffixes) if folder.is_dir() else []
    return {_stem(p): p for p in files}


def _missing(what: str, names: list[str], total: int, root: Path, hint: str) -> CvdError:
    shown = ", ".join(names[:3]) + (" ..." if len(names) > 3 else "")
    return CvdError(f"{root}: {len(names)} of {total} colour frames have no {what} ({shown})", hint=hint)


def _read_frames_layout(root: Path) -> tuple[list[Path], list[Path], np.ndarray, np.ndarray]:
    color = _by_stem(root / "rgb", (".jpg", ".jpeg", ".png"))
    depth = _by_stem(root / "depth", (".png",))
    poses = _by_stem(root / "pose", (".txt",))
    names = sorted(color)
    if len(names) < 2:
        raise CvdError(f"{root / 'rgb'} holds {len(names)} colour images", hint="an RGB-D sequence needs at least 2 frames")
    for what, found in (("depth image", depth), ("pose file", poses)):
        lost = [n for n in names if n not in found]
        if lost:
            raise _missing(what, lost, len(names), root,
                           hint=f"every rgb/NAME.* needs a matching {what} in {'depth' if 'depth' in what else 'pose'}/; "
                                "evaluate a range of frames that has them (--gt-frames) or copy the complete part")
    world_from_cam = []
    for n in names:
        try:
            T = np.loadtxt(poses[n], dtype=float)
        except ValueError as exc:
            raise CvdError(f"cannot read pose {poses[n]}: {exc}", hint="a pose file holds a 4x4 camera-to-world matrix")
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise CvdError(f"pose {poses[n]} is not a finite 4x4 matrix", hint="a pose file holds a 4x4 camera-to-world matrix")
        world_from_cam.append(T)
    return [color[n] for n in names], [depth[n] for n in names], np.stack(world_from_cam), np.arange(len(names)) / FRAMES_LAYOUT_FPS


def _tum_list(path: Path, columns: int) -> list[list[str]]:
    if not path.is_file():
        raise CvdError(f"{path} not found", hint="a TUM RGB-D folder holds rgb.txt, depth.txt and groundtruth.txt")
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    bad = [r for r in rows if len(r) < columns]
    if bad:
        raise CvdError(f"{path}: a line has {len(bad[0])} fields, expected {columns}", hint="see the TUM RGB-D file formats")
    return rows


def _nearest(times: np.ndarray, t: float) -> int | None:
    k = int(np.argmin(np.abs(times - t)))
    return k if abs(times[k] - t) <= TIMESTAMP_TOLERANCE_S else None


def _read_tum_layout(root: Path) -> tuple[list[Path], list[Path], np.ndarray, np.ndarray]:
    rgb, depth = _tum_list(root / "rgb.txt", 2), _tum_list(root / "depth.txt", 2)
    gt = np.array(_tum_list(root / "groundtruth.txt", 8), dtype=object)
    depth_t = np.array([float(r[0]) for r in depth])
    pose_t = np.array([float(r[0]) for r in gt]) if len(gt) else np.zeros(0)
    color, depths, poses, times, lost_depth, lost_pose = [], [], [], [], [], []
    for t_text, name in rgb:
        t = float(t_text)
        d = _nearest(depth_t, t) if len(depth_t) else None
        p = _nearest(pose_t, t) if len(pose_t) else None
        if d is None:
            lost_depth.append(name)
        if p is None:
            lost_pose.append(name)
        if d is None or p is None:
            continue
        tx, ty, tz, qx, qy, qz, qw = (float(v) for v in gt[p][1:8])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = matrix_from_quaternion(np.array([qw, qx, qy, qz])), (tx, ty, tz)
        color.append(root / name)
        depths.append(root / depth[d][1])
        poses.append(T)
        times.append(t)
    hint = (f"TUM frames are matched by timestamp within {TIMESTAMP_TOLERANCE_S} s; evaluate a range of "
            "frames that has depth and ground truth (--gt-frames)")
    if lost_depth:
        raise _missing("depth image", lost_depth, len(rgb), root, hint)
    if lost_pose:
        raise _missing("ground-truth pose", lost_pose, len(rgb), root, hint)
    return color, depths, np.stack(poses), np.asarray(times) - times[0]


def _check_depth_scale(seq: RgbdSequence) -> None:
    """Refuse a depth scale under which the sequence's median depth is implausible (a wrong unit)."""
    samples = [seq.read_depth(k) for k in np.linspace(0, len(seq) - 1, min(5, len(seq))).round().astype(int)]
    values = np.concatenate([d[d > 0] for d in samples])
    if values.size == 0:
        raise CvdError(f"{seq.root}: the sampled depth images hold no measurement", hint="0 means no depth; check the files")
    median = float(np.median(values))
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
    if not lo <= median <= hi:
        raise CvdError(f"{seq.root}: with {seq.depth_scale:g} depth units per metre the median depth is {median:.3g} m",
                       hint="the depth unit is not what the layout says; pass --depth-scale UNITS_PER_METRE "
                            "(1000 for millimetres, 5000 for TUM RGB-D)")


def read_rgbd(root: Path, cfg: RgbdConfig = RgbdConfig()) -> RgbdSequence:
    """Read and check an RGB-D folder (see the module docstring); raises CvdError (exit 2) on
    missing depth or poses, colour and depth of different sizes without their intrinsics, an
    implausible depth scale."""
    cfg.validate()
    root = Path(root)
    if not root.is_dir():
        raise CvdError(f"RGB-D folder not found: {root}", hint="pass the folder that holds rgb/ and depth/ (or rgb.txt)")
    layout = detect_layout(root) if cfg.layout == "auto" else cfg.layout
    color, depth, world_from_cam, times = (_read_tum_layout if layout == "tum" else _read_frames_layout)(root)
    K_depth = _K(cfg.depth_intrinsics) if cfg.depth_intrinsics else _read_intrinsics_file(root)
    if K_depth is None and cfg.color_intrinsics is None:
        raise CvdError(f"{root} has no intrinsics file ({' or '.join(INTRINSICS_FILES)})",
                       hint="pass --color-intrinsics fx,fy,cx,cy (TUM freiburg1: 517.3,516.5,318.6,255.3)")
    K_color = _K(cfg.color_intrinsics) if cfg.color_intrinsics else K_depth
    K_depth = K_color if K_depth is None else K_depth
    first_color, first_depth = read_image(color[0]), cv2.imread(str(depth[0]), cv2.IMREAD_UNCHANGED)
    if first_depth is None:
        raise CvdError(f"cannot read depth image {depth[0]}", hint="depth is a single-channel 16-bit PNG")
    color_size, depth_size = first_color.shape[1::-1], first_depth.shape[1::-1]
    if color_size != depth_size and cfg.color_intrinsics is None:
        raise CvdError(f"{root}: colour is {color_size[0]}x{color_size[1]}, depth {depth_size[0]}x{depth_size[1]}",
                       hint="depth of another size comes from another camera: pass --color-intrinsics (and "
                            "--depth-intrinsics unless the folder's intrinsics file is the depth camera's)")
    scale = cfg.depth_scale or DEPTH_UNITS_PER_METRE[layout]
    seq = RgbdSequence(root, layout, color, depth, world_from_cam, times, K_color, K_depth,
                       tuple(color_size), tuple(depth_size), scale)
    _check_depth_scale(seq)
    return seq


def select_frames(n: int, start: int = 0, stop: int | None = None, step: int = 1) -> list[int]:
    """Indices ``start, start + step, ...`` below ``stop`` (None: the end), checked against ``n``."""
    stop = n if stop is None else stop
    if not (0 <= start < n and start < stop <= n and step >= 1):
        raise CvdError(f"frames {start}:{stop}:{step} do not fit a sequence of {n} frames",
                       hint="give START:STOP:STEP with 0 <= START < STOP <= the number of frames")
    return list(range(start, stop, step))


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation matrix nearest to a (3, 3) matrix (Frobenius norm): tracked poses such as
    7-Scenes' carry rotations whose scale is off by 1e-4, enough to break angle measurements."""
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt


def _cam_from_world(world_from_cam: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = nearest_rotation(world_from_cam[:3, :3]).T
    T[:3, 3] = -T[:3, :3] @ world_from_cam[:3, 3]
    return T


def write_ground_truth(seq: RgbdSequence, indices: list[int], dst: Path) -> ResultFolder:
    """Frames ``indices`` of a sequence as a complete metric result folder: frames/ (colour),
    depth/ (metres on the colour grid), cameras.json with ``source_index`` 0, 1, ... in order."""
    out = ResultFolder(dst)
    W, H = seq.color_size
    cams = []
    for k, i in enumerate(indices):
        rgb = read_image(seq.color[i])
        if rgb.shape[1::-1] != (W, H):
            raise CvdError(f"{seq.color[i]} is {rgb.shape[1]}x{rgb.shape[0]}, earlier frames {W}x{H}",
                           hint="every colour frame of a sequence has the same size")
        out.write_frame(frame_name(k), rgb)
        out.write_depth(frame_name(k), seq.read_depth(i))
        cams.append(FrameCamera(frame_name(k), k, float(seq.timestamps[i] - seq.timestamps[indices[0]]),
                                seq.K_color, _cam_from_world(seq.world_from_cam[i])))
    out.write_cameras(Cameras(W, H, "metric", cams))
    out.write_report({"status": "complete", "command": "rgbd ground truth", "source": str(seq.root),
                      "layout": seq.layout, "source_frames": [seq.color[i].name for i in indices],
                      "registered_depth": seq.registered, "depth_units_per_metre": seq.depth_scale})
    return out


def clip_windows(n: int, frames: int, steps: tuple[int, ...], per_step: int | None = None) -> list[tuple[int, int]]:
    """``(start, step)`` of clips of ``frames`` frames every ``step`` source frames: the
    non-overlapping windows of each step, or ``per_step`` of them spread evenly over the sequence."""
    out = []
    for step in steps:
        span = (frames - 1) * step + 1
        starts = list(range(0, n - span + 1, frames * step))
        if per_step is not None and per_step < len(starts):
            starts = [starts[k] for k in np.linspace(0, len(starts) - 1, per_step).round().astype(int)]
        out += [(s, step) for s in starts]
    if not out:
        raise CvdError(f"a sequence of {n} frames holds no clip of {frames} frames at steps {list(steps)}",
                       hint="use fewer --clip-frames or smaller --steps")
    return out

