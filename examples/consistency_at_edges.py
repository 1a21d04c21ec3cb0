"""How much of a result's multi-view consistency error lies at depth edges.

    python examples/consistency_at_edges.py runs/s11b_accept/orbit_642_60f/default runs/s11b_accept/orbit_642_60f/gt

Scores the result like ``cvd eval`` (one depth scale per sequence, ground-truth poses and
visibility), then splits each gap's pixels three ways: within ``--band`` pixels of a depth
edge of the ground truth (a log-depth Sobel gradient above ``--edge``) in the source frame;
not there, but within the band of an edge in the other frame at the pixel's true position
there (where a soft edge of the other frame's depth is sampled); neither. It prints the share
of pixels and of the error in each, their mean error, and AbsRel near and away from the edges.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from cvd import geometry, metrics
from cvd.errors import CvdError
from cvd.result import ResultFolder


def edge_masks(gt: list[np.ndarray], edge: float, band: int) -> np.ndarray:
    """(N, H, W) pixels within ``band`` pixels of a ground-truth depth edge."""
    out = []
    for depth in gt:
        log = np.log(np.maximum(depth, 1e-6)).astype(np.float32)
        grad = np.hypot(cv2.Sobel(log, cv2.CV_32F, 1, 0), cv2.Sobel(log, cv2.CV_32F, 0, 1))
        out.append(cv2.dilate((grad > edge).astype(np.uint8), np.ones((2 * band + 1, 2 * band + 1), np.uint8)) > 0)
    return np.stack(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("result", type=Path, help="a cvd process result folder")
    ap.add_argument("gt", type=Path, help="the ground-truth folder of the same clip (cvd synth)")
    ap.add_argument("--edge", type=float, default=0.5, help="log-depth gradient of an edge (default: 0.5)")
    ap.add_argument("--band", type=int, default=7, help="pixels either side of an edge (default: 7)")
    args = ap.parse_args()
    if args.band < 0:
        ap.error("--band must be >= 0")
    try:
        pred, gt = ResultFolder(args.result).require(), ResultFolder(args.gt).require()
    except CvdError as e:
        ap.error(str(e))
    m = metrics.match_frames(pred, gt)
    scale = metrics.median_scale(m.pred_depth, m.gt_depth)
    D = torch.from_numpy(np.stack(m.pred_depth).astype(np.float64)) * scale
    G = torch.from_numpy(np.stack(m.gt_depth).astype(np.float64))
    K, P = torch.from_numpy(m.K), torch.from_numpy(m.gt_poses)
    near = torch.from_numpy(edge_masks(m.gt_depth, args.edge, args.band))
    for gap in metrics.CONSISTENCY_GAPS:
        i = torch.arange(0, len(D) - gap)
        j = i + gap
        j_from_i = geometry.relative_pose(P[i], P[j])
        err, ok = metrics.pair_consistency(D[i], D[j], G[i], G[j], K[i], K[j], j_from_i)
        uv, _ = geometry.reproject(G[i], K[i], K[j], j_from_i)  # the true position in frame j
        near_j = geometry.sample(near[j][:, None].double(), uv, mode="nearest")[:, 0] > 0.5
        groups = {"source edges": near[i], "other frame's edges only": near_j & ~near[i],
                  "neither": ~near_j & ~near[i]}
        shares = [f"{name} {float((ok & g).sum() / ok.sum()):.0%} of the pixels, "
                  f"{float(err[ok & g].sum() / err[ok].sum()):.0%} of the error (mean {err[ok & g].mean():.4f})"
                  for name, g in groups.items()]
        print(f"gap {gap:2d}: error {err[ok].mean():.4f}; " + "; ".join(shares))
    valid = G > 0
    abs_rel = (D - G).abs() / G.clamp_min(1e-12)
    print(f"AbsRel near edges {abs_rel[valid & near].mean():.4f}, elsewhere {abs_rel[valid & ~near].mean():.4f}")


if __name__ == "__main__":
    main()
