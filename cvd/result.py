"""The result folder shared by ``cvd synth``, ``cvd process`` and ``cvd eval``.

Layout (see docs/output_format.md)::

    OUT/frames/000000.png   RGB, 8-bit, at depth resolution
    OUT/depth/000000.npy    float32 (H, W) z-depth, 0 = invalid
    OUT/cameras.json        intrinsics, OpenCV-axes cam_from_world poses
    OUT/report.json         written last, atomically; "status": "complete"
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from .errors import CvdError

UNITS = ("metric", "sfm")


@dataclass
class FrameCamera:
    """One frame's camera. ``K`` is (3, 3) with pixel centres at integer
    coordinates (OpenCV convention); ``cam_from_world`` is (4, 4)."""

    name: str
    source_index: int
    timestamp: float
    K: np.ndarray
    cam_from_world: np.ndarray
    registered: bool = True
    keyframe: bool = True  # False: a frame between keyframes (long clips), placed by cvd.inbetween

    def centre(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -R.T @ t

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "source_index": int(self.source_index),
            "timestamp": float(self.timestamp),
            "K": np.asarray(self.K, float).tolist(),
            "cam_from_world": np.asarray(self.cam_from_world, float).tolist(),
            "registered": bool(self.registered),
            "keyframe": bool(self.keyframe),
        }

    @classmethod
    def from_json(cls, d: dict) -> "FrameCamera":
        return cls(
            name=str(d["name"]),
            source_index=int(d["source_index"]),
            timestamp=float(d["timestamp"]),
            K=np.asarray(d["K"], np.float64).reshape(3, 3),
            cam_from_world=np.asarray(d["cam_from_world"], np.float64).reshape(4, 4),
            registered=bool(d.get("registered", True)),
            keyframe=bool(d.get("keyframe", True)),
        )


@dataclass
class Cameras:
    """All cameras of a clip, in frame order."""

    width: int
    height: int
    units: str
    frames: list[FrameCamera] = field(default_factory=list)

    def __post_init__(self):
        if self.units not in UNITS:
            raise ValueError(f"units must be one of {UNITS}, got {self.units!r}")

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.frames]

    def intrinsics(self) -> np.ndarray:
        """(N, 3, 3) intrinsics of all frames."""
        return np.stack([f.K for f in self.frames])

    def poses(self) -> np.ndarray:
        """(N, 4, 4) cam_from_world of all frames."""
        return np.stack([f.cam_from_world for f in self.frames])

    def to_json(self) -> dict:
        return {
            "width": int(self.width),
            "height": int(self.height),
            "units": self.units,
            "frames": [f.to_json() for f in self.frames],
        }

    @classmethod
    def from_json(cls, d: dict) -> "Cameras":
        return cls(
            width=int(d["width"]),
            height=int(d["height"]),
            units=str(d["units"]),
            frames=[FrameCamera.from_json(f) for f in d["frames"]],
        )


def frame_name(index: int) -> str:
    """File stem of the ``index``-th kept frame."""
    return f"{index:06d}"


def write_json_atomic(path: Path, data: dict | list) -> None:
    """Write JSON so that readers see either the old file or the complete new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=1, default=str)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_json(path: Path, what: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CvdError(f"{what} not found: {path}", hint="is this a folder written by cvd?")
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CvdError(f"cannot read {what} {path}: {exc}", hint="the file is corrupt; rerun the command that wrote it")


def write_image(path: Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise CvdError(f"cannot write image {path}", hint="check free disk space and permissions")


def read_image(path: Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise CvdError(f"cannot read image {path}", hint="the file is missing, corrupt or not an image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class ResultFolder:
    """Reader and writer of one result folder."""

    def __init__(self, root: Path | str):
        self.root = Path(root)

    frames_dir = property(lambda self: self.root / "frames")
    depth_dir = property(lambda self: self.root / "depth")
    cameras_path = property(lambda self: self.root / "cameras.json")
    report_path = property(lambda self: self.root / "report.json")

    # writing ------------------------------------------------------------
    def write_frame(self, name: str, rgb: np.ndarray) -> None:
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        write_image(self.frames_dir / f"{name}.png", rgb)

    def write_depth(self, name: str, depth: np.ndarray) -> None:
        self.depth_dir.mkdir(parents=True, exist_ok=True)
        depth = np.asarray(depth, np.float32)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        np.save(self.depth_dir / f"{name}.npy", depth)

    def write_cameras(self, cameras: Cameras) -> None:
        write_json_atomic(self.cameras_path, cameras.to_json())

    def write_report(self, report: dict) -> None:
        """Written last: ``status == "complete"`` marks a finished folder."""
        write_json_atomic(self.report_path, report)

    # reading ------------------------------------------------------------
    def require(self) -> "ResultFolder":
        """Raise a clear error unless this looks like a result folder."""
        if not self.root.is_dir():
            raise CvdError(f"result folder not found: {self.root}", hint="pass a folder written by cvd synth or cvd process")
        if not self.cameras_path.is_file() or not self.depth_dir.is_dir():
            raise CvdError(
                f"{self.root} is not a result folder (needs cameras.json and depth/)",
                hint="see docs/output_format.md for the layout",
            )
        return self

    def read_cameras(self) -> Cameras:
        data = read_json(self.cameras_path, "cameras.json")
        try:
            return Cameras.from_json(data)
        except (KeyError, TypeError, ValueError) as exc:
            raise CvdError(f"{self.cameras_path} does not follow the format: {exc}", hint="see docs/output_format.md")

    def read_report(self) -> dict | None:
        return read_json(self.report_path, "report.json") if self.report_path.is_file() else None

    def is_complete(self) -> bool:
        try:
            report = self.read_report()
        except CvdError:
            return False
        return bool(report) and report.get("status") == "complete"

    def read_depth(self, name: str) -> np.ndarray:
        path = self.depth_dir / f"{name}.npy"
        if not path.is_file():
            raise CvdError(f"depth map missing: {path}", hint="the folder is incomplete; rerun the command that wrote it")
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise CvdError(f"cannot read depth map {path}: {exc}", hint="the file is corrupt")
        if depth.ndim != 2:
            raise CvdError(f"depth map {path} has shape {depth.shape}, expected (H, W)", hint="see docs/output_format.md")
        return depth.astype(np.float32)

    def read_frame(self, name: str) -> np.ndarray:
        return read_image(self.frames_dir / f"{name}.png")


def copy_frames(src: ResultFolder, dst: Path, start: int, stop: int) -> ResultFolder:
    """Frames ``[start, stop)`` of a result folder -- images, depth, cameras -- as a new complete
    folder, renamed and re-indexed from 0 (e.g. to hold out the end of a clip)."""
    cams = src.read_cameras()
    out, kept = ResultFolder(dst), []
    for k, f in enumerate(cams.frames[start:stop]):
        out.write_frame(frame_name(k), src.read_frame(f.name))
        out.write_depth(frame_name(k), src.read_depth(f.name))
        kept.append(replace(f, name=frame_name(k), source_index=k))
    out.write_cameras(Cameras(cams.width, cams.height, cams.units, kept))
    out.write_report({"status": "complete", "command": "copy_frames", "source": str(src.root), "frames": [start, stop]})
    return out
