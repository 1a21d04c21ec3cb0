"""``cvd train-prior``: train the PyD-Net prior, resumable, with a held-out validation split.

``--data synthetic`` streams random views of random scenes from the project's own
renderer (scene kind, layout, textures, lighting, camera height, field of view,
noise and colour all vary) and supervises with a scale-invariant log-depth loss
plus multi-scale gradient matching. This makes the shipped default weights.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from .device import select_device
from .errors import CvdError
from .losses import downsample_depth, gradient_matching_loss, scale_invariant_log_loss
from .models.pydnet import PyDNet, disparity_to_depth
from .models.weights import load_into, save_weights
from .synth.camera import intrinsics_from_fov, rotation
from .synth.render import Renderer
from .synth.scenes import SCENES, build_scene

# Scene seeds: clips for tests, examples and benchmarks use seeds below 100 000;
# training draws from [TRAIN_SEED_BASE, +1e8); validation uses VAL_SEED_BASE + k.
TRAIN_SEED_BASE = 10_000_000
VAL_SEED_BASE = 5_000_000
SCENE_WEIGHTS = (0.4, 0.3, 0.3)
GRADIENT_WEIGHT = 0.5


@dataclass
class TrainPriorConfig:
    data: str = "synthetic"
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
    device: str = "auto"
    init: Path | None = None
    command: str = field(default="", repr=False)

    def validate(self):
        if self.width % 64 or self.height % 64:
            raise CvdError(f"training size {self.width}x{self.height} must be a multiple of 64 on both sides",
                           hint="use e.g. --size 320x192")
        if self.steps < 1 or self.batch_size < 1:
            raise CvdError("--steps and --batch-size must be positive")


class SyntheticViews:
    """An endless, seedable stream of rendered (image, depth) training views."""

    def __init__(self, seed: int, width: int, height: int, views_per_scene: int,
                 seed_base: int = TRAIN_SEED_BASE, pool: int = 4):
        self.rng = np.random.default_rng(seed)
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
        kind = str(rng.choice(SCENES, p=SCENE_WEIGHTS))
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
        return self._augment(v.rgb), v.depth

    def _augment(self, rgb: np.ndarray) -> np.ndarray:
        rng = self.rng
        img = rgb[..., rng.permutation(3)] if rng.random() < 0.3 else rgb
        img = np.clip(img * rng.uniform(0.7, 1.3), 0, 1) ** rng.uniform(0.8, 1.25)
        img = (img - img.mean()) * rng.uniform(0.8, 1.2) + img.mean()
        img = img + rng.normal(0, rng.uniform(0, 4) / 255, img.shape)
        return np.clip(img, 0, 1).astype(np.float32)

    def batch(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, 3, H, W) images and (n, H, W) depths; half are flipped left-right."""
        imgs, depths = zip(*(self.view() for _ in range(n)))
        x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2)
        d = torch.from_numpy(np.stack(depths))
        flip = torch.from_numpy(self.rng.random(n) < 0.5)
        x[flip] = x[flip].flip(-1)
        d[flip] = d[flip].flip(-1)
        return x.contiguous(), d.contiguous()


def supervised_loss(outputs: list[torch.Tensor], depth: torch.Tensor) -> torch.Tensor:
    """Scale-invariant log loss + gradient matching at every output scale.

    Depth is normalised by each image's median, so the network learns a median
    depth of about 1 unit. Coarser heads are upsampled to the finest head's size.
    """
    B = depth.shape[0]
    med = torch.stack([d[d > 0].median() for d in depth]).view(B, 1, 1)
    size = outputs[0].shape[-2:]
    gt, mask = downsample_depth(depth / med, size)
    total = depth.new_zeros(())
    for level, disp in enumerate(outputs):
        d = disparity_to_depth(F.interpolate(disp, size=size, mode="bilinear", align_corners=False))[:, 0]
        w = 0.5**level
        total = total + w * (scale_invariant_log_loss(d, gt, mask)
                             + GRADIENT_WEIGHT * gradient_matching_loss(d, gt, mask))
    return total


@torch.no_grad()
def validate(model: PyDNet, images: torch.Tensor, depths: torch.Tensor, device) -> dict:
    """AbsRel and delta1 on held-out views, each image aligned by its median ratio,
    plus the constant-depth baseline under the same alignment."""
    model.eval()
    errs, d1s, base = [], [], []
    for k in range(0, len(images), 8):
        pred = model.predict_depth(images[k:k + 8].to(device)).cpu()
        for p, g in zip(pred, depths[k:k + 8]):
            m = g > 0
            p, g = p[m], g[m]
            p = p * (g / p).median()
            errs.append(((p - g).abs() / g).mean().item())
            d1s.append((torch.maximum(p / g, g / p) < 1.25).float().mean().item())
            c = g.median()
            base.append(((c - g).abs() / g).mean().item())
    model.train()
    return {"abs_rel": float(np.mean(errs)), "delta1": float(np.mean(d1s)), "constant_abs_rel": float(np.mean(base))}


def _validation_set(cfg: TrainPriorConfig) -> tuple[torch.Tensor, torch.Tensor]:
    path = cfg.out / "validation.npz"
    if path.is_file():
        z = np.load(path)
        return torch.from_numpy(z["images"]), torch.from_numpy(z["depths"])
    stream = SyntheticViews(seed=12345, width=cfg.width, height=cfg.height, views_per_scene=4, seed_base=VAL_SEED_BASE)
    imgs, depths = stream.batch(cfg.val_views)
    np.savez_compressed(path, images=imgs.numpy(), depths=depths.numpy())
    return imgs, depths


def _lr_factor(step: int, total: int) -> float:
    """Linear warm-up over 100 steps, then cosine decay to 5 %."""
    if step < 100:
        return (step + 1) / 100
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(step / total, 1.0)))


def _save_checkpoint(path: Path, model, opt, step: int, stream: SyntheticViews, history: list) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                "data": json.dumps(stream.state()), "history": json.dumps(history)}, tmp)
    os.replace(tmp, path)


def train_prior(cfg: TrainPriorConfig, resume: bool = False, progress: bool = True) -> dict:
    """Train and write ``cfg.out/weights.safetensors``; returns the final validation numbers."""
    cfg.validate()
    if cfg.data != "synthetic":
        raise CvdError(f"--data {cfg.data} is not supported", hint="use --data synthetic")
    device = select_device(cfg.device, cfg.threads)
    torch.manual_seed(cfg.seed)
    cfg.out.mkdir(parents=True, exist_ok=True)
    ckpt_path = cfg.out / "checkpoint.pt"
    model = PyDNet().to(device, memory_format=torch.channels_last)  # 1.8x faster on CPU than NCHW
    if cfg.init:
        load_into(model, cfg.init)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    stream = SyntheticViews(cfg.seed, cfg.width, cfg.height, cfg.views_per_scene)
    start, history = 0, []
    if resume and ckpt_path.is_file():
        ck = torch.load(ckpt_path, map_location=device, weights_only=True)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        start = int(ck["step"])
        stream.load_state(json.loads(ck["data"]))
        history = json.loads(ck["history"])
    elif ckpt_path.is_file():
        raise CvdError(f"{cfg.out} already holds a training run", hint="pass --resume to continue it, or choose another --out")
    (cfg.out / "config.json").write_text(json.dumps({k: str(v) for k, v in asdict(cfg).items()}, indent=1))
    val_images, val_depths = _validation_set(cfg)
    log = open(cfg.out / "log.jsonl", "a")
    t0 = time.time()
    bar = tqdm(total=cfg.steps, initial=start, desc="train-prior", unit="step", disable=not progress)
    model.train()
    running = None
    for step in range(start, cfg.steps):
        for g in opt.param_groups:
            g["lr"] = cfg.lr * _lr_factor(step, cfg.steps)
        images, depths = stream.batch(cfg.batch_size)
        images = images.to(device).contiguous(memory_format=torch.channels_last)
        loss = supervised_loss(model(images), depths.to(device))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        running = loss.item() if running is None else 0.95 * running + 0.05 * loss.item()
        bar.set_postfix(loss=f"{running:.4f}")
        bar.update(1)
        done = step + 1
        if done % cfg.val_every == 0 or done == cfg.steps:
            val = validate(model, val_images, val_depths, device)
            entry = {"step": done, "loss": running, "seconds": round(time.time() - t0, 1), **val}
            history.append(entry)
            log.write(json.dumps(entry) + "\n")
            log.flush()
            bar.write(f"step {done}: loss {running:.4f} val abs_rel {val['abs_rel']:.4f} delta1 {val['delta1']:.3f} "
                      f"(constant depth {val['constant_abs_rel']:.4f})")
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            _save_checkpoint(ckpt_path, model, opt, done, stream, history)
    bar.close()
    final = history[-1] if history else validate(model, val_images, val_depths, device)
    save_weights(model, cfg.out / "weights.safetensors", {
        "architecture": "PyDNet", "parameters": sum(p.numel() for p in model.parameters()),
        "command": cfg.command or " ".join(sys.argv), "data": cfg.data, "steps": cfg.steps,
        "batch_size": cfg.batch_size, "size": f"{cfg.width}x{cfg.height}", "seed": cfg.seed,
        "validation": final, "history": history, "date": time.strftime("%Y-%m-%d"),
    })
    return final
