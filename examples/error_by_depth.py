"""Where a result's depth error lies by distance: AbsRel and δ1 per ground-truth depth band.

    python examples/error_by_depth.py runs/s13_accept/street_653_60f/default runs/s13_accept/street_653_60f/gt

Scores the result like ``cvd eval`` (one depth scale per sequence), then bins the valid pixels
of all frames by their ground-truth depth (bands doubling from ``--first`` metres) and prints,
per band, its share of the pixels, the share of all pixels that lie there outside 1.25x (what
δ1 misses), its AbsRel and its part of the whole AbsRel, and the median ratio of prediction to
truth (below 1: too near).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cvd import metrics
from cvd.errors import CvdError
from cvd.result import ResultFolder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("result", type=Path, help="a cvd process result folder")
    ap.add_argument("gt", type=Path, help="the ground-truth folder of the same clip (cvd synth)")
    ap.add_argument("--first", type=float, default=2.0, help="upper edge of the first band in metres (default: 2)")
    ap.add_argument("--bands", type=int, default=9, help="number of bands; the last is open-ended (default: 9)")
    args = ap.parse_args()
    if args.first <= 0 or args.bands < 1:
        ap.error("--first must be positive and --bands at least 1")
    try:
        pred, gt = ResultFolder(args.result).require(), ResultFolder(args.gt).require()
    except CvdError as e:
        ap.error(str(e))
    m = metrics._match(pred, gt)
    scale = metrics.median_scale(m.pred_depth, m.gt_depth)
    P, G = np.stack(m.pred_depth) * scale, np.stack(m.gt_depth)
    valid = np.isfinite(P) & (P > 0) & (G > 0)
    p, g = P[valid], G[valid]
    rel = np.abs(p - g) / g
    outside = np.maximum(p / g, g / p) >= 1.25
    print(f"{valid.sum()} pixels, scale {scale:.4g}: AbsRel {rel.mean():.4f}, δ1 {1 - outside.mean():.4f}")
    print(f"{'gt depth (m)':>16} {'pixels':>7} {'outside 1.25x':>14} {'AbsRel':>7} {'of AbsRel':>10} {'median ratio':>13}")
    edges = [0.0] + [args.first * 2**k for k in range(args.bands - 1)] + [np.inf]
    for lo, hi in zip(edges[:-1], edges[1:]):
        band = (g >= lo) & (g < hi)
        if not band.any():
            continue
        name = f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">= {lo:g}"
        print(f"{name:>16} {band.mean():7.1%} {np.mean(outside & band):14.1%} {rel[band].mean():7.3f} "
              f"{rel[band].sum() / len(g):10.4f} {np.median(p[band] / g[band]):13.3f}")


if __name__ == "__main__":
    main()
