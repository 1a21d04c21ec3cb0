"""Notebook API: a result folder as numpy arrays.

    import cvd
    clip = cvd.load("runs/clip")          # or: cvd.process(...).load()
    clip.depth.shape, clip.K[0], clip.cam_from_world[0]
    cloud = clip.to_open3d()

See docs/api.md for the fields, their shapes and conventions. Depth and images are read on first
use and kept; nothing here imports torch or Open3D until :meth:`ClipResult.to_open3d`.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np

from .errors import CvdError
from .result import Cameras, ResultFolder

FIELDS = ("depth", "valid", "K", "cam_from_world", "images", "source_index", "timestamps", "names",
          "registered", "keyframe", "width", "height", "units", "cameras", "report", "to_open3d")


class ClipResult:
    """One result folder (``cvd process``, ``cvd synth``) in memory, in frame order.

    ``depth`` (N, H, W) float32 z-depth in ``units`` (0 where there is none); ``valid`` (N, H, W)
    bool (the format has no separate mask: depth > 0); ``K`` (N, 3, 3) float64 intrinsics at the
    (W, H) of depth and images, pixel centres at integer coordinates; ``cam_from_world`` (N, 4, 4)
    float64 world-to-camera, OpenCV axes (x right, y down, z forward); ``images`` (N, H, W, 3)
    uint8 RGB; ``source_index`` (N,) int64 frame number in the input; ``timestamps`` (N,) float64
    seconds from the input's first frame; ``names`` the N file stems; ``registered`` and ``keyframe`` (N,) bool.
    """

    def __init__(self, root: Path | str):
        folder = ResultFolder(root)
        report = folder.read_report() if folder.report_path.is_file() else None
        if folder.cameras_path.is_file() and not folder.depth_dir.is_dir() and report:
            stopped = report.get("stopped_after")
            raise CvdError(f"{folder.root} has no depth yet (the run stopped after {stopped or 'an earlier stage'})",
                           hint="run cvd process on it again without --stop-after (add --resume to reuse the stages)")
        self.folder = folder.require()
        self.root = folder.root
        self.report: dict | None = report
        self.cameras: Cameras = folder.read_cameras()
        if not self.cameras.frames:
            raise CvdError(f"{folder.cameras_path} lists no frames", hint="the folder is incomplete; rerun the command that wrote it")
        frames = self.cameras.frames
        self.names: list[str] = [f.name for f in frames]
        self.K = np.stack([f.K for f in frames]).astype(np.float64)
        self.cam_from_world = np.stack([f.cam_from_world for f in frames]).astype(np.float64)
        self.source_index = np.array([f.source_index for f in frames], np.int64)
        self.timestamps = np.array([f.timestamp for f in frames], np.float64)
        self.registered = np.array([f.registered for f in frames], bool)
        self.keyframe = np.array([f.keyframe for f in frames], bool)
        self.width, self.height, self.units = self.cameras.width, self.cameras.height, self.cameras.units

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return (f"ClipResult({str(self.root)!r}: {len(self)} frames, {self.width}x{self.height}, "
                f"units {self.units!r})")

    @cached_property
    def depth(self) -> np.ndarray:
        """(N, H, W) float32 depth, 0 = invalid."""
        maps = [self.folder.read_depth(name) for name in self.names]
        self._check_size(maps, "depth map", self.folder.depth_dir)
        return np.stack(maps)

    @cached_property
    def valid(self) -> np.ndarray:
        """(N, H, W) bool: where the depth is a finite positive number."""
        return np.isfinite(self.depth) & (self.depth > 0)

    @cached_property
    def images(self) -> np.ndarray:
        """(N, H, W, 3) uint8 RGB frames at depth resolution, read on first use."""
        if not self.folder.frames_dir.is_dir():
            raise CvdError(f"{self.root} has no frames/ folder", hint="see docs/output_format.md for the layout")
        frames = [self.folder.read_frame(name) for name in self.names]
        self._check_size(frames, "frame", self.folder.frames_dir)
        return np.stack(frames)

    def _check_size(self, arrays: list[np.ndarray], what: str, folder: Path) -> None:
        for name, a in zip(self.names, arrays):
            if a.shape[:2] != (self.height, self.width):
                raise CvdError(f"{what} {folder / name} is {a.shape[1]}x{a.shape[0]}, cameras.json says "
                               f"{self.width}x{self.height}", hint="the result folder is inconsistent; rerun cvd process")

    def to_open3d(self, config=None, frames=None, normals: bool = False):
        """A coloured world-frame point cloud (Open3D) fused over ``frames`` (a range or list of frame
        indices; None: every ``config.frame_stride``-th) with :func:`cvd.export.point_cloud`
        (``config``: an :class:`cvd.export.ExportConfig`, default settings when None)."""
        from .export import ExportConfig, point_cloud

        config = config or ExportConfig()
        config.validate()
        if frames is not None:
            frames = list(frames)
            bad = [k for k in frames if not -len(self) <= k < len(self)]
            if not frames or bad:
                raise CvdError(f"frames {bad or '[]'} do not select any of the {len(self)} frames",
                               hint=f"pass indices in 0..{len(self) - 1}, e.g. range(0, {len(self)}, 2)")
        if not self.valid.any():
            raise CvdError(f"{self.root} has no valid depth", hint="every depth map is 0; rerun cvd process")
        return point_cloud(self.depth, self.images, self.cameras, config, frames, normals)


def load(result_folder: Path | str) -> ClipResult:
    """The result folder written by ``cvd process`` or ``cvd synth`` as a :class:`ClipResult`.

    Raises :class:`cvd.errors.CvdError` (exit code 2 in the CLI) for a missing or incomplete folder."""
    return ClipResult(result_folder)
