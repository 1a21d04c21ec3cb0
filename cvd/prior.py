"""The depth prior: load PyD-Net weights and predict depth per frame; ``cvd predict``.

Depth comes out in network units (median depth of an image about 1, see
``cvd.models.pydnet``); its scale is fixed later from structure from motion.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from . import frames as frames_stage
from .cache import Stage
from .device import select_device
from .errors import EXIT_RECONSTRUCTION, CvdError, check_settings
from .geometry import rescale_intrinsics
from .models import build_prior, prior_class
from .models.base import DepthNet
from .models.weights import DEFAULT_WEIGHTS, load_into, require_weights_file, state_checksum
from .progress import progress_bar
from .result import Cameras, FrameCamera, ResultFolder, read_image, read_json
from .sfm import Reconstruction
from .synth.camera import intrinsics_from_fov


@dataclass
class PriorConfig:
    """The single-image depth network whose per-frame depth the fine-tuning starts from."""

    name: str = "pydnet"
    """The architecture: ``pydnet``, ``fastmde`` or ``lapdepth-lite`` (see :mod:`cvd.models`)."""
    weights: Path | None = None
    """A checkpoint of that architecture (None: the weights shipped with cvd, which exist for ``pydnet``)."""
    batch_size: int = 2
    """Frames per forward pass (2 keeps inference under ~100 MB at 384x224 and is as fast per frame as 8 on
    a CPU)."""
    min_points: int = 10
    """Sparse points a frame needs for its own scale estimate."""

    def validate(self) -> None:
        """Raise CvdError for settings no clip can satisfy (before any stage runs)."""
        prior_class(self.name)  # raises for an unknown name
        if self.weights is not None:
            require_weights_file(self.weights)
        check_settings("prior", [("batch_size", self.batch_size, self.batch_size >= 1, ">= 1"),
                                 ("min_points", self.min_points, self.min_points >= 1, ">= 1")])


def load_prior(weights: Path | None = None, device: torch.device | str = "cpu",
               name: str = "pydnet") -> tuple[DepthNet, dict]:
    """The prior ``name`` in eval mode with the given (or default) weights, and their metadata."""
    model = build_prior(name)
    if weights is None and (name != "pydnet" or not DEFAULT_WEIGHTS.is_file()):
        raise CvdError(f"this installation has no default weights for the {name} prior",
                       hint=f"train them with cvd train-prior --prior {name} and pass --weights PATH")
    path = Path(weights) if weights else DEFAULT_WEIGHTS
    meta = load_into(model, path)
    return model.to(device, memory_format=torch.channels_last).eval(), meta


@torch.inference_mode()
def predict_depth(model: DepthNet, images: list[np.ndarray], batch_size: int = 8) -> list[np.ndarray]:
    """(H, W) float32 depth in network units for each (H, W, 3) uint8 RGB image (all the same size)."""
    device = next(model.parameters()).device
    out = []
    for k in range(0, len(images), batch_size):
        x = torch.from_numpy(np.stack(images[k:k + batch_size])).to(device).permute(0, 3, 1, 2).float() / 255.0
        out.extend(model.predict_depth(x).float().cpu().numpy())
    return out


def run_predict(input_path: Path, out: Path, cfg: PriorConfig, frames_cfg: frames_stage.FramesConfig,
                intrinsics: tuple[float, float, float, float] | None = None, hfov: float = 60.0,
                device: str = "auto", threads: int = 0, overwrite: bool = False, progress: bool = True) -> ResultFolder:
    """``cvd predict``: the prior alone on every frame, written as a result folder.

    K comes from ``intrinsics`` (input pixels) or a horizontal field of view ``hfov``;
    poses are identity and marked unregistered.
    """
    cfg.validate()
    out = Path(out)
    result = ResultFolder(out)
    if result.is_complete() and not overwrite:
        raise CvdError(f"{out} already holds a complete result", hint="pass --overwrite to replace it")
    model, meta = load_prior(cfg.weights, select_device(device, threads), cfg.name)
    t0 = time.perf_counter()
    fr, _ = frames_stage.run(input_path, out / "work", frames_cfg, progress)
    result.report_path.unlink(missing_ok=True)
    W, H = fr.depth_size
    if intrinsics is not None:
        fx, fy, cx, cy = intrinsics
        K = rescale_intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), fr.input_size, fr.depth_size)
    else:
        K = intrinsics_from_fov(W, H, hfov)
    cams = []
    names = [f.name for f in fr.frames]
    for k in progress_bar(range(0, len(names), cfg.batch_size), progress, desc="prior", unit="batch"):
        batch = names[k:k + cfg.batch_size]
        rgb = [cv2.cvtColor(cv2.imread(str(fr.depth_path(n))), cv2.COLOR_BGR2RGB) for n in batch]
        for name, img, depth in zip(batch, rgb, predict_depth(model, rgb, cfg.batch_size)):
            result.write_frame(name, img)
            result.write_depth(name, depth)
    for f in fr.frames:
        cams.append(FrameCamera(f.name, f.source_index, f.timestamp, K, np.eye(4), registered=False))
    result.write_cameras(Cameras(W, H, "sfm", cams))
    result.write_report({"status": "complete", "command": "predict", "input": str(input_path),
                         "config": {k: str(v) for k, v in asdict(cfg).items()}, "device": device, "weights": meta,
                         "frames": len(cams), "seconds": round(time.perf_counter() - t0, 3)})
    return result


@dataclass
class PriorDepth:
    """What the prior stage wrote: (N, H, W) depth in SfM units (network output x ``scale``)."""

    depth: np.ndarray
    scale: float
    summary: dict

    @classmethod
    def load(cls, root: Path) -> "PriorDepth":
        summary = read_json(root / "stage.json", "stage record")["summary"]
        return cls(np.load(root / "depth.npy", mmap_mode="r"), summary["scale"], summary)

    def window(self, frames: range) -> "PriorDepth":
        """The depth of the consecutive ``frames`` only."""
        return PriorDepth(self.depth[frames.start:frames.stop], self.scale, self.summary)


def sparse_depth_samples(rec: Reconstruction, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (M, 2) and depths (M,) of the sparse points frame k sees, inside its image."""
    f = rec.cameras.frames[k]
    p = rec.xyz[rec.points_seen_by(k)] @ f.cam_from_world[:3, :3].T + f.cam_from_world[:3, 3]
    z = p[:, 2]
    uv = (p @ f.K.T)[:, :2] / np.where(z > 1e-6, z, 1.0)[:, None]
    W, H = rec.cameras.width, rec.cameras.height
    ok = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    return uv[ok], z[ok]


def sfm_scale(depth: np.ndarray, rec: Reconstruction, min_points: int) -> tuple[float, np.ndarray]:
    """One scale for the whole clip taking network depth to SfM units.

    Each frame's scale is the median ratio SfM depth / network depth over the
    sparse points it sees (NaN with fewer than ``min_points``); the clip's scale
    is the median over frames. Returns (scale, per-frame scales)."""
    per_frame = np.full(len(depth), np.nan)
    for k, d in enumerate(depth):
        uv, z = sparse_depth_samples(rec, k)
        if len(z) >= min_points:
            at = d[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
            per_frame[k] = np.median(z / at)
    if np.isfinite(per_frame).sum() == 0:
        raise CvdError("no frame sees enough sparse points to align the prior's scale",
                       hint="the reconstruction is too sparse; try a clip with more texture", code=EXIT_RECONSTRUCTION)
    return float(np.nanmedian(per_frame)), per_frame


def run(rec: Reconstruction, work: Path, cfg: PriorConfig, upstream_key: str, device: torch.device,
        progress: bool = True) -> tuple[PriorDepth, str]:
    """Run (or reuse) the prior stage: depth for every frame, scaled to SfM units.

    The reconstruction keeps its units (median sparse-point depth 1); the
    network's output is multiplied by one clip-wide scale (see :func:`sfm_scale`).
    """
    model, _ = load_prior(cfg.weights, device, cfg.name)
    weights_sha = state_checksum(model.state_dict())
    # the weights count by their contents, not their path
    stage = Stage(work, "prior", cfg, upstream_key, inputs={"weights": weights_sha})
    weights = {"weights": str(cfg.weights or DEFAULT_WEIGHTS), "weights_sha256": weights_sha}
    return stage.run(lambda root: {**predict_scaled_depth(model, rec, cfg, root, progress), **weights}, PriorDepth.load)


def predict_scaled_depth(model: DepthNet, rec: Reconstruction, cfg: PriorConfig, root: Path, progress: bool) -> dict:
    """The prior's depth of every frame in SfM units, written as ``root/depth.npy`` (N, H, W); returns the summary."""
    names = [f.name for f in rec.cameras.frames]
    depth = []
    for k in progress_bar(range(0, len(names), cfg.batch_size), progress, desc="prior", unit="batch"):
        rgb = [read_image(rec.image_path(n)) for n in names[k:k + cfg.batch_size]]
        depth.extend(predict_depth(model, rgb, cfg.batch_size))
    depth = np.stack(depth).astype(np.float32)
    scale, per_frame = sfm_scale(depth, rec, cfg.min_points)
    np.save(root / "depth.npy", depth * scale)
    spread = np.nanstd(np.log(per_frame)) if np.isfinite(per_frame).sum() > 1 else 0.0
    return {"scale": scale, "frames_with_scale": int(np.isfinite(per_frame).sum()), "per_frame_scale_log_std": float(spread)}
