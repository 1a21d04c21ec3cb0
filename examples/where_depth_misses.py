"""Where a result's depth misses delta1 (outside 1.25x of the truth), on a rendered clip.

    python examples/where_depth_misses.py runs/s25_accept/street_703_60f
    python examples/where_depth_misses.py runs/s25_accept/street_703_60f --far-flow 256

Reads a `cvd bench` clip folder (`METHOD/` and `gt/`), aligns the result with one scale per
sequence as `cvd eval` does and prints, as shares of all pixels: the misses per ground-truth
depth band, too near and too far apart, and the misses within 1-16 pixels of a depth edge of
the ground truth (neighbours more than 2.7x apart in depth: log-depth Sobel response above 1).
``--far-flow D`` also compares the stored DIS flow of every pair with the flow that the true
depth and poses give, on the pixels at least D metres away: the error along the direction of
the parallax over the true parallax (positive: the flow sees more parallax, so the point looks
nearer), grouped by the pair's gap and by the distance in pixels to nearer content.
"""

import argparse
from pathlib import Path

import cv2
import numpy as np

from cvd.errors import CvdError
from cvd.metrics import flows_with_truth, match_frames, median_scale
from cvd.result import ResultFolder

BANDS = (0, 8, 16, 32, 64, 128, 256, np.inf)
EDGE_DISTANCES = (1, 2, 4, 8, 16)
NEAR_CONTENT_PX = (0, 5, 15, 40, np.inf)
MIN_PARALLAX_PX = 0.3  # flow pixels: below it the direction of the parallax is not defined well


def _misses(pred: ResultFolder, gt: ResultFolder) -> None:
    m = match_frames(pred, gt)
    p, g = np.stack(m.pred_depth), np.stack(m.gt_depth)
    valid = np.isfinite(p) & np.isfinite(g) & (p > 0) & (g > 0)
    ratio = np.where(valid, p * median_scale(m.pred_depth, m.gt_depth) / np.where(valid, g, 1), 1.0)
    near, far = valid & (ratio < 1 / 1.25), valid & (ratio > 1.25)
    print(f"delta1 {1 - np.mean(near | far) / np.mean(valid):.4f}; outside 1.25x {np.mean(near | far):.4f} of the pixels")
    print("ground truth      pixels  too near  too far")
    for lo, hi in zip(BANDS[:-1], BANDS[1:]):
        band = valid & (g >= lo) & (g < hi)
        if band.any():
            name = f"{lo:g}-{hi:g} m" if np.isfinite(hi) else f">= {lo:g} m"
            print(f"  {name:<14s} {band.mean():7.3f} {np.mean(band & near):9.4f} {np.mean(band & far):8.4f}")
    log = np.log(np.where(g > 0, g, 1.0)).astype(np.float32)
    edges = np.stack([(np.abs(cv2.Sobel(d, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(d, cv2.CV_32F, 0, 1))) > 1.0 for d in log])
    for r in EDGE_DISTANCES:
        kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        close = np.stack([cv2.dilate(e.astype(np.uint8), kernel) > 0 for e in edges]) & valid
        print(f"within {r:2d} px of a depth edge: {close.mean():.3f} of the pixels, {np.mean(close & (near | far)):.4f} outside")


def _far_flow(clip: Path, method: str, far_m: float) -> None:
    rows: dict[tuple, list] = {}
    for pair in flows_with_truth(clip / method / "work" / "flow", clip / method, clip / "gt", at_infinity=True):
        parallax = pair["true_flow"] - pair["flow_at_infinity"]
        size = np.linalg.norm(parallax, axis=-1)
        along = ((pair["flow"] - pair["true_flow"]) * parallax).sum(-1) / np.maximum(size, 1e-9) ** 2
        far = pair["depth"] >= far_m
        distance = cv2.distanceTransform(far.astype(np.uint8), cv2.DIST_L2, 3)
        for lo, hi in zip(NEAR_CONTENT_PX[:-1], NEAR_CONTENT_PX[1:]):
            keep = far & pair["mask"] & (size > MIN_PARALLAX_PX) & (distance >= lo) & (distance < hi)
            rows.setdefault((pair["gap"], lo, hi), []).append(along[keep])
    print(f"flow error along the parallax over the parallax, pixels >= {far_m:g} m with more than "
          f"{MIN_PARALLAX_PX} px of it: median (p25, p75)")
    for (gap, lo, hi), parts in sorted(rows.items()):
        e = np.concatenate(parts)
        if e.size:
            name = f"{lo:g}-{hi:g} px" if np.isfinite(hi) else f">= {lo:g} px"
            print(f"  gap {gap:2d}, {name:<9s} from nearer content: {np.median(e):+.2f} "
                  f"({np.percentile(e, 25):+.2f}, {np.percentile(e, 75):+.2f}), {e.size} pixels")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clip", type=Path, help="a clip folder of a cvd bench run (holds METHOD/ and gt/)")
    parser.add_argument("--method", default="default", help="the result folder inside the clip (default: default)")
    parser.add_argument("--far-flow", type=float, default=None, metavar="D",
                        help="also measure the flow's error on pixels at least D metres away")
    args = parser.parse_args()
    if args.far_flow is not None and args.far_flow <= 0:
        parser.error("--far-flow must be a positive depth in metres")
    try:
        pred, gt = ResultFolder(args.clip / args.method).require(), ResultFolder(args.clip / "gt").require()
        _misses(pred, gt)
        if args.far_flow is not None:
            _far_flow(args.clip, args.method, args.far_flow)
    except CvdError as e:
        parser.error(f"{e.message} ({e.hint})" if e.hint else e.message)


if __name__ == "__main__":
    main()
