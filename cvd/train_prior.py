"""``cvd train-prior``: train the PyD-Net prior, resumable, with a held-out validation split.

``--data synthetic`` streams random views of random scenes from the project's own
renderer (scene kind, layout, textures, lighting, camera height, field of view,
noise and colour all vary) and supervises with a scale-invariant log-depth loss
plus multi-scale gradient matching. This makes the shipped default weights.
``--data rgbd`` and ``--data stereo`` read datasets; ``--data video`` adapts a prior
to a folder of the user's own clips without labels (Monodepth2-style self-supervision).
"""

from __future__ import annotations

import copy
import json
import multiprocessing
import os
import queue
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .device import select_device
from .errors import CvdError
from .frames import IMAGE_SUFFIXES as FRAME_SUFFIXES, VIDEO_SUFFIXES, FrameSource, natural_key
from .geometry import relative_pose, rescale_intrinsics
from .losses import (STEREO_MAX_DISPARITY, downsample_depth, gradient_matching_loss, monocular_video_losses,
                     relative_l1_loss, scale_invariant_log_loss, stereo_losses)
from .models import build_prior
from .models.base import DepthNet, disparity_to_depth
from .models.posenet import PoseNet
from .metrics import depth_metrics
from .models.weights import load_into, save_weights
from .progress import progress_bar
from .result import ResultFolder, read_image
from .synth.camera import intrinsics_from_fov, rotation
from .synth.render import Renderer
from .synth.scenes import SCENES, build_scene
from .training import load_checkpoint, save_checkpoint, warmup_cosine

# Scene seeds: clips for tests, examples and benchmarks use seeds below 100 000;
# training draws from [TRAIN_SEED_BASE, +1e8); validation uses VAL_SEED_BASE + k.
TRAIN_SEED_BASE = 10_000_000
VAL_SEED_BASE = 5_000_000
VAL_SEQUENCE_SEED, VAL_SEQUENCE_FRAMES = 1000, 10  # held-out sequence k: seed VAL_SEED_BASE + 1000 + k
VAL_SEQUENCES = 9  # sequence k shows scene kind SCENES[k % 3]
SCENE_WEIGHTS = (0.4, 0.3, 0.3)
DATA_MODES = ("synthetic", "rgbd", "stereo", "video")
POSE_SOURCES = ("network", "sfm")
VIDEO_FPS = 10.0  # videos are read at about this rate, so that neighbouring frames move enough
MAX_CLIP_FRAMES = 1000
VIDEO_SMOOTHNESS = 1e-3  # Monodepth2's weight
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SMOOTHNESS_WEIGHT, LEFT_RIGHT_WEIGHT = 0.1, 1.0  # Monodepth's weights, at every output scale
HELD_OUT = 0.1  # share of an rgbd / stereo folder kept for validation
GRADIENT_WEIGHT = 0.5


@dataclass
class TrainPriorConfig:
    prior: str = "pydnet"
    data: str = "synthetic"
    data_dir: Path | None = None
    out: Path = Path("runs/prior")
    steps: int = 4000
    batch_size: int = 8
    lr: float = 3e-4
    width: int = 320
    height: int = 192
    views_per_scene: int = 12
    val_every: int = 250
    val_views: int = 48
    checkpoint_every: int = 50
    seed: int = 0
    threads: int = 0
    poses_from: str = "network"
    hfov: float = 60.0
    frame_gap: int = 1
    keep_prior: float = 0.0
    pose_warmup: int = 100
    abs_rel_weight: float = 0.0
    scene_weights: tuple[float, float, float] = SCENE_WEIGHTS
    ema: float = 0.0
    data_workers: int = 1
    device: str = "auto"
    init: Path | None = None
    command: str = field(default="", repr=False)

    def validate(self):
        if self.width % 64 or self.height % 64:
            raise CvdError(f"training size {self.width}x{self.height} must be a multiple of 64 on both sides",
                           hint="use e.g. --size 320x192")
        if self.steps < 1 or self.batch_size < 1 or self.frame_gap < 1 or self.pose_warmup < 0:
            raise CvdError("--steps, --batch-size and --frame-gap must be positive, --pose-warmup not negative")
        if self.data not in DATA_MODES:
            raise CvdError(f"unknown --data {self.data!r}", hint=f"use one of {', '.join(DATA_MODES)}")
        if self.poses_from not in POSE_SOURCES:
            raise CvdError(f"unknown --poses-from {self.poses_from!r}", hint=f"use one of {', '.join(POSE_SOURCES)}")
        if self.keep_prior < 0 or (self.keep_prior > 0 and (self.data != "video" or self.init is None)):
            raise CvdError("--keep-prior takes a weight >= 0 and needs --data video and --weights (the prior to keep)")
        if not 0 <= self.ema < 1:
            raise CvdError(f"--ema takes a decay in [0, 1), got {self.ema}", hint="e.g. --ema 0.998 (about the last 500 steps)")
        if self.abs_rel_weight < 0 or (self.abs_rel_weight > 0 and self.data not in ("synthetic", "rgbd")):
            raise CvdError("--abs-rel-weight takes a weight >= 0 and needs depth labels (--data synthetic or rgbd)")
        if len(self.scene_weights) != len(SCENES) or min(self.scene_weights) < 0 or sum(self.scene_weights) <= 0:
            raise CvdError(f"--scene-weights takes {len(SCENES)} weights >= 0 ({', '.join(SCENES)}) that are not all 0, "
                           f"got {','.join(map(str, self.scene_weights))}", hint="e.g. --scene-weights 0.4,0.3,0.3")
        if self.data != "synthetic" and self.data_dir is None:
            raise CvdError(f"--data {self.data} needs a folder", hint=f"cvd train-prior --data {self.data} DIR ...")


def augment_colour(images: list[np.ndarray], rng: np.random.Generator) -> list[np.ndarray]:
    """The same random channel order, gain, gamma, contrast and noise level for each (H, W, 3) [0, 1] image."""
    perm = rng.permutation(3) if rng.random() < 0.3 else np.arange(3)
    gain, gamma, contrast, sigma = rng.uniform(0.7, 1.3), rng.uniform(0.8, 1.25), rng.uniform(0.8, 1.2), rng.uniform(0, 4) / 255
    out = []
    for rgb in images:
        img = np.clip(rgb[..., perm] * gain, 0, 1) ** gamma
        img = (img - img.mean()) * contrast + img.mean()
        img = img + rng.normal(0, sigma, img.shape)
        out.append(np.clip(img, 0, 1).astype(np.float32))
    return out


def _to_batch(images: list[np.ndarray]) -> torch.Tensor:
    return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()


def _image_files(folder: Path) -> dict[str, Path]:
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES} if folder.is_dir() else {}


def _read_rgb(path: Path, size: tuple[int, int]) -> np.ndarray:
    return cv2.resize(read_image(path), size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255


def _read_depth(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Depth from .npy (any unit) or 16-bit .png (millimetres); 0 = invalid; nearest-neighbour resize."""
    if path.suffix == ".npy":
        depth = np.load(path, allow_pickle=False).astype(np.float32)
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2:
            raise CvdError(f"cannot read depth image {path}", hint="depth PNGs must be single-channel 16-bit (mm)")
        depth = raw.astype(np.float32) / 1000
    return cv2.resize(np.where(np.isfinite(depth), depth, 0), size, interpolation=cv2.INTER_NEAREST)


def held_out_split(items: list, split: str) -> list:
    """The training or validation share of a sorted list: the last ``HELD_OUT`` share (at least one item) is held out."""
    cut = max(1, min(len(items) - 1, int(len(items) * (1 - HELD_OUT))))
    return items[:cut] if split == "train" else items[cut:]


class _FolderSource:
    """A seedable sampler over a list of files; its state is the random generator's."""

    def __init__(self, items: list, seed: int, width: int, height: int):
        self.items = items
        self.rng = np.random.default_rng(seed)
        self.size = (width, height)

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]

    def _picks(self, n: int, augment: bool) -> np.ndarray:
        return self.rng.integers(len(self.items), size=n) if augment else np.arange(n) % len(self.items)


class RgbdViews(_FolderSource):
    """Image + depth pairs from a folder: ``DIR/frames`` or ``DIR/rgb`` (png/jpg) and ``DIR/depth``
    (.npy in any unit, or 16-bit .png in millimetres) with matching names -- a cvd result folder
    qualifies. The last ``HELD_OUT`` share of the names (sorted) is the validation split."""

    def __init__(self, root: Path, seed: int, width: int, height: int, split: str = "train"):
        root = Path(root)
        images = _image_files(root / "frames") or _image_files(root / "rgb")
        depth_dir = root / "depth"
        depths = {p.stem: p for p in sorted(depth_dir.glob("*")) if p.suffix in (".npy", ".png")} if depth_dir.is_dir() else {}
        names = sorted(set(images) & set(depths), key=natural_key)
        if len(names) < 2:
            raise CvdError(f"{root} holds {len(names)} image/depth pairs",
                           hint="expected DIR/frames (or DIR/rgb) and DIR/depth with matching file names")
        super().__init__([(images[n], depths[n]) for n in held_out_split(names, split)], seed, width, height)

    def batch(self, n: int, augment: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, 3, H, W) images and (n, H, W) depths; half are flipped left-right when augmenting."""
        imgs, depths = [], []
        for k in self._picks(n, augment):
            rgb, depth = _read_rgb(self.items[k][0], self.size), _read_depth(self.items[k][1], self.size)
            if augment:
                rgb = augment_colour([rgb], self.rng)[0]
                if self.rng.random() < 0.5:
                    rgb, depth = rgb[:, ::-1], depth[:, ::-1]
            imgs.append(np.ascontiguousarray(rgb))
            depths.append(np.ascontiguousarray(depth))
        return _to_batch(imgs), torch.from_numpy(np.stack(depths))


class StereoPairs(_FolderSource):
    """Rectified stereo pairs in the KITTI raw layout: every ``image_02/data/NAME`` under DIR with a
    matching ``image_03/data/NAME`` (left, right). Drives are split by name: the last ``HELD_OUT``
    share of the pairs (sorted by path) is the validation split."""

    def __init__(self, root: Path, seed: int, width: int, height: int, split: str = "train"):
        pairs = []
        for left_dir in sorted(Path(root).rglob("image_02")):
            right = _image_files(left_dir.parent / "image_03" / "data")
            for name, left in _image_files(left_dir / "data").items():
                if name in right:
                    pairs.append((left, right[name]))
        if len(pairs) < 2:
            raise CvdError(f"{root} holds {len(pairs)} stereo pairs",
                           hint="expected the KITTI raw layout: .../image_02/data/*.png with .../image_03/data/*.png")
        super().__init__(held_out_split(pairs, split), seed, width, height)

    def batch(self, n: int, augment: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, 3, H, W) left and right images. A flipped pair swaps sides (Monodepth), so it stays a left/right pair."""
        lefts, rights = [], []
        for k in self._picks(n, augment):
            left, right = (_read_rgb(p, self.size) for p in self.items[k])
            if augment:
                left, right = augment_colour([left, right], self.rng)
                if self.rng.random() < 0.5:
                    left, right = right[:, ::-1], left[:, ::-1]
            lefts.append(np.ascontiguousarray(left))
            rights.append(np.ascontiguousarray(right))
        return _to_batch(lefts), _to_batch(rights)


class VideoTriplets(_FolderSource):
    """Frame triplets (t - gap, t, t + gap) from the clips under DIR, for self-supervision: video files
    (read at about ``VIDEO_FPS``), image folders and cvd result folders (``frames/`` +
    ``cameras.json``, e.g. the output of ``cvd batch``). Frames are kept in memory at the training
    size, at most ``MAX_CLIP_FRAMES`` per clip. K comes from a result folder's cameras, else from
    ``hfov``. A wider ``gap`` gives more parallax per triplet. With ``poses_from="sfm"`` only result
    folders count, triplets need three registered frames, and the poses' translation is divided by
    the clip's median depth so that it matches the network's units. The last ``HELD_OUT`` share of each clip's triplets is the validation split."""

    def __init__(self, root: Path, seed: int, width: int, height: int, split: str = "train",
                 poses_from: str = "network", hfov: float = 60.0, gap: int = 1):
        root = Path(root)
        self.clips, triplets = [], []
        for path in self._clip_paths(root, poses_from == "sfm"):
            clip = self._load(path, width, height, hfov, poses_from == "sfm")
            ok = clip["registered"]
            centre = [t for t in range(gap, len(ok) - gap) if ok[t - gap] and ok[t] and ok[t + gap]]
            if centre:
                triplets += [(len(self.clips), t) for t in held_out_split(centre, split)]
                self.clips.append(clip)
        if len(triplets) < 1:
            raise CvdError(f"{root} holds no clip with usable frames t-{gap}, t, t+{gap}",
                           hint="expected videos, image folders or cvd result folders"
                                + (" (registered frames, from cvd process)" if poses_from == "sfm" else "")
                                + (", or a smaller --frame-gap" if gap > 1 else ""))
        super().__init__(triplets, seed, width, height)
        self.gap = gap
        self.flip = poses_from == "network"  # a mirrored clip needs mirrored SfM poses; the pose network learns them

    @staticmethod
    def _clip_paths(root: Path, results_only: bool) -> list[Path]:
        results = sorted({p.parent for p in root.rglob("cameras.json") if (p.parent / "frames").is_dir()})
        if results_only:
            return results
        inside = lambda p: any(r in p.parents or r == p for r in results)
        entries = [p for p in [root, *root.rglob("*")] if not inside(p)] if root.is_dir() else []
        videos = [p for p in entries if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES]
        folders = [p for p in entries if p.is_dir() and sum(f.suffix.lower() in FRAME_SUFFIXES for f in p.iterdir()) >= 3]
        return sorted(results + videos + folders, key=lambda p: natural_key(str(p)))

    @staticmethod
    def _load(path: Path, width: int, height: int, hfov: float, with_poses: bool) -> dict:
        size = (width, height)
        if (path / "cameras.json").is_file():
            result = ResultFolder(path)
            cams = result.read_cameras()
            frames = [cv2.resize(result.read_frame(f.name), size, interpolation=cv2.INTER_AREA)
                      for f in cams.frames[:MAX_CLIP_FRAMES]]
            K = rescale_intrinsics(cams.frames[0].K, (cams.width, cams.height), size)
            registered = np.array([f.registered for f in cams.frames[:len(frames)]])
            poses = np.stack([f.cam_from_world for f in cams.frames[:len(frames)]])
            if with_poses:
                depth = np.concatenate([result.read_depth(f.name)[::4, ::4].ravel() for f in cams.frames[:len(frames):10]])
                poses[:, :3, 3] /= np.median(depth[depth > 0])
        else:
            source = FrameSource(path, VIDEO_FPS)
            step = max(1, round(source.fps / VIDEO_FPS))
            frames = [cv2.resize(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), size, interpolation=cv2.INTER_AREA)
                      for _, img in source.read(list(range(0, source.count, step))[:MAX_CLIP_FRAMES])]
            K = intrinsics_from_fov(width, height, hfov)
            registered = np.ones(len(frames), bool)
            poses = np.repeat(np.eye(4)[None], len(frames), 0)
        return {"frames": np.stack(frames), "K": K.astype(np.float32), "poses": poses.astype(np.float32),
                "registered": registered}

    def batch(self, n: int, augment: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(n, 3, 3, H, W) frames (t - gap, t, t + gap) in [0, 1], (n, 3, 3) K and (n, 3, 4, 4) cam_from_world
        (identity without SfM poses). Augmented: one colour change per triplet; half mirrored when poses
        come from the pose network."""
        frames, Ks, poses = [], [], []
        for k in self._picks(n, augment):
            c, t = self.items[k]
            clip = self.clips[c]
            frame_ids = (t - self.gap, t, t + self.gap)
            imgs = [clip["frames"][i].astype(np.float32) / 255 for i in frame_ids]
            K = clip["K"].copy()
            if augment:
                imgs = augment_colour(imgs, self.rng)
                if self.flip and self.rng.random() < 0.5:
                    imgs = [np.ascontiguousarray(i[:, ::-1]) for i in imgs]
                    K[0, 2] = self.size[0] - 1 - K[0, 2]
            frames.append(np.stack(imgs).transpose(0, 3, 1, 2))
            Ks.append(K)
            poses.append(clip["poses"][list(frame_ids)])
        return torch.from_numpy(np.stack(frames)), torch.from_numpy(np.stack(Ks)), torch.from_numpy(np.stack(poses))


class SyntheticViews:
    """An endless, seedable stream of rendered (image, depth) training views."""

    def __init__(self, seed: int, width: int, height: int, views_per_scene: int,
                 seed_base: int = TRAIN_SEED_BASE, pool: int = 4, scene_weights=SCENE_WEIGHTS):
        self.rng = np.random.default_rng(seed)
        self.scene_weights = np.asarray(scene_weights, float) / sum(scene_weights)
        self.width, self.height = width, height
        self.views_per_scene = views_per_scene
        self.seed_base = seed_base
        self.pool_size = pool
        self._pool: list[list] = []  # [renderer, views left]

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        self._pool = []  # fresh scenes are drawn from the restored rng

    def _new_scene(self) -> list:
        rng = self.rng
        kind = str(rng.choice(SCENES, p=self.scene_weights))
        seed = self.seed_base + int(rng.integers(0, 10**8))
        moving = int(rng.choice([0, 0, 1, 2]))
        return [Renderer(build_scene(kind, seed, moving_objects=moving, texture_size=256), threads=1),
                self.views_per_scene]

    def view(self) -> tuple[np.ndarray, np.ndarray]:
        """One (H, W, 3) float32 image in [0, 1] and its (H, W) depth, from a pool of scenes."""
        rng = self.rng
        while len(self._pool) < self.pool_size:
            self._pool.append(self._new_scene())
        for _ in range(20):
            slot = int(rng.integers(len(self._pool)))
            if self._pool[slot][1] <= 0:
                self._pool[slot] = self._new_scene()
            renderer = self._pool[slot][0]
            self._pool[slot][1] -= 1
            path = renderer.scene.path
            s = float(rng.random())
            c = path.centre(s) + rng.normal(0, [0.1, 0.1, 0.15])
            R = rotation(rng.normal(0, [0.12, 0.2, 0.04])) @ path.cam_from_world(s)[:3, :3]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, -R @ c
            K = intrinsics_from_fov(self.width, self.height, float(rng.uniform(50, 75)))
            v = renderer.render(K, T, self.width, self.height, s)
            if (v.depth > 0).mean() > 0.95 and (v.depth[v.depth > 0] < 0.25).mean() < 0.2:
                break
        return augment_colour([v.rgb], rng)[0], v.depth

    def batch(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, 3, H, W) images and (n, H, W) depths; half are flipped left-right."""
        imgs, depths = zip(*(self.view() for _ in range(n)))
        x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2)
        d = torch.from_numpy(np.stack(depths))
        flip = torch.from_numpy(self.rng.random(n) < 0.5)
        x[flip] = x[flip].flip(-1)
        d[flip] = d[flip].flip(-1)
        return x.contiguous(), d.contiguous()


def _produce(stream, n: int, out: "multiprocessing.Queue", parent: int) -> None:
    """Child process of :class:`Prefetch`: batches as numpy arrays, each with the stream state after it.
    Returns once the ``parent`` process is gone (killed without closing it)."""
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    while True:
        item = (tuple(t.numpy() for t in stream.batch(n)), stream.state())
        while True:
            try:
                out.put(item, timeout=2)
                break
            except queue.Full:
                if os.getppid() != parent:
                    out.cancel_join_thread()  # nobody reads the pipe: exit without flushing it
                    return


class Prefetch:
    """Draws a stream's batches in a child process while the network trains, so that rendering
    or decoding overlaps the optimiser step. ``state`` is the stream's state after the last batch
    handed out, which is what a checkpoint must store to resume from there."""

    def __init__(self, stream, n: int, ahead: int = 3):
        self.state = stream.state()
        ctx = multiprocessing.get_context("spawn")  # no fork of a process holding torch's thread pool
        self._queue = ctx.Queue(ahead)
        self._proc = ctx.Process(target=_produce, args=(stream, n, self._queue, os.getpid()), daemon=True)
        self._proc.start()

    def batch(self) -> tuple[torch.Tensor, ...]:
        while True:
            try:
                arrays, self.state = self._queue.get(timeout=5)
                return tuple(torch.from_numpy(a) for a in arrays)
            except queue.Empty:
                if not self._proc.is_alive():
                    raise CvdError(f"the data worker stopped (exit code {self._proc.exitcode})",
                                   hint="rerun with --data-workers 0 to see the error in this process")

    def close(self) -> None:
        self._proc.terminate()
        self._proc.join()


class InProcess:
    """The same interface as :class:`Prefetch`, drawing batches in this process."""

    def __init__(self, stream, n: int):
        self.stream, self.n = stream, n

    @property
    def state(self) -> dict:
        return self.stream.state()

    def batch(self) -> tuple[torch.Tensor, ...]:
        return self.stream.batch(self.n)

    def close(self) -> None:
        pass


class WeightAverage:
    """An exponential moving average of a network's weights (``decay`` per step; buffers such as
    BatchNorm statistics are copied). Averaging smooths the step-to-step noise of small batches."""

    def __init__(self, model: DepthNet, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).requires_grad_(False)

    @torch.no_grad()
    def update(self, model: DepthNet) -> None:
        for a, p in zip(self.model.parameters(), model.parameters()):
            a.lerp_(p, 1 - self.decay)
        for a, b in zip(self.model.buffers(), model.buffers()):
            a.copy_(b)


def supervised_loss(outputs: list[torch.Tensor], depth: torch.Tensor, lam: float = 0.85,
                    abs_rel_weight: float = 0.0) -> torch.Tensor:
    """Scale-invariant log loss + gradient matching (+ ``abs_rel_weight`` x the median-aligned
    AbsRel, :func:`relative_l1_loss`) at every output scale.

    Depth is normalised by each image's median, so the network learns a median
    depth of about 1 unit (``lam`` < 1; with ``lam = 1`` the loss ignores scale
    altogether). Coarser heads are upsampled to the finest head's size.
    """
    B = depth.shape[0]
    med = torch.stack([d[d > 0].median() for d in depth]).view(B, 1, 1)
    size = outputs[0].shape[-2:]
    gt, mask = downsample_depth(depth / med, size)
    total = depth.new_zeros(())
    for level, disp in enumerate(outputs):
        d = disparity_to_depth(F.interpolate(disp, size=size, mode="bilinear", align_corners=False))[:, 0]
        w = 0.5**level
        term = scale_invariant_log_loss(d, gt, mask, lam) + GRADIENT_WEIGHT * gradient_matching_loss(d, gt, mask)
        if abs_rel_weight:
            term = term + abs_rel_weight * relative_l1_loss(d, gt, mask)
        total = total + w * term
    return total


def stereo_loss(model: DepthNet, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Monodepth self-supervision summed over the output scales. The right view's disparity is
    the network's output on the mirrored right image, mirrored back (one network, one forward pass)."""
    outputs = model(torch.cat([left, right.flip(-1)]).contiguous(memory_format=torch.channels_last))
    B = left.shape[0]
    total = left.new_zeros(())
    for disp in outputs:
        d_left, d_right = STEREO_MAX_DISPARITY * disp[:B], STEREO_MAX_DISPARITY * disp[B:].flip(-1)
        total = total + stereo_losses(d_left, d_right, left, right, SMOOTHNESS_WEIGHT, LEFT_RIGHT_WEIGHT)["total"]
    return total


def video_loss(model: DepthNet, pose_net: PoseNet | None, frames: torch.Tensor, K: torch.Tensor,
               poses: torch.Tensor, anchor: DepthNet | None = None, keep_weight: float = 0.0) -> torch.Tensor:
    """Self-supervision of the middle frame of (B, 3, 3, H, W) triplets by its neighbours, with motion
    from ``pose_net``, or from (B, 3, 4, 4) SfM ``poses`` when it is None. With a frozen ``anchor``
    network, ``keep_weight`` x the fully scale-invariant supervised loss towards its depth keeps the
    shape of what the video does not constrain (far, textureless or static regions) near the
    starting prior, and leaves the scale to the video."""
    target, sources = frames[:, 1], [frames[:, 0], frames[:, 2]]
    if pose_net is not None:
        motion = [pose_net(target, src) for src in sources]
    else:
        motion = [relative_pose(poses[:, 1], poses[:, k]) for k in (0, 2)]
    target = target.contiguous(memory_format=torch.channels_last)
    outputs = model(target)
    total = monocular_video_losses(outputs, target, sources, K, motion, VIDEO_SMOOTHNESS)["total"]
    if anchor is not None:
        with torch.no_grad():
            kept = disparity_to_depth(anchor(target)[0])[:, 0]
        total = total + keep_weight * supervised_loss(outputs[:1], kept, lam=1.0)  # finest head vs finest head
    return total


def batch_loss(data: str, model: DepthNet, batch: tuple[torch.Tensor, ...], device,
               pose_net: PoseNet | None = None, anchor: DepthNet | None = None, keep_weight: float = 0.0,
               abs_rel_weight: float = 0.0) -> torch.Tensor:
    """The training loss of one batch for a data mode (``anchor``, ``keep_weight``: see :func:`video_loss`;
    ``abs_rel_weight``: see :func:`supervised_loss`)."""
    batch = [t.to(device) for t in batch]
    if data == "stereo":
        return stereo_loss(model, *batch)
    if data == "video":
        return video_loss(model, pose_net, *batch, anchor=anchor, keep_weight=keep_weight)
    return supervised_loss(model(batch[0].contiguous(memory_format=torch.channels_last)), batch[1],
                           abs_rel_weight=abs_rel_weight)


@torch.no_grad()
def validate_self_supervised(data: str, model: DepthNet, batch: tuple[torch.Tensor, ...], device,
                             pose_net: PoseNet | None = None) -> dict:
    """Mean held-out loss of the stereo or video mode (no depth labels there), e.g. ``{"video_loss": ...}``."""
    nets = [m for m in (model, pose_net) if m is not None]
    for m in nets:
        m.eval()
    torch.manual_seed(0)  # the auto-mask's tie-breaking noise
    losses = [batch_loss(data, model, [t[k:k + 8] for t in batch], device, pose_net).item()
              for k in range(0, len(batch[0]), 8)]
    for m in nets:
        m.train()
    return {f"{data}_loss": float(np.mean(losses))}


def render_sequences(width: int, height: int, frames: int = VAL_SEQUENCE_FRAMES,
                     count: int = VAL_SEQUENCES) -> tuple[torch.Tensor, ...]:
    """Held-out clips as the benchmark renders them, the scene kinds in turn, along each scene's
    path: (M, 3, H, W) images, (M, H, W) depths and (M,) clip index."""
    images, depths, clip = [], [], []
    for k in range(count):
        scene = build_scene(SCENES[k % len(SCENES)], VAL_SEED_BASE + VAL_SEQUENCE_SEED + k, texture_size=256)
        renderer = Renderer(scene, threads=1)
        K = intrinsics_from_fov(width, height, 62.0)
        for t in np.linspace(0, 1, frames):
            v = renderer.render(K, scene.path.cam_from_world(t), width, height, t)
            images.append(v.rgb.astype(np.float32))
            depths.append(v.depth.astype(np.float32))
            clip.append(k)
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()
    return x, torch.from_numpy(np.stack(depths)), torch.tensor(clip)


def _predict(model: DepthNet, images: torch.Tensor, device) -> torch.Tensor:
    """(N, H, W) depth of (N, 3, H, W) images, 8 at a time."""
    return torch.cat([model.predict_depth(images[k:k + 8].to(device)).cpu() for k in range(0, len(images), 8)])


@torch.no_grad()
def validate(model: DepthNet, val: tuple[torch.Tensor, ...], device) -> dict:
    """AbsRel and delta1 on held-out views, each image aligned by its median ratio, plus the
    constant-depth baseline under the same alignment. With held-out sequences in ``val``
    (images, depths, clip index) also their AbsRel and delta1 with one scale per sequence,
    as the benchmark scores the prior (mean over the sequences)."""
    model.eval()
    images, depths = val[:2]
    errs, d1s, base = [], [], []
    for p, g in zip(_predict(model, images, device), depths):
        m = g > 0
        p, g = p[m], g[m]
        p = p * (g / p).median()
        errs.append(((p - g).abs() / g).mean().item())
        d1s.append((torch.maximum(p / g, g / p) < 1.25).float().mean().item())
        c = g.median()
        base.append(((c - g).abs() / g).mean().item())
    numbers = {"abs_rel": float(np.mean(errs)), "delta1": float(np.mean(d1s)), "constant_abs_rel": float(np.mean(base))}
    if len(val) == 5:
        seq_images, seq_depths, clip = val[2:]
        pred = _predict(model, seq_images, device).numpy()
        scores = []
        for k in clip.unique().tolist():
            gts = list(seq_depths[clip == k].numpy())
            scores.append((depth_metrics(list(pred[clip.numpy() == k]), gts)["sequence"],
                           depth_metrics([np.ones_like(g) for g in gts], gts)["sequence"]))
        numbers.update({"sequence_abs_rel": float(np.mean([s["abs_rel"] for s, _ in scores])),
                        "sequence_delta1": float(np.mean([s["delta1"] for s, _ in scores])),
                        "sequence_constant_abs_rel": float(np.mean([c["abs_rel"] for _, c in scores])),
                        "sequence_abs_rel_by_kind": {
                            kind: float(np.mean([s["abs_rel"] for s, _ in scores[i::len(SCENES)]]))
                            for i, kind in enumerate(SCENES)}})
    model.train()
    return numbers


def _data_source(cfg: TrainPriorConfig, split: str, seed: int):
    """The dataset of a folder-based mode, for one split."""
    if cfg.data == "video":
        return VideoTriplets(cfg.data_dir, seed, cfg.width, cfg.height, split, cfg.poses_from, cfg.hfov,
                             cfg.frame_gap)
    return (RgbdViews if cfg.data == "rgbd" else StereoPairs)(cfg.data_dir, seed, cfg.width, cfg.height, split)


def _validation_set(cfg: TrainPriorConfig) -> tuple[torch.Tensor, ...]:
    """The held-out batch -- (images, depths), (left, right) or (frames, K, poses) -- cached in ``OUT/validation.npz``."""
    path = cfg.out / "validation.npz"
    if path.is_file():
        z = np.load(path)
        if "images" in z.files:  # runs started before stereo support
            return torch.from_numpy(z["images"]), torch.from_numpy(z["depths"])
        names = ["a", "b"] if "a" in z.files else sorted(z.files, key=natural_key)
        return tuple(torch.from_numpy(z[k]) for k in names)
    if cfg.data == "synthetic":
        stream = SyntheticViews(seed=12345, width=cfg.width, height=cfg.height, views_per_scene=4, seed_base=VAL_SEED_BASE)
        batch = stream.batch(cfg.val_views) + render_sequences(cfg.width, cfg.height)
    else:
        source = _data_source(cfg, "val", 0)
        batch = source.batch(min(cfg.val_views, len(source.items)), augment=False)
    np.savez_compressed(path, *[t.numpy() for t in batch])
    return batch


def _training_stream(cfg: TrainPriorConfig):
    if cfg.data == "synthetic":
        return SyntheticViews(cfg.seed, cfg.width, cfg.height, cfg.views_per_scene, scene_weights=cfg.scene_weights)
    return _data_source(cfg, "train", cfg.seed)


def format_validation(val: dict) -> str:
    for key in ("stereo_loss", "video_loss"):
        if key in val:
            return f"val {key} {val[key]:.4f}"
    text = f"val abs_rel {val['abs_rel']:.4f} delta1 {val['delta1']:.3f} (constant depth {val['constant_abs_rel']:.4f})"
    if "sequence_abs_rel" in val:
        text += (f"; sequences abs_rel {val['sequence_abs_rel']:.4f} delta1 {val['sequence_delta1']:.3f} "
                 f"(constant depth {val['sequence_constant_abs_rel']:.4f})")
    return text


LR_WARMUP_STEPS = 100  # linear warm-up of the learning rate, under a cosine decay to 5 % over all steps


def _save_checkpoint(path: Path, nets: dict, opt, step: int, data_state: dict, history: list) -> None:
    save_checkpoint(path, {**{k: m.state_dict() for k, m in nets.items()}, "optimizer": opt.state_dict(),
                           "step": step, "data": json.dumps(data_state), "history": json.dumps(history)})


def _weights_metadata(cfg: TrainPriorConfig, model: DepthNet, step: int, validation: dict, history: list) -> dict:
    return {"architecture": type(model).__name__, "prior": cfg.prior, "parameters": sum(p.numel() for p in model.parameters()),
            "command": cfg.command or " ".join(sys.argv), "data": cfg.data, "data_dir": str(cfg.data_dir or ""),
            "steps": step, "batch_size": cfg.batch_size, "size": f"{cfg.width}x{cfg.height}", "seed": cfg.seed,
            "ema": cfg.ema,
            **({"abs_rel_weight": cfg.abs_rel_weight} if cfg.data in ("synthetic", "rgbd") else {}),
            **({"scene_weights": list(cfg.scene_weights)} if cfg.data == "synthetic" else {}),
            **({"poses_from": cfg.poses_from, "frame_gap": cfg.frame_gap, "keep_prior": cfg.keep_prior,
                "pose_warmup": cfg.pose_warmup} if cfg.data == "video" else {}),
            "validation": validation, "history": history, "date": time.strftime("%Y-%m-%d")}


def _train_steps(cfg: TrainPriorConfig, nets: dict, opt, source, start: int, history: list, check,
                 log, bar, ckpt_path: Path, device, anchor: DepthNet | None, average: WeightAverage | None) -> None:
    """Optimiser steps ``start .. cfg.steps``: validate every ``val_every``, checkpoint every
    ``checkpoint_every``; the weights with the lowest held-out sequence AbsRel so far go to
    ``OUT/best.safetensors`` (synthetic data). With ``average``, its weights are the ones validated and saved."""
    shown = average.model if average else nets["model"]
    t0 = time.time()
    running = None

    def record(step: int, loss: float | None) -> None:
        numbers = check()
        best = min((h["sequence_abs_rel"] for h in history if "sequence_abs_rel" in h), default=float("inf"))
        history.append({"step": step, "loss": loss, "seconds": round(time.time() - t0, 1), **numbers})
        log.write(json.dumps(history[-1]) + "\n")
        log.flush()
        bar.write(f"step {step}: loss {loss if loss is not None else float('nan'):.4f} {format_validation(numbers)}")
        if numbers.get("sequence_abs_rel", float("inf")) < best:
            save_weights(shown, cfg.out / "best.safetensors", _weights_metadata(cfg, shown, step, numbers, history))

    if start == 0:
        record(0, None)  # the starting point of the validation curve
    for step in range(start, cfg.steps):
        depth_frozen = "pose_net" in nets and step < cfg.pose_warmup  # a fresh pose net first learns from the prior
        rate = cfg.lr * warmup_cosine(step, cfg.steps, LR_WARMUP_STEPS)
        for g in opt.param_groups:
            g["lr"] = 0.0 if depth_frozen and g["net"] == "model" else rate
        loss = batch_loss(cfg.data, nets["model"], source.batch(), device, nets.get("pose_net"), anchor, cfg.keep_prior,
                          cfg.abs_rel_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for m in nets.values() for p in m.parameters()], 1.0)
        opt.step()
        if average:
            average.update(nets["model"])
        running = loss.item() if running is None else 0.95 * running + 0.05 * loss.item()
        bar.set_postfix(loss=f"{running:.4f}", refresh=False)
        bar.update(1)
        done = step + 1
        if done % cfg.val_every == 0 or done == cfg.steps:
            record(done, running)
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            _save_checkpoint(ckpt_path, {**nets, **({"ema": average.model} if average else {})}, opt, done,
                             source.state, history)


def train_prior(cfg: TrainPriorConfig, resume: bool = False, progress: bool = True) -> dict:
    """Train and write ``cfg.out/weights.safetensors``; returns the final validation numbers."""
    cfg.validate()
    device = select_device(cfg.device, cfg.threads)
    torch.manual_seed(cfg.seed)
    stream = _training_stream(cfg)  # bad data folders fail here, before OUT is created
    cfg.out.mkdir(parents=True, exist_ok=True)
    ckpt_path = cfg.out / "checkpoint.pt"
    model = build_prior(cfg.prior).to(device, memory_format=torch.channels_last)  # 1.8x faster on CPU than NCHW
    if cfg.init:
        load_into(model, cfg.init)
    nets = {"model": model}
    if cfg.data == "video" and cfg.poses_from == "network":
        nets["pose_net"] = PoseNet().to(device)
    anchor = None
    if cfg.keep_prior > 0:
        anchor = build_prior(cfg.prior).to(device, memory_format=torch.channels_last).eval().requires_grad_(False)
        load_into(anchor, cfg.init)
    opt = torch.optim.Adam([{"params": list(m.parameters()), "net": k} for k, m in nets.items()], lr=cfg.lr)
    start, history, average_state = 0, [], None
    if resume and ckpt_path.is_file():
        ck = load_checkpoint(ckpt_path, device)
        try:
            for k, m in nets.items():
                m.load_state_dict(ck[k])
            opt.load_state_dict(ck["optimizer"])
        except (KeyError, RuntimeError, ValueError) as e:
            raise CvdError(f"{ckpt_path} does not match this run's networks and optimiser "
                           f"({type(e).__name__}: {str(e).splitlines()[0]})",
                           hint=f"it was written by another version or options; start a new --out, passing "
                                f"--weights {cfg.out / 'weights.safetensors'} if that file exists") from None
        start = int(ck["step"])
        if "ema" in ck and cfg.ema:
            average_state = ck["ema"]
        stream.load_state(json.loads(ck["data"]))
        history = json.loads(ck["history"])
    elif ckpt_path.is_file():
        raise CvdError(f"{cfg.out} already holds a training run", hint="pass --resume to continue it, or choose another --out")
    (cfg.out / "config.json").write_text(json.dumps({k: str(v) for k, v in asdict(cfg).items()}, indent=1))
    average = WeightAverage(model, cfg.ema) if cfg.ema else None  # a run resumed with --ema starts averaging here
    if average and average_state is not None:
        average.model.load_state_dict(average_state)
    shown = average.model if average else model
    val = _validation_set(cfg)
    if cfg.data in ("stereo", "video"):
        check = lambda: validate_self_supervised(cfg.data, shown, val, device, nets.get("pose_net"))
    else:
        check = lambda: validate(shown, val, device)
    log = open(cfg.out / "log.jsonl", "a")
    bar = progress_bar(None, progress, total=cfg.steps, initial=start, desc="train-prior", unit="step")
    source = Prefetch(stream, cfg.batch_size) if cfg.data_workers > 0 else InProcess(stream, cfg.batch_size)
    try:
        for m in nets.values():
            m.train()
        _train_steps(cfg, nets, opt, source, start, history, check, log, bar, ckpt_path, device, anchor, average)
    finally:
        source.close()
    bar.close()
    final = history[-1] if history else check()
    save_weights(shown, cfg.out / "weights.safetensors", _weights_metadata(cfg, shown, cfg.steps, final, history))
    return final
