"""Stage 1: decode a video or read an image folder, pick frames, write two resolutions.

Writes ``work/frames/``: ``sfm/NAME.jpg`` (long side <= ``sfm_long_side``, never
upscaled), ``depth/NAME.png`` (long side ``depth_long_side``, aspect kept) and
``frames.json`` (source index and timestamp of every kept frame). Frames are
streamed to disk one at a time, never all held in memory.
"""

from __future__ import annotations

import bisect
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .cache import Stage, fingerprint
from .errors import CvdError, check_settings
from .progress import progress_bar
from .result import frame_name, read_json, write_json_atomic

VIDEO_SUFFIXES = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"}
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}


@dataclass
class FramesConfig:
    """Frame selection, keyframes and the two resolutions the later stages read."""

    fps: float | None = None
    """Resample the clip to this frame rate by timestamp (None: keep the clip's)."""
    max_frames: int | None = None
    """Keep at most this many frames, uniformly spaced (None: every frame)."""
    start: float | None = None
    """First second of the clip to use (None: its start)."""
    end: float | None = None
    """Last second of the clip to use (None: its end)."""
    sfm_long_side: int = 1024
    """Long side of the images given to SfM, in pixels (never upscaled)."""
    depth_long_side: int = 384
    """Long side of the depth maps, in pixels (a multiple of 64)."""
    long_clip_frames: int = 300
    """At most this many of the kept frames, spread uniformly, are keyframes: SfM, flow and
    fine-tuning run on them."""
    all_frames: bool = True
    """The kept frames that are not keyframes get their pose and depth from the keyframes around
    them (:mod:`cvd.inbetween`); False: only the keyframes are kept."""
    folder_fps: float = 30.0
    """Frame rate that gives the images of a folder their timestamps."""
    min_frames: int = 2
    """Fewer usable frames than this is an error."""
    duplicate_fraction: float = 0.002
    """A frame is a repeat of the last new one (a paused clip) when fewer than this share of its pixels at
    depth resolution differ from it by more than 4 grey levels (consecutive frames of slow, smooth motion
    change about 1 %, re-encoded repeats under 0.05 %). A repeat is never a keyframe: with ``all_frames``
    it is kept as a frame between keyframes, else dropped."""

    def validate(self) -> None:
        """Raise CvdError for settings no clip can satisfy (before any stage runs)."""
        if self.fps is not None and self.fps <= 0:
            raise CvdError(f"--fps must be positive, got {self.fps}")
        if self.max_frames is not None and self.max_frames < self.min_frames:
            raise CvdError(f"--max-frames must be at least {self.min_frames}, got {self.max_frames}")
        if self.start is not None and self.end is not None and self.end <= self.start:
            raise CvdError(f"--end ({self.end}) must be after --start ({self.start})")
        check_settings("frames", [
            ("sfm_long_side", self.sfm_long_side, self.sfm_long_side >= 64, ">= 64"),
            ("depth_long_side", self.depth_long_side, self.depth_long_side >= 64, ">= 64"),
            ("long_clip_frames", self.long_clip_frames, self.long_clip_frames >= self.min_frames, f">= {self.min_frames}"),
            ("folder_fps", self.folder_fps, self.folder_fps > 0, "> 0"),
            ("duplicate_fraction", self.duplicate_fraction, 0 <= self.duplicate_fraction < 1, "in [0, 1)"),
        ])


@dataclass
class FrameInfo:
    name: str
    source_index: int
    timestamp: float


@dataclass
class Frames:
    """What the frames stage wrote."""

    root: Path
    frames: list[FrameInfo]
    input_size: tuple[int, int]  # (W, H) after rotation
    sfm_size: tuple[int, int]
    depth_size: tuple[int, int]
    source_names: list[str]  # input file stem (folders) or zero-padded source index (videos)
    inbetween: list[FrameInfo] = field(default_factory=list)  # kept frames that are not keyframes, in time order

    def sfm_path(self, name: str) -> Path:
        return self.root / "sfm" / f"{name}.jpg"

    def depth_path(self, name: str) -> Path:
        return self.root / "depth" / f"{name}.png"

    def inbetween_path(self, name: str) -> Path:
        return self.root / "inbetween" / f"{name}.png"

    @classmethod
    def load(cls, root: Path) -> "Frames":
        d = read_json(root / "frames.json", "frames index")
        return cls(root, [FrameInfo(**f) for f in d["frames"]], tuple(d["input_size"]), tuple(d["sfm_size"]),
                   tuple(d["depth_size"]), d["source_names"], [FrameInfo(**f) for f in d.get("inbetween", [])])


def natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def depth_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    """Depth resolution: long side a multiple of 64 (at most ``long_side``, never
    above the input's), short side keeping the aspect ratio."""
    long_in = max(width, height)
    target = max(64, min(long_side, long_in // 64 * 64))
    scale = target / long_in
    return (target, max(8, round(height * scale))) if width >= height else (max(8, round(width * scale)), target)


def sfm_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    scale = min(1.0, long_side / max(width, height))
    return round(width * scale), round(height * scale)


def display_orientation(matrix) -> tuple[tuple[int, int], tuple[int, int]]:
    """The signed permutation (2, 2) that a video's display matrix applies to pixel coordinates.

    ``matrix``: the 9 int32 of FFmpeg's ``AV_FRAME_DATA_DISPLAYMATRIX`` (``a b u c d v tx ty w``,
    16.16 fixed point), which maps a decoded pixel (x, y) to (a x + c y, b x + d y) on screen (x
    right, y down). Returns ``((a, c), (b, d))`` snapped to the nearest of the 8 rotations and
    mirrorings by 90 degrees (phones write 0, 90, 180 or 270 degrees)."""
    a, b, _, c, d = (float(v) for v in list(matrix)[:5])
    if abs(a) + abs(d) >= abs(b) + abs(c):
        return (1 if a >= 0 else -1, 0), (0, 1 if d >= 0 else -1)
    return (0, 1 if c >= 0 else -1), (1 if b >= 0 else -1, 0)


IDENTITY = ((1, 0), (0, 1))


def orient(img: np.ndarray, orientation=IDENTITY) -> np.ndarray:
    """``img`` (H, W, ...) as shown on screen, for an orientation from :func:`display_orientation`."""
    (a, c), (b, d) = orientation
    if a == 0:  # x' = c y, y' = b x: a transpose, then the flips
        img = img.swapaxes(0, 1)
        sx, sy = c, b
    else:
        sx, sy = a, d
    return np.ascontiguousarray(img[::sy, ::sx])


def rotation_orientation(degrees_clockwise: float):
    """The orientation of a clip shown ``degrees_clockwise`` (a multiple of 90) turned, as the old
    ``rotate`` metadata tag gives it."""
    k = round(degrees_clockwise / 90) % 4
    return [IDENTITY, ((0, -1), (1, 0)), ((-1, 0), (0, -1)), ((0, 1), (-1, 0))][k]


def _av():
    """PyAV, imported on first use (after cv2, which this module loads first), or None."""
    try:
        import av
    except ImportError:  # pragma: no cover - a declared dependency
        return None
    return av


class VideoIndex:
    """Every frame of a video's first video stream, from one pass over its packets (no decoding).

    ``pts``: presentation timestamps (stream ``time_base`` units) in presentation order, so frame i
    is the i-th frame shown; ``keyframes``: indices of the frames a decoder can start from."""

    def __init__(self, pts: list[int], keyframes: list[int], time_base):
        self.pts = pts
        self.keyframes = keyframes
        self.time_base = time_base
        self.index_of = {p: i for i, p in enumerate(pts)}

    def timestamps(self) -> np.ndarray:
        """Seconds from the first frame (variable frame rate kept)."""
        return np.array([(p - self.pts[0]) * self.time_base for p in self.pts], np.float64)

    def keyframe_before(self, index: int) -> int:
        k = bisect.bisect_right(self.keyframes, index) - 1
        return self.keyframes[k] if k >= 0 else 0

    @classmethod
    def scan(cls, container, stream) -> "VideoIndex | None":
        """None when packets lack timestamps or repeat them (frames are then counted in decode order)."""
        pts, key_pts = [], []
        for packet in container.demux(stream):
            if packet.size == 0 or packet.is_discard:
                continue
            if packet.pts is None:
                return None
            pts.append(packet.pts)
            if packet.is_keyframe:
                key_pts.append(packet.pts)
        order = sorted(pts)
        if not order or len(set(order)) != len(order):
            return None
        index = cls(order, [], stream.time_base)
        index.keyframes = sorted(index.index_of[p] for p in key_pts)
        return index


class FrameSource:
    """Frames of a video file or an image folder, in order, with timestamps.

    Videos are read with PyAV (FFmpeg): timestamps from the stream's pts * time_base (variable
    frame rate clips keep their true times), a seek to the keyframe before the first wanted frame
    (and again over long gaps) instead of decoding everything before it, and the display matrix of
    phone clips applied (portrait clips stored as landscape plus a rotation). OpenCV is the fallback
    for a file PyAV cannot open; it decodes from the start and takes ``index / fps`` as times.
    """

    def __init__(self, path: Path, folder_fps: float):
        self.path = path
        self.index: VideoIndex | None = None
        self.orientation = IDENTITY
        self.decoder = "images"
        if path.is_dir():
            files = [p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
            if not files:
                raise CvdError(f"no .jpg or .png images in folder {path}", hint="pass a video file or a folder of images")
            self.files = sorted(files, key=lambda p: natural_key(p.name))
            self.count, self.fps = len(self.files), folder_fps
        elif path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            self.files, self.count, self.fps = [path], 1, folder_fps
        elif path.is_file():
            if path.suffix.lower() not in VIDEO_SUFFIXES:
                raise CvdError(f"unsupported input {path.name}",
                               hint=f"pass a video ({', '.join(sorted(VIDEO_SUFFIXES))}), an image or a folder of images")
            self.files = None
            if not self._open_av():
                self._open_cv()
        else:
            raise CvdError(f"input not found: {path}", hint="pass a video file or a folder of images")
        self._timestamps = self.index.timestamps() if self.index is not None else np.arange(self.count) / self.fps

    # opening ------------------------------------------------------------
    def _open_av(self) -> bool:
        """Index the video with PyAV; False where PyAV cannot open or decode it."""
        av = _av()
        if av is None:
            return False
        try:
            with av.open(str(self.path)) as container:
                if not container.streams.video:
                    return False
                stream = container.streams.video[0]
                first = next(container.decode(stream), None)
                if first is None:
                    return False
                self.orientation = self._frame_orientation(av, first, stream)
                container.seek(0, stream=stream, backward=True)
                index = VideoIndex.scan(container, stream)
                if index is None:  # no usable timestamps: count the frames by decoding them
                    container.seek(0, stream=stream, backward=True)
                    count = sum(1 for _ in container.decode(stream))
                    rate = stream.average_rate or stream.guessed_rate
                    fps = float(rate) if rate else 0.0
                else:
                    count = len(index.pts)
                    t = index.timestamps()
                    rate = stream.average_rate or stream.guessed_rate
                    fps = (count - 1) / t[-1] if count > 1 and t[-1] > 0 else (float(rate) if rate else 0.0)
        except (av.FFmpegError, OSError, StopIteration):
            return False
        if count <= 0:
            return False
        self.index, self.count, self.decoder = index, count, "pyav"
        self.fps = fps if fps > 0 else 30.0
        return True

    @staticmethod
    def _frame_orientation(av, frame, stream):
        matrix = frame.side_data.get(av.sidedata.sidedata.Type.DISPLAYMATRIX) if frame.side_data else None
        if matrix is not None:
            return display_orientation(np.frombuffer(bytes(matrix), np.int32, 9))
        rotate = stream.metadata.get("rotate")  # FFmpeg before 5 exported the matrix as this tag
        try:
            return rotation_orientation(float(rotate)) if rotate else IDENTITY
        except ValueError:
            return IDENTITY

    def _open_cv(self) -> None:
        cap = cv2.VideoCapture(str(self.path))
        ok = cap.isOpened() and cap.grab()
        self.count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        if not ok:
            raise CvdError(f"cannot decode video {self.path}",
                           hint="the file is corrupt or uses a codec neither FFmpeg (PyAV) nor OpenCV can read")
        self.fps = fps if fps and fps > 0 else 30.0
        self.decoder = "opencv"
        if self.count <= 0:  # container without a frame count: count by grabbing
            cap = cv2.VideoCapture(str(self.path))
            self.count = 0
            while cap.grab():
                self.count += 1
            cap.release()

    # reading ------------------------------------------------------------
    def source_name(self, index: int) -> str:
        return self.files[index].stem if self.files is not None else f"{index:06d}"

    def timestamp(self, index: int) -> float:
        """Seconds of frame ``index`` from the first frame."""
        return float(self._timestamps[index])

    @property
    def timestamps(self) -> np.ndarray:
        return self._timestamps

    def read(self, indices: list[int]):
        """Yield (index, BGR image) for the given increasing indices."""
        if self.files is not None:
            for i in indices:
                img = cv2.imread(str(self.files[i]), cv2.IMREAD_COLOR)
                if img is None:
                    raise CvdError(f"cannot read image {self.files[i]}", hint="remove or replace the corrupt file")
                yield i, img
        elif self.decoder == "pyav":
            av = _av()
            try:
                yield from self._read_av(sorted(set(int(i) for i in indices)))
            except av.FFmpegError as exc:
                raise CvdError(f"cannot decode video {self.path}: {exc}",
                               hint="the file is damaged; --end (seconds) can stop before the damage")
        else:
            yield from self._read_cv(indices)

    def _read_av(self, wanted: list[int]):
        if not wanted:
            return
        av = _av()
        index = self.index
        with av.open(str(self.path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"  # frame threads: several frames decoded at once
            if cv2.getNumThreads() > 0:
                stream.codec_context.thread_count = cv2.getNumThreads()  # --threads limits OpenCV's pool too
            j, pos, seekable = 0, -1, index is not None
            while True:
                key = index.keyframe_before(wanted[j]) if seekable else 0
                seeked = key > pos + 1  # a whole group of frames or more to skip: seek instead of decoding it
                if seeked:
                    container.seek(index.pts[key], stream=stream, backward=True, any_frame=False)
                for frame in container.decode(stream):
                    if index is None:
                        i = pos + 1
                    else:
                        i = index.index_of.get(frame.pts if frame.pts is not None else frame.best_effort_timestamp)
                        if i is None:
                            continue
                    if seeked and i > wanted[j]:  # the seek overshot: decode from the start instead
                        container.seek(0, stream=stream, backward=True)
                        seekable, pos = False, -1
                        break
                    seeked = False
                    if i <= pos:
                        continue
                    pos = i
                    while wanted[j] < i:  # a frame the decoder never returned
                        j += 1
                        if j == len(wanted):
                            return
                    if wanted[j] == i:
                        yield i, orient(frame.to_ndarray(format="bgr24"), self.orientation)
                        j += 1
                        if j == len(wanted):
                            return
                        if seekable and index.keyframe_before(wanted[j]) > pos + 1:
                            break
                else:
                    return  # end of the stream

    def _read_cv(self, indices: list[int]):
        wanted = set(indices)
        cap = cv2.VideoCapture(str(self.path))  # honours the rotation flag of phone videos
        last = max(indices) if indices else -1
        try:
            for i in range(last + 1):
                if not cap.grab():
                    break
                if i in wanted:
                    ok, img = cap.retrieve()
                    if ok:
                        yield i, img
        finally:
            cap.release()


def select_indices(count: int, fps: float, cfg: FramesConfig, timestamps: np.ndarray | None = None) -> list[int]:
    """Indices of the frames to keep, before duplicate removal; ``timestamps``: each frame's seconds
    (None: ``index / fps``)."""
    t = np.arange(count) / fps if timestamps is None else np.asarray(timestamps, np.float64)
    keep = np.ones(count, bool)
    if cfg.start is not None:
        keep &= t >= cfg.start - 1e-9
    if cfg.end is not None:
        keep &= t <= cfg.end + 1e-9
    idx = np.nonzero(keep)[0]
    if cfg.fps:
        chosen, next_t = [], -np.inf
        for i in idx:
            if t[i] >= next_t - 1e-6:
                chosen.append(i)
                # on the 1 / fps grid from the first frame; after a stall of a variable frame rate clip
                # (a whole step without frames) the grid restarts at this frame instead of catching up
                restart = next_t == -np.inf or t[i] >= next_t + 1.0 / cfg.fps - 1e-6
                next_t = (t[i] if restart else next_t) + 1.0 / cfg.fps
        idx = np.array(chosen, int)
    if cfg.max_frames and len(idx) > cfg.max_frames:
        idx = idx[uniform_subset(len(idx), cfg.max_frames)]
    if not cfg.all_frames and len(idx) > cfg.long_clip_frames:
        idx = idx[uniform_subset(len(idx), cfg.long_clip_frames)]
    return [int(i) for i in idx]


def uniform_subset(count: int, limit: int) -> np.ndarray:
    """Positions of at most ``limit`` of ``count`` items, spread uniformly, first and last included."""
    if count <= limit:
        return np.arange(count)
    return np.unique(np.round(np.linspace(0, count - 1, limit)).astype(int))


def input_fingerprint(path: Path) -> str:
    """Identity of the input for caching: path, size and modification time of its files."""
    path = Path(path).resolve()
    files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
    return fingerprint(str(path), [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files])


def run(input_path: Path, work: Path, cfg: FramesConfig, progress: bool = True) -> tuple[Frames, str]:
    """Run (or reuse) the frames stage; returns the frames and the stage key."""
    input_path = Path(input_path)
    source = FrameSource(input_path, cfg.folder_fps)
    # the decoder is part of the key: PyAV and OpenCV differ in timestamps and (slightly) in pixels
    stage = Stage(work, "frames", cfg, inputs={"input": input_fingerprint(input_path), "decoder": source.decoder})
    return stage.run(lambda root: extract_frames(source, cfg, root, progress), Frames.load)


def extract_frames(source: FrameSource, cfg: FramesConfig, root: Path, progress: bool) -> dict:
    """Read the selected frames of ``source``, pick the keyframes, write both resolutions and ``frames.json``
    into ``root``; returns the summary."""
    (root / "sfm").mkdir()
    (root / "depth").mkdir()
    (root / "inbetween").mkdir()
    indices = select_indices(source.count, source.fps, cfg, source.timestamps)
    key_positions = set(uniform_subset(len(indices), cfg.long_clip_frames).tolist())
    kept: list[FrameInfo] = []
    inbetween: list[FrameInfo] = []
    names: list[str] = []
    sizes = None
    prev_small = None
    key_due, repeats = False, 0
    reading = progress_bar(source.read(indices), progress, total=len(indices), desc="frames", unit="frame")
    for position, (i, img) in enumerate(reading):
        h, w = img.shape[:2]
        if sizes is None:
            sizes = (w, h), sfm_size(w, h, cfg.sfm_long_side), depth_size(w, h, cfg.depth_long_side)
        elif (w, h) != sizes[0]:
            raise CvdError(f"frame {source.source_name(i)} is {w}x{h}, earlier frames are {sizes[0][0]}x{sizes[0][1]}",
                           hint="all frames of a clip must have the same size")
        small = cv2.resize(img, sizes[2], interpolation=cv2.INTER_AREA)
        grey = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).astype(np.int16)
        repeat = prev_small is not None and bool((np.abs(grey - prev_small) > 4).mean() < cfg.duplicate_fraction)
        if repeat and not cfg.all_frames:
            continue
        if not repeat:
            prev_small = grey
        key_due = key_due or position in key_positions  # a keyframe slot on a repeat passes to the next new frame
        info = FrameInfo(frame_name(len(kept) + len(inbetween)), i, round(source.timestamp(i), 6))
        if repeat or not key_due:
            cv2.imwrite(str(root / "inbetween" / f"{info.name}.png"), small)
            inbetween.append(info)
            repeats += repeat
            continue
        key_due = False
        cv2.imwrite(str(root / "sfm" / f"{info.name}.jpg"), cv2.resize(img, sizes[1], interpolation=cv2.INTER_AREA),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(root / "depth" / f"{info.name}.png"), small)
        kept.append(info)
        names.append(source.source_name(i))
    if len(kept) < cfg.min_frames:
        raise CvdError(f"only {len(kept)} usable frame(s) in {source.path}, at least {cfg.min_frames} needed",
                       hint="the clip is too short or its frames are identical")
    write_json_atomic(root / "frames.json", {
        "frames": [f.__dict__ for f in kept], "inbetween": [f.__dict__ for f in inbetween], "input_size": sizes[0], "sfm_size": sizes[1],
        "depth_size": sizes[2], "source_names": names, "source_fps": source.fps, "source_frames": source.count,
        "decoder": source.decoder,
    })
    return {"frames": len(kept), "inbetween": len(inbetween), "repeats": repeats, "selected": len(indices),
            "duplicates_dropped": len(indices) - len(kept) - len(inbetween),
            "input_size": sizes[0], "sfm_size": sizes[1], "depth_size": sizes[2]}
