"""Accuracy of the fine-tuning warm-start target by ground-truth depth band.

    python examples/warm_start_targets.py runs/bench_full/street [finetune.KEY=VALUE ...]

Reads a `cvd bench` clip folder (its `default/work` stages and `gt/depth`), builds the
warm-start target (`cvd.finetune.triangulated_targets`) with the default fine-tuning config
plus the given overrides (e.g. `far_sigma_px=0` turns the far-field bound off), aligns it to the
ground truth by the median ratio on trusted pixels, and prints AbsRel and signed error per band.
"""

import argparse
import glob
from pathlib import Path

import cv2
import numpy as np
import torch

from cvd.finetune import ClipTensors, FinetuneConfig, triangulated_targets
from cvd.flow import FlowStore
from cvd.prior import PriorDepth
from cvd.sfm import Reconstruction


def _errors(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, scale: float) -> str:
    if not mask.any():
        return "   -      -   "
    rel = (pred[mask] * scale - gt[mask]) / gt[mask]
    return f"{np.abs(rel).mean():.3f} {rel.mean():+.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clip", type=Path, help="a clip folder of a cvd bench run (holds default/ and gt/)")
    parser.add_argument("overrides", nargs="*", help="FinetuneConfig fields as KEY=VALUE")
    args = parser.parse_args()
    torch.set_num_threads(1)
    work = args.clip / "default" / "work"
    cfg = FinetuneConfig()
    for text in args.overrides:
        key, value = text.split("=", 1)
        setattr(cfg, key, type(getattr(cfg, key))(value))
    clip = ClipTensors(Reconstruction.load(work / "sfm"), FlowStore(work / "flow"), PriorDepth.load(work / "prior"),
                       cfg, "cpu")
    target, trusted = (t.numpy() for t in triangulated_targets(clip, cfg))
    W, H = clip.size
    gt = np.stack([cv2.resize(np.load(p), (W, H), interpolation=cv2.INTER_NEAREST)
                   for p in sorted(glob.glob(str(args.clip / "gt" / "depth" / "*.npy")))])
    valid = (gt > 0) & np.isfinite(gt)
    scale = float(np.median(gt[valid & trusted] / target[valid & trusted]))
    print(f"trusted {trusted.mean():.3f}; target AbsRel / signed {_errors(target, gt, valid, scale)}; "
          f"prior {_errors(clip.prior.numpy(), gt, valid, scale)}")
    edges = np.percentile(gt[valid], [0, 25, 50, 75, 90, 100])
    for lo, hi in zip(edges[:-1], edges[1:]):
        band = valid & (gt >= lo) & (gt <= hi)
        print(f"gt {lo:7.2f}-{hi:7.2f} m: trusted {trusted[band].mean():.2f}  trusted {_errors(target, gt, band & trusted, scale)}"
              f"  untrusted {_errors(target, gt, band & ~trusted, scale)}")


if __name__ == "__main__":
    main()
