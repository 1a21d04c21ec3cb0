"""Accuracy of the fine-tuning warm-start target by ground-truth depth band.

    python examples/warm_start_targets.py runs/bench_full/street [finetune.KEY=VALUE ...]
    python examples/warm_start_targets.py runs/s13_w10/street_653_60f --far-field 256

Reads a `cvd bench` clip folder (its `default/work` stages and `gt/depth`), builds the
warm-start target (`cvd.finetune.targets.triangulated_targets`) with the default fine-tuning config
plus the given overrides (e.g. `far_sigma_px=0` turns the far-field bound off), aligns it to the
ground truth by the median ratio on trusted pixels, and prints the target's AbsRel and delta1,
and its AbsRel and signed error per band, with the share of all pixels that lie in the band
outside 1.25x on trusted and on untrusted pixels (where delta1's misses come from).
``--far-field D`` also prints, for the pixels at least D metres away, what the flow says of them
(:func:`cvd.finetune.targets.far_field_inverse_depth`): the least-squares inverse depth and its
standard deviation over the true inverse depth (medians), grouped by the longest pair gap of
the frame, and the spread of the aligned prior there.
"""

import argparse
import glob
from pathlib import Path

import cv2
import numpy as np
import torch

from cvd.errors import CvdError
from cvd.finetune import FinetuneConfig
from cvd.finetune.clip import ClipTensors
from cvd.finetune.targets import far_field_inverse_depth, triangulated_targets
from cvd.flow import FlowStore
from cvd.pipeline import ProcessConfig, apply_settings, parse_override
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
    parser.add_argument("--far-field", type=float, default=None, metavar="D",
                        help="also analyse the flow's inverse depth on pixels at least D metres away")
    args = parser.parse_args()
    if args.far_field is not None and args.far_field <= 0:
        parser.error("--far-field must be a positive depth in metres")
    torch.set_num_threads(1)
    work = args.clip / "default" / "work"
    missing = [stage for stage in ("sfm", "flow", "prior") if not (work / stage).is_dir()]
    if missing or not (args.clip / "gt" / "depth").is_dir():
        parser.error(f"{args.clip} lacks default/work/{{sfm,flow,prior}} or gt/depth: give a clip folder of a cvd bench run")
    malformed = [text for text in args.overrides if "=" not in text or "." in text.partition("=")[0]]
    if malformed:
        parser.error(f"override {malformed[0]!r} is not KEY=VALUE with KEY a finetune setting, e.g. fit_max_std=0.3")
    config = ProcessConfig()
    try:
        for text in args.overrides:
            apply_settings(config, parse_override(f"finetune.{text}"), "override")
        config.finetune.validate()
    except CvdError as e:
        parser.error(f"{e.message} ({e.hint})" if e.hint else e.message)
    cfg = config.finetune
    clip = ClipTensors(Reconstruction.load(work / "sfm"), FlowStore(work / "flow"), PriorDepth.load(work / "prior"),
                       cfg, "cpu")
    target, trusted = (t.numpy() for t in triangulated_targets(clip, cfg))
    W, H = clip.size
    gt = np.stack([cv2.resize(np.load(p), (W, H), interpolation=cv2.INTER_NEAREST)
                   for p in sorted(glob.glob(str(args.clip / "gt" / "depth" / "*.npy")))])
    valid = (gt > 0) & np.isfinite(gt)
    scale = float(np.median(gt[valid & trusted] / target[valid & trusted]))
    ratio = target[valid] * scale / gt[valid]
    miss = np.zeros_like(valid)
    miss[valid] = np.maximum(ratio, 1 / ratio) >= 1.25
    print(f"trusted {trusted.mean():.3f}; target AbsRel / signed {_errors(target, gt, valid, scale)}, "
          f"delta1 {1 - miss[valid].mean():.3f}; prior {_errors(clip.prior.numpy(), gt, valid, scale)}")
    edges = np.percentile(gt[valid], [0, 25, 50, 75, 90, 100])
    for lo, hi in zip(edges[:-1], edges[1:]):
        band = valid & (gt >= lo) & (gt <= hi)
        print(f"gt {lo:7.2f}-{hi:7.2f} m: trusted {trusted[band].mean():.2f}  trusted {_errors(target, gt, band & trusted, scale)}"
              f"  untrusted {_errors(target, gt, band & ~trusted, scale)}"
              f"  misses trusted {np.mean(band & trusted & miss):.3f} untrusted {np.mean(band & ~trusted & miss):.3f}")
    if args.far_field is not None:
        _far_field(clip, cfg, gt, valid & (gt >= args.far_field), scale)


def _far_field(clip: ClipTensors, cfg: FinetuneConfig, gt: np.ndarray, far: np.ndarray, scale: float) -> None:
    if not far.any():
        print("no pixel that far")
        return
    inverse_depth, std, _ = (t.numpy() for t in far_field_inverse_depth(clip, cfg))
    truth = np.where(far, scale / np.where(gt > 0, gt, 1), np.nan)  # the true inverse depth in SfM units
    longest = np.zeros(len(gt), int)
    for i, j in clip.pairs:
        longest[i], longest[j] = max(longest[i], j - i), max(longest[j], j - i)
    print(f"pixels >= {np.min(gt[far]):.0f} m: {far.mean():.3f} of all")
    for gap in sorted(set(longest)):
        m = far & (longest == gap)[:, None, None]
        if m.any():
            print(f"  frames whose longest pair gap is {gap:2d}: least-squares inverse depth "
                  f"{np.median(inverse_depth[m] / truth[m]):.2f}x the truth, std {np.median(std[m] / truth[m]):.2f}x")
    ratio = clip.prior.numpy()[far] * scale / gt[far]
    print("  aligned prior's depth over the truth: " + ", ".join(
        f"p{q} {np.percentile(ratio, q):.2f}" for q in (10, 50, 90)))


if __name__ == "__main__":
    main()
