"""Stage 2: structure from motion with COLMAP (pycolmap).

SIFT features with one shared camera; exhaustive matching for short clips, else
sequential matching within a sliding window (COLMAP's vocabulary-tree loop detection
needs a tree that cannot be downloaded here); global mapping (GLOMAP) with a fallback to
incremental mapping; a check that the camera does not only rotate; undistortion to a
pinhole camera at depth resolution.

The reconstruction is scaled so that the median depth of the sparse points over
all frames is 1; the prior's network units follow the same convention (median
depth of an image about 1), so fine-tuning starts near the solution.

Writes ``work/sfm/``: ``cameras.json`` (result format, units "sfm"),
``images/NAME.png`` (undistorted frames at depth resolution),
``points.npz`` (``xyz`` (P, 3); observations ``obs_frame``, ``obs_point`` (M,)).
"""

from __future__ import annotations

import cv2  # noqa: F401  -- must be imported before pycolmap: the other order crashes OpenCV's PNG writer

import pycolmap  # isort: skip

import logging
import shutil
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .cache import Stage
from .device import cpu_threads
from .errors import EXIT_RECONSTRUCTION, CvdError, check_settings
from .frames import Frames
from .geometry import fov_intrinsics, matrix_from_quaternion, quaternion_from_matrix, rescale_intrinsics
from .result import Cameras, FrameCamera, read_json, write_json_atomic

log = logging.getLogger(__name__)

MAPPERS = ("incremental", "global")
# The global mapper (GLOMAP) runs first by default: on a rendered orbit clip (seed 612) the
# incremental mapper gave 4.6 deg median rotation error and a focal length 12.5 % low, the global
# mapper 0.07 deg and 0.02 %. With known intrinsics it runs first even when "incremental" is
# asked for: with the camera held fixed, pycolmap 4.2.1's incremental mapper registered 4 of the
# 60 frames of orbit 502, the global mapper all 60 (0.04 deg).
WEAK_FOCAL = ("fov", "keep")
POSES = ("colmap", "flow", "auto")
MATCHING = ("auto", "exhaustive", "sequential")
# Sequential matching is a plain sliding window. COLMAP's quadratic overlap (pairs at gaps 2^k
# only, 297 pairs for 60 frames) made GLOMAP fail on the rendered orbit 502: 2.6 deg median
# rotation error and a focal length 15 % low, against 0.02 deg with a window of 20 (990 pairs)
# or exhaustive matching; adding the 2^k pairs to the window brought the failure back (2.4 deg).
# A window of 10 (COLMAP's default size, 545 pairs) mapped orbit 502, orbit 652, room 651 and
# street 653 as accurately as one of 20 with 4-9 s less matching, but on the forward-moving street
# 673 GLOMAP then failed: SIMPLE_RADIAL gave no model and SIMPLE_PINHOLE a focal length 41 % low
# and 7.3 deg rotation error, against 0.008 deg with a window of 20 or exhaustive matching. The
# window is 20 again (docs/notes/2026-12-15-sfm-matching.md).
CAMERA_MODELS = ("auto", "SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
# "auto" maps with SIMPLE_RADIAL, and with SIMPLE_PINHOLE only when that registers too few frames
# or its distortion is implausible: it moves an image corner by more than MAX_PLAUSIBLE_DISTORTION
# of the image diagonal (on the real dolphins clip, whose scene moves, SIMPLE_RADIAL's corner
# moved 102 px of 1101). The mean reprojection error cannot choose between the two: with the room
# 651 frames given a lens distortion of k = -0.05 (9 px at the corners), the SIMPLE_PINHOLE map's
# error was only 1.4 % higher (0.3883 against 0.3828 px) and its rotation error 4x (0.289 against
# 0.069 deg); at k = -0.02 0.3 % (0.146 against 0.091 deg). On clips without distortion
# SIMPLE_RADIAL's spurious k cost little: orbit 502 0.013 against 0.020 deg; street 653's focal
# length came out 1.6-2.3 % long against -0.75 %, at the same depth accuracy (AbsRel 0.091 and
# 0.094 against 0.094), where mapping twice cost 26 s (docs/notes/2026-12-15-sfm-camera-model.md).
AUTO_CAMERA_MODELS = ("SIMPLE_RADIAL", "SIMPLE_PINHOLE")
MAX_PLAUSIBLE_DISTORTION = 0.05
# GLOMAP's global positioning and bundle adjustment cost grows with the
# number of tracks, and by default it keeps every one. Keeping the longest tracks until each
# frame sees 600 of them (60 frames, 640x360, 2 cores) mapped the textured street 643 in 24.7 s
# instead of 85.6 s with the same poses (median rotation error 0.0068 deg both, ATE 0.015 % and
# 0.017 %); room 641 took 17.4 s instead of 47.8 s, and orbit 642 7.0 s instead of 8.0 s, with poses
# as good (docs/notes/2026-12-15-sfm-track-budget.md).
DEFAULT_TRACKS_PER_VIEW = 600


@dataclass
class SfmConfig:
    """Structure from motion with pycolmap: features, matching, mapping and the checks on the map."""

    poses: str = "colmap"
    """Where the camera poses come from: "colmap" (structure from motion), "flow" (bundle adjustment of
    tracks from the dense optical flow, started from the prior's depth, for clips no mapper explains:
    :mod:`cvd.flow_poses`) or "auto" (COLMAP, and the flow where COLMAP fails with exit code 3)."""
    camera_model: str = "auto"
    """COLMAP model of the one shared camera, or "auto": SIMPLE_RADIAL, and SIMPLE_PINHOLE too where
    that registers too few frames or its distortion is implausible for the frame (docs/pipeline.md)."""
    intrinsics: tuple[float, float, float, float] | None = None
    """Known ``fx, fy, cx, cy`` in input-frame pixels, then kept fixed, and the global mapper runs first
    (None: estimated)."""
    mapper: str = "global"
    """COLMAP mapper: "global" (GLOMAP) or "incremental"."""
    matching: str = "auto"
    """"exhaustive" (all pairs), "sequential" (each frame with the next ``overlap`` frames) or "auto"
    (exhaustive up to ``exhaustive_max_frames`` frames, else sequential)."""
    exhaustive_max_frames: int = 24
    """Clips of up to this many frames are matched exhaustively under "auto" matching; beyond it a window
    of ``overlap`` covers most pairs anyway (docs/notes/2026-12-15-sfm-matching.md)."""
    fallback_global: bool = True
    """Retry with the other mapper when fewer than ``fallback_below`` of the frames register or the
    camera path is cut (``max_path_step``)."""
    fallback_below: float = 0.9
    """Share of the frames below which the other mapper is tried (see ``fallback_global``)."""
    overlap: int = 20
    """Window of sequential matching: each frame is matched with the next this many frames."""
    max_features: int = 4096
    """SIFT features per image."""
    sift_upsample: bool = True
    """SIFT runs on the SfM images doubled in size (COLMAP's default; see _run_colmap)."""
    initial_fov: float = 65.0
    """Field of view in degrees across the image's long side that the focal length starts from, and that
    ``weak_focal`` "fov" holds where the clip does not determine it (COLMAP's own start, 1.2 x the long
    side, is 45 deg; phone video and depth cameras see 57-70 deg)."""
    min_focal_parallax: float = 6.0
    """The sparse points' triangulation angle (90th percentile, degrees) below which the focal length
    counts as not determined by the clip (see FocalCheck; 0: always trust SfM)."""
    weak_focal: str = "fov"
    """What a weakly determined focal length becomes: "fov" maps again with the focal length of
    ``initial_fov`` held fixed, "keep" keeps SfM's; both are reported."""
    mask_dir: Path | None = None
    """Masks named like the frames; black = ignore (moving objects)."""
    min_registered: float = 0.5
    """Share of the frames below which registration fails the stage (exit code 3)."""
    max_homography_inliers: float = 0.97
    """Median share of a pair's verified matches that one homography explains, at or above which the clip
    counts as rotation-only (exit code 3); measured 0.99 for a pan from one spot, 0.91 for a 24-frame room
    clip, 0.59 for the real fox capture."""
    max_interpolated_run: int = 5
    """Longest run of interior unregistered frames given interpolated poses."""
    max_pose_jump: float = 10.0
    """A frame whose camera centre is more than this many median steps off its neighbours' path is
    treated as unregistered (0: off; see :func:`pose_outliers`)."""
    max_path_step: float = 6.0
    """A step of the camera path more than this many times the steps around it is a cut between wrongly
    joined pieces of the map: the other mapper is tried; of a map still cut the longest piece is kept (the
    other frames are dropped) if it holds ``min_registered`` of the frames, else the stage stops with exit
    code 3 (0: off; see :func:`path_breaks`)."""
    tracks_per_view: int = DEFAULT_TRACKS_PER_VIEW
    """The global mapper keeps the longest tracks until each frame sees this many (0: all tracks; see
    DEFAULT_TRACKS_PER_VIEW)."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mappers, so that a rerun gives the same reconstruction (-1: a new
    one each run)."""

    def validate(self) -> None:
        """Raise CvdError for settings no clip can satisfy (before any stage runs)."""
        if self.poses not in POSES:
            raise CvdError(f"unknown poses source {self.poses!r}", hint=f"choose one of {', '.join(POSES)}")
        if self.mapper not in MAPPERS:
            raise CvdError(f"unknown mapper {self.mapper!r}", hint=f"choose one of {', '.join(MAPPERS)}")
        if self.matching not in MATCHING:
            raise CvdError(f"unknown matching {self.matching!r}", hint=f"choose one of {', '.join(MATCHING)}")
        if self.camera_model not in CAMERA_MODELS:
            raise CvdError(f"unsupported camera model {self.camera_model!r}", hint=f"choose one of {', '.join(CAMERA_MODELS)}")
        if self.seed < -1:
            raise CvdError(f"sfm.seed must be >= 0, or -1 for a new seed each run, got {self.seed}",
                           hint="the default is 0 (the same map on every run)")
        if self.tracks_per_view < 0:
            raise CvdError(f"sfm.tracks_per_view must be >= 0 (0: keep all tracks), got {self.tracks_per_view}")
        if self.mask_dir is not None and not Path(self.mask_dir).is_dir():
            raise CvdError(f"mask folder not found: {self.mask_dir}", hint="pass a folder of masks named like the frames")
        share = lambda v: 0 < v <= 1
        check_settings("sfm", [
            ("intrinsics", self.intrinsics, self.intrinsics is None or (len(self.intrinsics) == 4 and min(self.intrinsics) > 0),
             "none or four positive numbers fx, fy, cx, cy"),
            ("overlap", self.overlap, self.overlap >= 1, ">= 1"),
            ("exhaustive_max_frames", self.exhaustive_max_frames, self.exhaustive_max_frames >= 0, ">= 0"),
            ("max_features", self.max_features, self.max_features >= 64, ">= 64"),
            ("initial_fov", self.initial_fov, 10 <= self.initial_fov <= 150, "degrees in [10, 150]"),
            ("min_focal_parallax", self.min_focal_parallax, self.min_focal_parallax >= 0, ">= 0 degrees (0: always trust SfM)"),
            ("weak_focal", self.weak_focal, self.weak_focal in WEAK_FOCAL, " or ".join(WEAK_FOCAL)),
            ("min_registered", self.min_registered, share(self.min_registered), "in (0, 1]"),
            ("fallback_below", self.fallback_below, share(self.fallback_below), "in (0, 1]"),
            ("max_homography_inliers", self.max_homography_inliers, share(self.max_homography_inliers), "in (0, 1]"),
            ("max_interpolated_run", self.max_interpolated_run, self.max_interpolated_run >= 0, ">= 0"),
            ("max_pose_jump", self.max_pose_jump, self.max_pose_jump >= 0, ">= 0 (0: off)"),
            ("max_path_step", self.max_path_step, self.max_path_step >= 0, ">= 0 (0: off)"),
        ])


@dataclass
class Reconstruction:
    """What the SfM stage wrote."""

    root: Path
    cameras: Cameras
    xyz: np.ndarray  # (P, 3)
    obs_frame: np.ndarray  # (M,) index into cameras.frames
    obs_point: np.ndarray  # (M,) index into xyz
    summary: dict

    def image_path(self, name: str) -> Path:
        return self.root / "images" / f"{name}.png"

    def points_seen_by(self, frame_index: int) -> np.ndarray:
        return self.obs_point[self.obs_frame == frame_index]

    def window(self, frames: range) -> "Reconstruction":
        """The map seen from the consecutive ``frames`` only, indexed from ``frames.start``."""
        seen = (self.obs_frame >= frames.start) & (self.obs_frame < frames.stop)
        cams = Cameras(self.cameras.width, self.cameras.height, self.cameras.units, self.cameras.frames[frames.start:frames.stop])
        return Reconstruction(self.root, cams, self.xyz, self.obs_frame[seen] - frames.start, self.obs_point[seen], self.summary)

    @classmethod
    def load(cls, root: Path) -> "Reconstruction":
        cams = Cameras.from_json(read_json(root / "cameras.json", "SfM cameras"))
        z = np.load(root / "points.npz")
        return cls(root, cams, z["xyz"], z["obs_frame"], z["obs_point"], read_json(root / "stage.json", "stage")["summary"])


def _write_masks(frames: Frames, mask_dir: Path, out: Path) -> int:
    """Masks for COLMAP (``<image name>.png``, 0 = ignore) at SfM resolution."""
    out.mkdir(parents=True, exist_ok=True)
    found = 0
    for f, src in zip(frames.frames, frames.source_names):
        path = next((p for p in (mask_dir / f"{src}.png", mask_dir / f"{src}.jpg", mask_dir / f"{f.name}.png") if p.is_file()), None)
        if path is None:
            continue
        m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise CvdError(f"cannot read mask {path}", hint="masks are 8-bit images, black = ignore")
        m = cv2.resize(m, frames.sfm_size, interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(out / f"{f.name}.jpg.png"), np.where(m > 127, 255, 0).astype(np.uint8))
        found += 1
    if found == 0:
        raise CvdError(f"no mask in {mask_dir} matches a frame", hint="name masks like the input frames, e.g. 000000.png")
    return found


def _camera_to_opencv(camera) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP camera -> (K in our pixel-centre convention, OpenCV distortion (5,))."""
    p = np.asarray(camera.params, float)
    model = camera.model.name
    dist = np.zeros(5)
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        fx = fy = f
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
    elif model == "SIMPLE_RADIAL":
        f, cx, cy, dist[0] = p
        fx = fy = f
    elif model == "RADIAL":
        f, cx, cy, dist[0], dist[1] = p
        fx = fy = f
    elif model == "OPENCV":
        fx, fy, cx, cy, dist[0], dist[1], dist[2], dist[3] = p
    else:
        raise CvdError(f"camera model {model} is not supported for undistortion", hint="use --camera-model SIMPLE_RADIAL")
    return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]]), dist


def undistorter(K: np.ndarray, dist: np.ndarray, size: tuple[int, int]):
    """A function from a (H, W, 3) image at ``size`` (W, H) to the undistorted image with the same
    ``K`` (OpenCV distortion ``dist`` (5,); all zero: the image itself)."""
    if not np.any(dist):
        return lambda img: img
    map1, map2 = cv2.initUndistortRectifyMap(K, np.asarray(dist, float), None, K, size, cv2.CV_32FC1)
    return lambda img: cv2.remap(img, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, w: float) -> np.ndarray:
    """cam_from_world between two poses: rotation slerp, camera-centre lerp, ``w`` in [0, 1]."""
    q0, q1 = quaternion_from_matrix(T0[:3, :3]), quaternion_from_matrix(T1[:3, :3])
    if q0 @ q1 < 0:
        q1 = -q1
    dot = np.clip(q0 @ q1, -1, 1)
    theta = np.arccos(dot)
    q = q0 if theta < 1e-9 else (np.sin((1 - w) * theta) * q0 + np.sin(w * theta) * q1) / np.sin(theta)
    R = matrix_from_quaternion(q)
    c = (1 - w) * (-T0[:3, :3].T @ T0[:3, 3]) + w * (-T1[:3, :3].T @ T1[:3, 3])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ c
    return T


def pose_outliers(poses: list[np.ndarray | None], factor: float, max_share: float = 0.1) -> list[int]:
    """Frames registered far off the path: repeatedly, the frame whose camera centre lies farthest
    from the line between its registered neighbours' centres, while that is more than ``factor``
    median steps (a hand-held path is smooth at the frame rate; a frame the mapper put in the
    wrong place is not). More than ``max_share`` of the frames off the path means the path is
    irregular as a whole, not a few misplaced frames: then none is returned."""
    known = [k for k, p in enumerate(poses) if p is not None]
    if factor <= 0:
        return []
    n_registered = len(known)
    centre = {k: -poses[k][:3, :3].T @ poses[k][:3, 3] for k in known}
    out = []
    while len(known) >= 5:
        step = np.median([np.linalg.norm(centre[b] - centre[a]) / (b - a) for a, b in zip(known[:-1], known[1:])])
        off = [np.linalg.norm(centre[k] - (centre[a] + (centre[b] - centre[a]) * (k - a) / (b - a))) / (b - a)
               for a, k, b in zip(known[:-2], known[1:-1], known[2:])]
        worst = int(np.argmax(off))
        if off[worst] <= factor * step:
            break
        out.append(known[worst + 1])
        known.pop(worst + 1)
    return sorted(out) if len(out) <= max_share * n_registered else []


def path_breaks(poses: list[np.ndarray | None], source_index: list[int], factor: float,
                window: int = 5) -> list[int]:
    """Frames the camera path jumps to: registered frame ``k`` whose camera centre's step from the
    previous registered frame, per source frame, is more than ``factor`` times the median of the
    ``window`` steps on either side (or of a quarter of the clip's median step, if larger, so that
    a camera at rest does not make its next step a break). A mapper that joins pieces of a clip
    with a wrong relative translation leaves steps of 15-20x there; the hand-held paths measured
    stay under 4x (docs/notes/2026-12-22-pose-check.md)."""
    known = [k for k, p in enumerate(poses) if p is not None]
    if factor <= 0 or len(known) < 4:
        return []
    centres = np.array([-poses[k][:3, :3].T @ poses[k][:3, 3] for k in known])
    frames_apart = np.maximum(np.diff([source_index[k] for k in known]), 1)
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1) / frames_apart
    floor = 0.25 * float(np.median(steps))
    if floor <= 0:
        return []
    around = lambda s: np.r_[steps[max(0, s - window):s], steps[s + 1:s + 1 + window]]
    return [known[s + 1] for s in range(len(steps)) if steps[s] > factor * max(float(np.median(around(s))), floor)]


def off_the_longest_piece(poses: list[np.ndarray | None], breaks: list[int]) -> list[int]:
    """Registered frames outside the path's longest piece between ``breaks`` (the frames
    :func:`path_breaks` returns; of equal pieces, the first is kept)."""
    known = [k for k, p in enumerate(poses) if p is not None]
    if not breaks:
        return []
    bounds = [known[0], *breaks, known[-1] + 1]
    pieces = [[k for k in known if a <= k < b] for a, b in zip(bounds[:-1], bounds[1:])]
    longest = set(max(pieces, key=len))
    return [k for k in known if k not in longest]


def fill_unregistered(poses: list[np.ndarray | None], max_run: int) -> tuple[list[np.ndarray | None], list[bool]]:
    """Interpolate interior runs of missing poses no longer than ``max_run``.

    Returns the poses (None where still missing) and a per-frame flag of which were interpolated.
    """
    out, interpolated = list(poses), [False] * len(poses)
    known = [k for k, p in enumerate(poses) if p is not None]
    for a, b in zip(known[:-1], known[1:]):
        if 1 < b - a <= max_run + 1:
            for k in range(a + 1, b):
                out[k] = interpolate_pose(poses[a], poses[b], (k - a) / (b - a))
                interpolated[k] = True
    return out, interpolated


def frame_poses(rec, frames: Frames) -> list[np.ndarray | None]:
    """(4, 4) cam_from_world of each of ``frames`` in a pycolmap map, None where unregistered."""
    by_name = {img.name: img for img in rec.images.values() if img.has_pose}
    return [np.vstack([by_name[n].cam_from_world().matrix(), [0, 0, 0, 1]]) if n in by_name else None
            for n in (f"{f.name}.jpg" for f in frames.frames)]


def map_path_breaks(rec, frames: Frames, cfg: SfmConfig) -> list[int]:
    """:func:`path_breaks` of a pycolmap map once its :func:`pose_outliers` are left out."""
    poses = frame_poses(rec, frames)
    for k in pose_outliers(poses, cfg.max_pose_jump):
        poses[k] = None
    return path_breaks(poses, [f.source_index for f in frames.frames], cfg.max_path_step)


def _map(cfg: SfmConfig, mapper: str, db: Path, images: Path, out: Path, fixed_intrinsics: bool, threads: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    if mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        # one thread, so that a rerun gives the same map: with two threads, three runs on demo2.mp4
        # registered 2, 7 and 7 of its 16 frames; with one, 2 in each of ten runs. It costs time: room
        # 701 maps in 113 s instead of 78 s (docs/notes/2026-12-17-repeatable-sfm.md)
        opts.num_threads = 1
        opts.random_seed = opts.mapper.random_seed = cfg.seed
        # global bundle adjustment less often (every 25 % growth instead of 10 %) and with fewer
        # refinements; one model only (the largest is kept anyway)
        opts.ba_global_frames_ratio = opts.ba_global_points_ratio = 1.25
        opts.ba_global_max_refinements = 2
        opts.multiple_models = False
        if fixed_intrinsics:
            opts.ba_refine_focal_length = False
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
            # image registration would otherwise refine the shared camera
            opts.mapper.abs_pose_refine_focal_length = False
            opts.mapper.abs_pose_refine_extra_params = False
        return pycolmap.incremental_mapping(db, images, out, opts)
    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = threads
    opts.random_seed = opts.mapper.random_seed = cfg.seed
    if cfg.tracks_per_view > 0:
        opts.mapper.track_required_tracks_per_view = cfg.tracks_per_view
    if fixed_intrinsics:
        opts.mapper.bundle_adjustment.refine_focal_length = False
        opts.mapper.bundle_adjustment.refine_extra_params = False
    return pycolmap.global_mapping(db, images, out, opts)


def _reader_options(frames: Frames, cfg: SfmConfig, root: Path):
    """How COLMAP reads the images: the first camera model, the starting or known intrinsics, masks."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = _camera_models(cfg)[0]
    reader.default_focal_length_factor = 0.5 / np.tan(np.radians(cfg.initial_fov) / 2)
    if cfg.intrinsics is not None:
        reader.camera_params = ",".join(str(v) for v in _colmap_pinhole(cfg.intrinsics, frames))
    if cfg.mask_dir is not None:
        _write_masks(frames, Path(cfg.mask_dir), root / "masks")
        reader.mask_path = str(root / "masks")
    return reader


def _camera_models(cfg: SfmConfig) -> tuple[str, ...]:
    if cfg.intrinsics is not None:
        return ("PINHOLE",)
    return AUTO_CAMERA_MODELS if cfg.camera_model == "auto" else (cfg.camera_model,)


def _colmap_pinhole(intrinsics, frames: Frames) -> tuple[float, float, float, float]:
    """``fx, fy, cx, cy`` in input-frame pixels -> COLMAP's PINHOLE parameters at SfM resolution."""
    K_in = np.array([[intrinsics[0], 0, intrinsics[2]], [0, intrinsics[1], intrinsics[3]], [0, 0, 1]])
    K_s = rescale_intrinsics(K_in, frames.input_size, frames.sfm_size)
    return K_s[0, 0], K_s[1, 1], K_s[0, 2] + 0.5, K_s[1, 2] + 0.5


def _extract_and_match(frames: Frames, cfg: SfmConfig, db: Path, reader, threads: int) -> None:
    images = frames.root / "sfm"
    names = [f"{f.name}.jpg" for f in frames.frames]
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.sift.max_num_features = cfg.max_features
    # COLMAP's first octave -1 doubles the image. Without it (sift_upsample = false) SfM took about
    # half the time on the rendered 640x360 clips with depth as accurate, but on the real fox
    # capture GLOMAP then registered some frames wrongly (docs/notes/2026-12-21-sift-doubling.md)
    extraction.sift.first_octave = -1 if cfg.sift_upsample else 0
    # the images enter the database in frame order first: parallel extraction would number them in
    # the order its threads finish, and the mappers' results depend on that numbering
    pycolmap.Database.open(db).close()  # creates it
    pycolmap.import_images(db, images, camera_mode=pycolmap.CameraMode.SINGLE, image_names=names, options=reader)
    pycolmap.extract_features(db, images, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = cfg.seed
    if cfg.matching == "exhaustive" or (cfg.matching == "auto" and len(names) <= cfg.exhaustive_max_frames):
        pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = cfg.overlap
        pairing.quadratic_overlap = False  # see MATCHING
        pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)


def _map_models(frames: Frames, cfg: SfmConfig, db: Path, root: Path, threads: int, models: tuple[str, ...],
                fixed: bool, tried: dict) -> tuple[object, str]:
    """Each camera model with the mappers in turn until one registers enough frames with a
    plausible camera; returns the best (model, mapper) and records every try in ``tried``."""
    images = frames.root / "sfm"
    best, best_mapper, best_score = None, cfg.mapper, None
    enough = int(np.ceil(cfg.fallback_below * len(frames.frames)))
    first = "global" if fixed else cfg.mapper  # see the note at MAPPERS
    order = [first] + ([m for m in MAPPERS if m != first] if cfg.fallback_global else [])
    for k, model in enumerate(models):
        if k:
            log.info("sfm: mapping again with camera model %s (too few frames registered, or an implausible distortion)",
                     model)
            set_camera_model(db, model)
        for m, mapper in enumerate(order):
            if m:
                log.info("sfm: the %s mapper registered %d of %d frames%s; trying the %s mapper", order[m - 1], n,
                         len(frames.frames), " with a cut camera path" if breaks else "", mapper)
            t0 = time.perf_counter()
            recs = _map(cfg, mapper, db, images, root / f"sparse_{model}_{mapper}_{len(tried)}", fixed, threads)
            rec = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
            n = rec.num_reg_images() if rec is not None else 0
            error = float(rec.compute_mean_reprojection_error()) if n else float("inf")
            camera = next(iter(rec.cameras.values())) if n else None
            plausible = camera is not None and plausible_distortion(camera)
            breaks = map_path_breaks(rec, frames, cfg) if n else []
            tried[f"{model}/{mapper}" + ("/fixed" if fixed else "")] = {
                "registered": n, "reprojection_error_px": round(error, 4),
                "distortion_px": round(distortion_shift_px(camera), 3) if camera else float("nan"),
                "path_breaks": [frames.frames[k].name for k in breaks],
                "seconds": round(time.perf_counter() - t0, 1)}
            # enough frames, an uncut path, a plausible camera, the lower error
            score = (min(n, enough), not breaks, plausible, -error)
            if rec is not None and (best_score is None or score > best_score):
                best, best_mapper, best_score = rec, mapper, score
            if n >= enough and not breaks:
                break
        if n >= enough and plausible and not breaks:
            break  # see AUTO_CAMERA_MODELS
    return best, best_mapper


def _run_colmap(frames: Frames, cfg: SfmConfig, root: Path, threads: int) -> tuple[object, str, dict]:
    """Features, matching, parallax check, mapping and the focal-length check; returns (model,
    mapper, diagnostics)."""
    db = root / "database.db"
    _extract_and_match(frames, cfg, db, _reader_options(frames, cfg, root), threads)
    homography_fraction = _check_parallax(db, cfg, root)
    tried = {}
    rec, mapper = _map_models(frames, cfg, db, root, threads, _camera_models(cfg), cfg.intrinsics is not None, tried)
    focal = check_focal(rec, cfg, frames) if rec is not None else None
    if focal is not None and focal.source == "field of view":
        log.info("sfm: the clip does not determine the focal length (parallax %.1f deg); mapping again with the "
                 "%.0f px of initial_fov held fixed", focal.parallax_deg, focal.px)
        set_camera_params(db, "PINHOLE", _colmap_pinhole(focal.intrinsics, frames))
        fixed, fixed_mapper = _map_models(frames, cfg, db, root, threads, ("PINHOLE",), True, tried)
        if fixed is not None and fixed.num_reg_images() >= rec.num_reg_images():
            rec, mapper = fixed, fixed_mapper
        else:  # the guess explains fewer frames: keep SfM's camera (still reported as not determined)
            focal = replace(focal, source="sfm", px=focal.sfm_px, intrinsics=None)
    diagnostics = {"mappers_tried": tried, "homography_inlier_median": homography_fraction}
    if focal is not None:
        diagnostics["focal"] = asdict(focal)
    return rec, mapper, diagnostics


def distortion_shift_px(camera) -> float:
    """Largest distance in pixels between an image corner and where the camera's pinhole part
    (its calibration matrix alone) would put the same ray: how much its lens distortion matters."""
    w, h = camera.width, camera.height
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], float)
    K = camera.calibration_matrix()
    rays = camera.cam_from_img(corners)
    pinhole = rays * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return float(np.linalg.norm(pinhole - corners, axis=1).max())


def plausible_distortion(camera) -> bool:
    """Whether the camera's lens distortion moves no image corner by more than
    MAX_PLAUSIBLE_DISTORTION of the image diagonal (see AUTO_CAMERA_MODELS)."""
    return distortion_shift_px(camera) <= MAX_PLAUSIBLE_DISTORTION * np.hypot(camera.width, camera.height)


@dataclass
class FocalCheck:
    """Whether the clip pins down the focal length (docs/notes/2026-12-22-real-rgbd-focal.md).

    A focal length that is off is absorbed by depth and motion when the rays to each point meet
    at small angles, so SfM keeps about the focal length it started from: ``parallax_deg`` is the
    90th percentile over the sparse points of the largest angle between the rays that see them.
    Below ``SfmConfig.min_focal_parallax`` the focal length counts as not determined, and with
    ``SfmConfig.weak_focal = "fov"`` the map is made again with the focal length of
    ``SfmConfig.initial_fov``. Focal lengths are in input-frame pixels."""

    sfm_px: float  # what SfM found
    parallax_deg: float
    determined: bool
    source: str  # "sfm", "given" (--intrinsics) or "field of view" (the guess, after a weak SfM focal)
    px: float  # the focal length of the cameras written
    intrinsics: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy used for "field of view"


def triangulation_angles(rec) -> np.ndarray:
    """(P,) largest angle in degrees between the rays from each sparse point to its registered frames."""
    centres = {im.image_id: im.projection_center() for im in rec.images.values() if im.has_pose}
    angles = []
    for point in rec.points3D.values():
        rays = np.array([centres[e.image_id] - point.xyz for e in point.track.elements if e.image_id in centres])
        if len(rays) < 2:
            continue
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        angles.append(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1, 1))))
    return np.asarray(angles)


def check_focal(rec, cfg: SfmConfig, frames: Frames) -> FocalCheck:
    """How the map's focal length was found and whether the clip determines it (see FocalCheck)."""
    cam = next(iter(rec.cameras.values()))
    sfm_px = float(np.mean([cam.params[i] for i in cam.focal_length_idxs()])) * frames.input_size[0] / cam.width
    angles = triangulation_angles(rec)
    parallax = float(np.percentile(angles, 90)) if angles.size else 0.0
    if cfg.intrinsics is not None:
        return FocalCheck(sfm_px, round(parallax, 2), True, "given", sfm_px)
    determined = parallax >= cfg.min_focal_parallax
    if determined or cfg.weak_focal != "fov":
        return FocalCheck(sfm_px, round(parallax, 2), determined, "sfm", sfm_px)
    K = fov_intrinsics(frames.input_size, cfg.initial_fov)
    return FocalCheck(sfm_px, round(parallax, 2), False, "field of view", K[0, 0], (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


def set_camera_params(db: Path, model: str, params) -> None:
    """Give the database's one camera a model and parameters, marked as a known calibration."""
    with pycolmap.Database.open(db) as d:
        cam = d.read_camera(1)
        new = pycolmap.Camera.create_from_model_name(1, model, 1.0, cam.width, cam.height)
        new.params = list(params)
        new.has_prior_focal_length = True
        d.update_camera(new)


def set_camera_model(db: Path, model: str) -> None:
    """Give the database's one camera another model, with the same initial focal length."""
    with pycolmap.Database.open(db) as d:
        cam = d.read_camera(1)
        new = pycolmap.Camera.create_from_model_name(1, model, cam.mean_focal_length(), cam.width, cam.height)
        new.has_prior_focal_length = cam.has_prior_focal_length
        d.update_camera(new)


# The rotation-only check fits a homography to this many verified pairs at most, spread evenly
# over them: on street 713 (990 pairs) all of them took 12.8 s and gave a median inlier share of
# 0.345, 100 of them about 1.2 s and 0.350 (docs/notes/2026-12-20-sfm-time.md).
PARALLAX_CHECK_PAIRS = 100


def _check_parallax(db: Path, cfg: SfmConfig, root: Path) -> float:
    """Fail early when the camera only rotates: then one homography maps nearly all
    verified matches of every pair (within 1 px), while scenes seen with parallax
    leave many points off it. The mappers would otherwise invent translation.
    Checks ``PARALLAX_CHECK_PAIRS`` pairs at most."""
    with pycolmap.Database.open(db) as d:
        pair_ids, geometries = d.read_two_view_geometries()
        keypoints = {im.image_id: d.read_keypoints(im.image_id) for im in d.read_all_images()}
    pairs = sorted(((p, g.inlier_matches) for p, g in zip(pair_ids, geometries) if len(g.inlier_matches) >= 30),
                   key=lambda pair: pair[0])
    if len(pairs) > PARALLAX_CHECK_PAIRS:
        pairs = [pairs[k] for k in np.linspace(0, len(pairs) - 1, PARALLAX_CHECK_PAIRS).round().astype(int)]
    fractions = []
    for pair_id, m in pairs:
        i, j = pycolmap.pair_id_to_image_pair(pair_id)
        _, inliers = cv2.findHomography(keypoints[i][m[:, 0], :2], keypoints[j][m[:, 1], :2], cv2.RANSAC, 1.0)
        if inliers is not None:
            fractions.append(float(inliers.mean()))
    median = float(np.median(fractions)) if fractions else float("nan")
    if len(fractions) >= 5 and median >= cfg.max_homography_inliers:
        raise CvdError(
            f"structure from motion (sfm stage): in {len(fractions)} matched frame pairs a camera rotation alone "
            f"explains {100 * np.median(fractions):.1f} % of the matches (median), so depth cannot be triangulated",
            hint="the camera barely translates (a pan from one spot); record the clip while moving sideways, or pass "
                 f"--poses flow for rotation-only poses and the prior's depth. The work folder {root} is kept for inspection",
            code=EXIT_RECONSTRUCTION,
        )
    return median


def check_intrinsics(intrinsics, input_size: tuple[int, int]) -> None:
    """Raise CvdError (exit 2) for ``fx, fy, cx, cy`` that cannot belong to frames of
    ``input_size`` (W, H): a principal point outside the frame, or a field of view across the
    long side outside 5-170 degrees (intrinsics of another resolution, or the values swapped)."""
    if intrinsics is None:
        return
    fx, fy, cx, cy = intrinsics
    W, H = input_size
    fov = np.degrees(2 * np.arctan(0.5 * max(W, H) / max(fx, fy)))
    if not (0 < cx < W and 0 < cy < H) or not 5 <= fov <= 170:
        raise CvdError(f"--intrinsics {fx:g},{fy:g},{cx:g},{cy:g} do not fit the {W}x{H} input frames "
                       f"(principal point {cx:g},{cy:g}, a {fov:.0f} deg field of view)",
                       hint="give them in pixels of the input video or images (rescale them if they were "
                            "calibrated at another resolution), in the order fx,fy,cx,cy")


def _fail(n_reg: int, n: int, root: Path) -> CvdError:
    return CvdError(
        f"structure from motion (sfm stage) registered {n_reg} of {n} frames",
        hint="likely causes: little camera translation (the camera only rotates), too few features "
             "(texture-less or blurry frames) or mostly moving content; try a clip with sideways motion, "
             f"--mask-dir for moving objects, --intrinsics, or --poses flow (poses from the optical flow). The work "
             f"folder {root} is kept for inspection",
        code=EXIT_RECONSTRUCTION,
    )


def _cut_path(breaks: list[int], frames: Frames, tried: dict, root: Path) -> CvdError:
    where = ", ".join(f"{frames.frames[k - 1].name} -> {frames.frames[k].name}" for k in breaks)
    return CvdError(
        f"structure from motion (sfm stage) put the camera path in pieces: it jumps between frames {where} "
        f"(mappers tried: {', '.join(tried)}), and no piece holds enough of the clip's frames",
        hint="likely causes: parts of the clip that share few features (fast turns, blur); try a slower clip, "
             "--set sfm.mapper=incremental, --poses flow (poses from the optical flow), or --set sfm.max_path_step=0 "
             "to accept the map anyway. "
             f"The work folder {root} is kept for inspection",
        code=EXIT_RECONSTRUCTION,
    )


def unit_median_depth_scale(cam_from_world: np.ndarray, xyz: np.ndarray, obs_frame: np.ndarray,
                            obs_point: np.ndarray) -> float:
    """The factor that makes the median depth of the points ``xyz`` (P, 3) over all their observations
    (frame and point indices, (M,)) 1 in the cameras ``cam_from_world`` (N, 4, 4): the map's units."""
    P = cam_from_world[obs_frame]
    z = np.einsum("mj,mj->m", P[:, 2, :3], xyz[obs_point]) + P[:, 2, 3]
    return 1.0 / float(np.median(z[z > 0])) if (z > 0).any() else 1.0


def run(frames: Frames, work: Path, cfg: SfmConfig, upstream_key: str, threads: int = 0,
        poses_from_flow: Callable[[Path], dict] | None = None, inputs: dict | None = None) -> tuple[Reconstruction, str]:
    """Run (or reuse) the SfM stage on the frames stage's output; threads: 0 = all cores.
    ``poses_from_flow(root)`` writes the stage's folder from the flow (``cfg.poses`` "flow" or "auto",
    :func:`cvd.flow_poses.reconstruct`); ``inputs``: what else decides its result (the prior, the flow settings)."""
    stage = Stage(work, "sfm", cfg, upstream_key, inputs)
    check_intrinsics(cfg.intrinsics, frames.input_size)
    if cfg.poses != "colmap" and poses_from_flow is None:
        raise ValueError(f"sfm.poses {cfg.poses!r} needs poses_from_flow")

    def compute(root: Path) -> dict:
        if cfg.poses == "flow":
            return poses_from_flow(root)
        try:
            return reconstruct(frames, cfg, root, threads)
        except CvdError as exc:
            if cfg.poses != "auto" or exc.code != EXIT_RECONSTRUCTION:
                raise
            log.warning("sfm: COLMAP failed (%s); the poses come from the optical flow", exc.message)
            shutil.rmtree(root)
            root.mkdir()
            return {**poses_from_flow(root), "colmap_failure": exc.message}

    return stage.run(compute, Reconstruction.load)


@contextmanager
def quiet_colmap():
    """COLMAP's errors only, while the block runs. Its INFO lines run to thousands per clip, and its one
    warning per run ("less than 50 % of cameras have prior focal lengths") is the normal case without
    --intrinsics; the stage reports what matters (registered frames, reprojection error, camera model)."""
    logging.getLogger("pycolmap").setLevel(logging.WARNING)
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def reconstruct(frames: Frames, cfg: SfmConfig, root: Path, threads: int) -> dict:
    """Map the frames with COLMAP and write the reconstruction into ``root``; returns the summary."""
    with quiet_colmap():
        # a count, not COLMAP's -1: with -1 it warns about SIFT memory per thread, which frames this small do not need
        rec, mapper, diagnostics = _run_colmap(frames, cfg, root, cpu_threads(threads))
    n = len(frames.frames)
    n_reg = rec.num_reg_images() if rec is not None else 0
    if n_reg < max(2, cfg.min_registered * n):
        raise _fail(n_reg, n, root)

    cam = next(iter(rec.cameras.values()))
    K_sfm, dist = _camera_to_opencv(cam)
    K_d = rescale_intrinsics(K_sfm, (cam.width, cam.height), frames.depth_size)
    by_name = {img.name: img for img in rec.images.values() if img.has_pose}
    poses = frame_poses(rec, frames)
    outliers = pose_outliers(poses, cfg.max_pose_jump)
    for k in outliers:  # treated as unregistered: interpolated, and their observations left out
        poses[k] = None
        del by_name[f"{frames.frames[k].name}.jpg"]
    breaks = path_breaks(poses, [f.source_index for f in frames.frames], cfg.max_path_step)
    cut_off = off_the_longest_piece(poses, breaks)
    if sum(p is not None for p in poses) - len(cut_off) < max(2, cfg.min_registered * n):
        raise _cut_path(breaks, frames, diagnostics["mappers_tried"], root)
    if cut_off:
        log.info("sfm: the camera path is cut; kept its longest piece and dropped %d frame(s)", len(cut_off))
    for k in cut_off:  # dropped: the map put them in another piece, wrongly joined to this one
        poses[k] = None
        del by_name[f"{frames.frames[k].name}.jpg"]
    poses, interpolated = fill_unregistered(poses, cfg.max_interpolated_run)

    keep = [k for k, p in enumerate(poses) if p is not None]
    index_of = {by_name[f"{frames.frames[k].name}.jpg"].image_id: new for new, k in enumerate(keep)
                if f"{frames.frames[k].name}.jpg" in by_name}
    xyz, obs_f, obs_p = [], [], []
    for pid, p in rec.points3D.items():
        frames_seen = [index_of[e.image_id] for e in p.track.elements if e.image_id in index_of]
        if len(frames_seen) < 2:
            continue
        for fi in set(frames_seen):
            obs_f.append(fi)
            obs_p.append(len(xyz))
        xyz.append(p.xyz)
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    obs_f, obs_p = np.asarray(obs_f, np.int64), np.asarray(obs_p, np.int64)

    P = np.stack([poses[k] for k in keep])
    scale = unit_median_depth_scale(P, xyz, obs_f, obs_p)
    xyz *= scale
    P[:, :3, 3] *= scale

    (root / "images").mkdir()
    W, H = frames.depth_size
    undistort = undistorter(K_d, dist, (W, H))
    out_frames = []
    for new, k in enumerate(keep):
        f = frames.frames[k]
        cv2.imwrite(str(root / "images" / f"{f.name}.png"), undistort(cv2.imread(str(frames.depth_path(f.name)), cv2.IMREAD_COLOR)))
        out_frames.append(FrameCamera(f.name, f.source_index, f.timestamp, K_d, P[new], not interpolated[k]))
    cameras = Cameras(W, H, "sfm", out_frames)
    write_json_atomic(root / "cameras.json", cameras.to_json())
    np.savez(root / "points.npz", xyz=xyz, obs_frame=obs_f, obs_point=obs_p)
    for p in root.glob("sparse_*"):
        shutil.rmtree(p)
    (root / "database.db").unlink(missing_ok=True)
    return {
        "mapper": mapper, **diagnostics, "frames": n, "registered": n_reg,
        "interpolated": int(sum(interpolated)), "pose_outliers": len(outliers), "dropped": n - len(keep), "points": int(len(xyz)),
        "path_breaks": [frames.frames[k].name for k in breaks], "cut_off": [frames.frames[k].name for k in cut_off],
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "camera_model": cam.model.name, "camera_params": [float(v) for v in cam.params], "scale_to_unit_median_depth": scale,
        "distortion": [float(v) for v in dist],
    }
