"""The flow stage's DIS flow on real RGB-D pairs under exposure change, noise and blur.

    python examples/flow_on_rgbd.py ../shared/data/real_rgbd/7scenes_kitchen --color-intrinsics 525,525,320,240

Pairs (START, START + GAP) every ``--every`` frames for each ``--gaps`` value, at the pipeline's
``--size``, scored against the flow that the sensor depth and the poses induce: the share of
vectors that pass the forward-backward check, the share of those more than 3 px off, their median
error. Each row perturbs the recorded frames in one way, with and without
:func:`cvd.flow.match_exposure`. Results: docs/notes/2026-12-22-flow-exposure.md.
"""

import argparse
from pathlib import Path

import cv2
import numpy as np

from cvd.flow import FlowConfig, flow_estimator, forward_backward_mask, match_exposure
from cvd.rgbd import RgbdConfig, read_rgbd


def scaled(img: np.ndarray, gain: float) -> np.ndarray:
    return np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)


def noisy(img: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    return np.clip(img.astype(np.float32) + rng.normal(0, sigma, img.shape), 0, 255).astype(np.uint8)


def line_blur(img: np.ndarray, length: int = 7) -> np.ndarray:
    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2] = 1.0 / length
    return cv2.filter2D(img, -1, kernel)


def perturbations(rng: np.random.Generator) -> dict:
    """name -> (frame a, frame b) -> the frames DIS sees."""
    return {
        "as recorded": lambda a, b: (a, b),
        "as recorded, matched": lambda a, b: (a, match_exposure(a, b)),
        "gain x1.15": lambda a, b: (a, scaled(b, 1.15)),
        "gain x1.15, matched": lambda a, b: (a, match_exposure(a, scaled(b, 1.15))),
        "gain x0.85": lambda a, b: (a, scaled(b, 0.85)),
        "gain x1.3": lambda a, b: (a, scaled(b, 1.3)),
        "gain x1.3, matched": lambda a, b: (a, match_exposure(a, scaled(b, 1.3))),
        "noise sigma 4": lambda a, b: (noisy(a, 4, rng), noisy(b, 4, rng)),
        "noise sigma 8": lambda a, b: (noisy(a, 8, rng), noisy(b, 8, rng)),
        "second frame line-blurred 7 px": lambda a, b: (a, line_blur(b)),
    }


def induced_flow(seq, K: np.ndarray, size: tuple[int, int], i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 2) flow from frame i to j that i's sensor depth and the poses give, and where depth exists."""
    W, H = size
    depth = cv2.resize(seq.read_depth(i), size, interpolation=cv2.INTER_NEAREST)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    points = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)]) * depth.ravel()
    j_from_i = np.linalg.inv(seq.world_from_cam[j]) @ seq.world_from_cam[i]
    q = K @ (j_from_i[:3, :3] @ points + j_from_i[:3, 3:])
    with np.errstate(divide="ignore", invalid="ignore"):
        flow = np.stack([q[0] / q[2] - u.ravel(), q[1] / q[2] - v.ravel()], -1)
    return flow.reshape(H, W, 2).astype(np.float32), depth > 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rgbd", type=Path, help="RGB-D folder (as cvd eval reads it)")
    ap.add_argument("--color-intrinsics", default=None, help="FX,FY,CX,CY of the colour camera")
    ap.add_argument("--size", default="384x288", help="flow resolution WxH (default: 384x288)")
    ap.add_argument("--every", type=int, default=60, help="a pair every N frames (default: 60)")
    ap.add_argument("--gaps", type=int, nargs="+", default=[1, 4, 8], help="frame gaps (default: 1 4 8)")
    args = ap.parse_args()
    intr = tuple(float(x) for x in args.color_intrinsics.split(",")) if args.color_intrinsics else None
    seq = read_rgbd(args.rgbd, RgbdConfig(color_intrinsics=intr))
    size = tuple(int(x) for x in args.size.split("x"))
    K = seq.K_color.copy()
    K[:2] *= size[0] / seq.color_size[0]
    estimate = flow_estimator(FlowConfig())
    grey = lambda k: cv2.resize(cv2.imread(str(seq.color[k]), cv2.IMREAD_GRAYSCALE), size, interpolation=cv2.INTER_AREA)
    rows = {name: [] for name in perturbations(np.random.default_rng(0))}
    for start in range(0, len(seq) - max(args.gaps), args.every):
        for gap in args.gaps:
            truth, known = induced_flow(seq, K, size, start, start + gap)
            for name, perturb in perturbations(np.random.default_rng(start * 100 + gap)).items():
                a, b = perturb(grey(start), grey(start + gap))
                f_ab, f_ba = estimate(a, b), estimate(b, a)
                passes = forward_backward_mask(f_ab, f_ba, 1.0, 0.05)
                error = np.linalg.norm(f_ab - truth, axis=-1)[known & passes]
                rows[name].append((passes.mean(), (error > 3).mean(), np.median(error)))
    print(f"{'frames given to DIS':34s} passes  wrong   median px   ({len(rows['as recorded'])} pairs)")
    for name, values in rows.items():
        passes, wrong, median = np.mean(values, axis=0)
        print(f"{name:34s} {passes:.3f}   {wrong:.4f}  {median:.3f}")


if __name__ == "__main__":
    main()
