"""``cvd synth``: render a hand-held clip with exact depth and poses into a result folder."""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import CvdError
from ..progress import progress_bar
from ..result import Cameras, FrameCamera, ResultFolder, frame_name
from .camera import intrinsics_from_fov
from .render import Renderer
from .scenes import SCENES, build_scene

BLUR_SAMPLES = 5


@dataclass
class SynthConfig:
    """What to render. ``noise`` is a Gaussian sigma in 8-bit levels; ``blur``
    averages sub-frames over one frame interval; ``exposure``: auto exposure, the
    frames' log gain is a random walk with this step per frame (0: fixed gain);
    ``hfov`` in degrees (None: drawn in [55, 70] from the seed)."""

    scene: str = "room"
    frames: int = 60
    width: int = 640
    height: int = 360
    fps: float = 30.0
    seed: int = 0
    moving_objects: int = 0
    noise: float = 0.0
    blur: bool = False
    exposure: float = 0.0
    jerk: bool = False
    hfov: float | None = None

    def validate(self) -> None:
        if self.scene not in SCENES:
            raise CvdError(f"unknown scene {self.scene!r}", hint=f"choose one of {', '.join(SCENES)}")
        if self.frames < 2:
            raise CvdError(f"--frames must be at least 2, got {self.frames}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise CvdError(f"--size {self.width}x{self.height} is out of range", hint="use e.g. 640x360")
        if self.fps <= 0 or self.noise < 0 or self.moving_objects < 0 or self.exposure < 0:
            raise CvdError("--fps must be positive, --noise, --exposure and --moving-objects non-negative")


def clip_hfov(config: SynthConfig, rng: np.random.Generator | None = None) -> float:
    """Horizontal field of view of ``config``'s camera in degrees: its own, or the first draw of
    ``rng`` (the clip's generator; by default a fresh one from the seed, as ``render_clip`` starts)."""
    if config.hfov is not None:
        return config.hfov
    return float((rng or np.random.default_rng([config.seed, 1])).uniform(55, 70))


def exposure_gains(config: SynthConfig) -> np.ndarray:
    """(frames,) gain of each frame: exp of a random walk of step ``config.exposure`` from 1, drawn
    from a generator of its own so that clips without it stay as they were."""
    steps = np.random.default_rng([config.seed, 2]).normal(0, config.exposure, config.frames)
    steps[0] = 0.0
    return np.exp(np.cumsum(steps))


def render_clip(config: SynthConfig, out: Path | str, overwrite: bool = False, progress: bool = True) -> ResultFolder:
    """Render ``config`` into ``out`` (result format plus ``video.mp4`` and, with
    moving objects, ``masks/`` where black marks moving pixels)."""
    config.validate()
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise CvdError(f"output folder {out} exists and is not empty", hint="pass --overwrite or choose another folder")
        shutil.rmtree(out)
    result = ResultFolder(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    scene = build_scene(config.scene, config.seed, config.moving_objects, config.jerk)
    rng = np.random.default_rng([config.seed, 1])  # the field of view's draw, then the noise's
    hfov = clip_hfov(config, rng)
    W, H = config.width, config.height
    K = intrinsics_from_fov(W, H, hfov)
    renderer = Renderer(scene)
    moving_ids = np.array([i for i, o in enumerate(scene.objects) if o.moving], np.int32)
    video = cv2.VideoWriter(str(out / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), config.fps, (W, H))
    if not video.isOpened():
        raise CvdError("OpenCV cannot write mp4 video here", hint="reinstall opencv-contrib-python-headless")

    gains = exposure_gains(config)
    frames = []
    try:
        for i in progress_bar(range(config.frames), progress, desc=f"synth {config.scene}", unit="frame"):
            s = i / (config.frames - 1)
            T = scene.path.cam_from_world(s)
            view = renderer.render(K, T, W, H, s)
            rgb = view.rgb
            if config.blur:
                ds = 1.0 / (config.frames - 1)
                subs = [renderer.render(K, scene.path.cam_from_world(s + o * ds), W, H, s + o * ds).rgb
                        for o in np.linspace(-0.5, 0.5, BLUR_SAMPLES) if o != 0]
                rgb = (rgb + sum(subs)) / (len(subs) + 1)
            rgb8 = rgb * (255.0 * gains[i])
            if config.noise > 0:
                rgb8 = rgb8 + rng.normal(0, config.noise, rgb8.shape)
            rgb8 = np.clip(np.round(rgb8), 0, 255).astype(np.uint8)
            name = frame_name(i)
            result.write_frame(name, rgb8)
            result.write_depth(name, view.depth)
            if len(moving_ids):
                (out / "masks").mkdir(exist_ok=True)
                static = ~np.isin(view.object_id, moving_ids)
                cv2.imwrite(str(out / "masks" / f"{name}.png"), static.astype(np.uint8) * 255)
            video.write(cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
            frames.append(FrameCamera(name, i, i / config.fps, K, T, True))
    finally:
        video.release()

    result.write_cameras(Cameras(W, H, "metric", frames))
    seconds = time.perf_counter() - t0
    result.write_report({
        "status": "complete",
        "command": "synth",
        "config": asdict(config),
        "hfov_deg": hfov,
        "moving_objects": int(len(moving_ids)),
        "seconds": round(seconds, 3),
    })
    return result
