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
from tqdm import tqdm

from . import frames as frames_stage
from .device import select_device
from .errors import CvdError
from .geometry import rescale_intrinsics
from .models.pydnet import PyDNet
from .models.weights import DEFAULT_WEIGHTS, load_into
from .result import Cameras, FrameCamera, ResultFolder
from .synth.camera import intrinsics_from_fov


@dataclass
class PriorConfig:
    """weights: a PyD-Net checkpoint (None: the weights shipped with cvd)."""

    weights: Path | None = None
    batch_size: int = 8
    device: str = "auto"
    threads: int = 0


def load_prior(weights: Path | None = None, device: torch.device | str = "cpu") -> tuple[PyDNet, dict]:
    """PyD-Net in eval mode with the given (or default) weights, and their metadata."""
    path = Path(weights) if weights else DEFAULT_WEIGHTS
    if weights is None and not path.is_file():
        raise CvdError("this installation has no default prior weights", hint="pass --weights PATH (made by cvd train-prior)")
    model = PyDNet()
    meta = load_into(model, path)
    return model.to(device, memory_format=torch.channels_last).eval(), meta


@torch.inference_mode()
def predict_depth(model: PyDNet, images: list[np.ndarray], batch_size: int = 8) -> list[np.ndarray]:
    """(H, W) float32 depth in network units for each (H, W, 3) uint8 RGB image (all the same size)."""
    device = next(model.parameters()).device
    out = []
    for k in range(0, len(images), batch_size):
        x = torch.from_numpy(np.stack(images[k:k + batch_size])).to(device).permute(0, 3, 1, 2).float() / 255.0
        out.extend(model.predict_depth(x).float().cpu().numpy())
    return out


def run_predict(input_path: Path, out: Path, cfg: PriorConfig, frames_cfg: frames_stage.FramesConfig,
                intrinsics: tuple[float, float, float, float] | None = None, hfov: float = 60.0,
                overwrite: bool = False, progress: bool = True) -> ResultFolder:
    """``cvd predict``: the prior alone on every frame, written as a result folder.

    K comes from ``intrinsics`` (input pixels) or a horizontal field of view ``hfov``;
    poses are identity and marked unregistered.
    """
    out = Path(out)
    result = ResultFolder(out)
    if result.is_complete() and not overwrite:
        raise CvdError(f"{out} already holds a complete result", hint="pass --overwrite to replace it")
    device = select_device(cfg.device, cfg.threads)
    model, meta = load_prior(cfg.weights, device)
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
    for k in tqdm(range(0, len(names), cfg.batch_size), desc="prior", unit="batch", disable=not progress):
        batch = names[k:k + cfg.batch_size]
        rgb = [cv2.cvtColor(cv2.imread(str(fr.depth_path(n))), cv2.COLOR_BGR2RGB) for n in batch]
        for name, img, depth in zip(batch, rgb, predict_depth(model, rgb, cfg.batch_size)):
            result.write_frame(name, img)
            result.write_depth(name, depth)
    for f in fr.frames:
        cams.append(FrameCamera(f.name, f.source_index, f.timestamp, K, np.eye(4), registered=False))
    result.write_cameras(Cameras(W, H, "sfm", cams))
    result.write_report({"status": "complete", "command": "predict", "input": str(input_path),
                         "config": {k: str(v) for k, v in asdict(cfg).items()}, "weights": meta,
                         "frames": len(cams), "seconds": round(time.perf_counter() - t0, 3)})
    return result
