"""The clip as fine-tuning reads it: frames, cameras, prior depth, flow and SfM points as tensors
at working resolution, and the batches of frame pairs the epochs train on."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..errors import EXIT_RECONSTRUCTION, CvdError
from ..flow import FlowStore
from ..geometry import rescale_intrinsics
from ..prior import PriorDepth, sparse_depth_samples
from ..result import read_image
from ..sfm import Reconstruction
from .config import FinetuneConfig


def frame_images(rec: Reconstruction, size: tuple[int, int]) -> torch.Tensor:
    """(N, 3, H, W) uint8 RGB frames of the reconstruction at ``size`` (W, H)."""
    imgs = [read_image(rec.image_path(f.name)) for f in rec.cameras.frames]
    imgs = [im if im.shape[1::-1] == tuple(size) else cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in imgs]
    return torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2)


def working_size(size: tuple[int, int], resolution: float) -> tuple[int, int]:
    """(w, h) the network trains and predicts at: ``resolution`` times the depth resolution ``size`` (W, H)."""
    return max(8, round(size[0] * resolution)), max(8, round(size[1] * resolution))


@dataclass(frozen=True)
class PairBatch:
    """Both directions of some of the clip's pairs, as 2P rows: row 2q is the q-th pair's first
    frame to its second, row 2q + 1 back."""

    src: list[int]  # (2P,) frame each row's flow starts in
    dst: list[int]  # (2P,) frame it ends in
    flow: torch.Tensor  # (2P, H, W, 2) float32 flow in working pixels
    mask: torch.Tensor  # (2P, H, W) bool: where the flow is valid


class ClipTensors:
    """Everything fine-tuning reads, at working resolution, as tensors on ``device``."""

    def __init__(self, rec: Reconstruction, store: FlowStore, prior: PriorDepth, cfg: FinetuneConfig, device):
        cams = rec.cameras
        W0, H0 = cams.width, cams.height
        self.size = working_size((W0, H0), cfg.resolution)
        W, H = self.size
        self.device = device
        self.images = frame_images(rec, self.size).float().div(255).to(device)
        self.K = torch.tensor(np.stack([rescale_intrinsics(f.K, (W0, H0), self.size) for f in cams.frames]),
                              dtype=torch.float32, device=device)
        self.poses = torch.tensor(cams.poses(), dtype=torch.float32, device=device)
        self.prior = torch.from_numpy(np.stack([cv2.resize(d, self.size, interpolation=cv2.INTER_AREA)
                                                for d in prior.depth])).to(device)
        sx, sy = W / W0, H / H0
        self.flow_scale = sx  # working pixels per pixel of the stored flow
        self.pairs, self.dropped = [], []
        flows, masks = [], []
        for i, j in store.pairs:
            if min(store.valid_fraction[(i, j)]) < cfg.min_valid_fraction:
                self.dropped.append((i, j))
                continue
            pf = store.load(i, j)
            for f, m in ((pf.flow_ij, pf.mask_ij), (pf.flow_ji, pf.mask_ji)):
                f = cv2.resize(f, self.size, interpolation=cv2.INTER_AREA) * np.float32([sx, sy])
                m = cv2.resize(m.astype(np.float32), self.size, interpolation=cv2.INTER_AREA) > 0.999
                flows.append(torch.from_numpy(f).half())
                masks.append(torch.from_numpy(m))
            self.pairs.append((i, j))
        if not self.pairs:
            raise CvdError("no frame pair has enough valid optical flow to fine-tune on",
                           hint="the clip has too little overlap between frames or too much motion blur",
                           code=EXIT_RECONSTRUCTION)
        self.flows = torch.stack(flows).to(device)  # (2P, H, W, 2): pair p is i->j at 2p, j->i at 2p+1
        self.masks = torch.stack(masks).to(device)
        self.sparse = []  # per frame (uv, z) of its SfM points, for the anchor term only
        for k in range(len(cams.frames) if cfg.anchor_weight > 0 else 0):
            uv, z = sparse_depth_samples(rec, k)
            uv = uv * np.float32([sx, sy]) + np.float32([0.5 * sx - 0.5, 0.5 * sy - 0.5])
            self.sparse.append((torch.tensor(uv, dtype=torch.float32, device=device),
                                torch.tensor(z, dtype=torch.float32, device=device)))

    def pair_batch(self, pair_ids: list[int]) -> PairBatch:
        """Both directions of the given pairs."""
        rows = torch.tensor([2 * p + d for p in pair_ids for d in (0, 1)], device=self.device)
        src = [self.pairs[p][d] for p in pair_ids for d in (0, 1)]
        dst = [self.pairs[p][1 - d] for p in pair_ids for d in (0, 1)]
        return PairBatch(src, dst, self.flows[rows].float(), self.masks[rows])
