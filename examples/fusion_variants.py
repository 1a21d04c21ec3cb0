"""View fusion settings scored on one fine-tuned run, without fine-tuning again.

    python examples/fusion_variants.py runs/s18/orbit_692_60f 1:8 3:16 3:16:0.05
    python examples/fusion_variants.py runs/s33_accept/orbit_742_60f 3:16 4:16:0.15 --edge-steepness 0 16
    python examples/fusion_variants.py runs/s34_fresh/orbit_762_60f 4:16:0.15 --edge-pick-gap 0 4

Reads a `cvd bench` / `examples/bench_process.py` clip folder (its `default/work` stages and
`gt/`), predicts every frame's depth again with the fine-tuned weights in
`default/work/finetune` (and the run's own fine-tuning settings, or each `--edge-steepness`
given), picks the depth of its edge pixels by colour with each `--edge-pick-gap` given
(:func:`cvd.finetune.postprocess.pick_edge_depths`; by default the run's own setting), and scores
it unfused and fused with each ROUNDS:MAX_GAP[:TOLERANCE] variant
(:func:`cvd.finetune.postprocess.fuse_views`; tolerance 0.1 unless given) against the ground
truth: AbsRel and δ1 with one scale per sequence, the consistency error overall and per gap
(1 / 4 / 16, as `cvd eval`), the same error at gaps 3 / 24 / 32, which no fusion round pairs
directly, and the fusion's time.
"""

import argparse
import json
import time
from pathlib import Path

import torch

from cvd.finetune import FinetuneConfig
from cvd.finetune.clip import ClipTensors, frame_images
from cvd.finetune.postprocess import fuse_views, pick_edge_depths
from cvd.finetune.stage import predict_at
from cvd.flow import FlowStore
from cvd.metrics import evaluate
from cvd.models.weights import load_into
from cvd.prior import PriorDepth, build_prior
from cvd.sfm import Reconstruction


def variant(text: str) -> tuple[int, int, float]:
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"expected ROUNDS:MAX_GAP[:TOLERANCE], got {text!r}")
    rounds, gap, tol = int(parts[0]), int(parts[1]), float(parts[2]) if len(parts) == 3 else 0.1
    if rounds < 1 or gap < 1 or not 0 < tol < 1:
        raise argparse.ArgumentTypeError(f"rounds and max gap must be >= 1 and the tolerance in (0, 1): {text!r}")
    return rounds, gap, tol


UNFUSED_GAPS = (3, 24, 32)


def line(name: str, run: Path, gt: Path, depth: torch.Tensor) -> str:
    m = evaluate(run, gt, depth.numpy())
    seq, c = m["depth"]["sequence"], m["consistency"]
    other = evaluate(run, gt, depth.numpy(), UNFUSED_GAPS)["consistency"]
    gaps = lambda c: " / ".join(f"{v:.4f}" for v in c["per_gap"].values())
    return (f"{name:<22} AbsRel {seq['abs_rel']:.4f}  δ1 {seq['delta1']:.3f}  consistency {c['mean']:.4f} "
            f"(gaps {gaps(c)}; gaps 3 / 24 / 32: {gaps(other)})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clip", type=Path, help="a clip folder of a benchmark run (holds default/ and gt/)")
    parser.add_argument("variants", nargs="+", type=variant, help="ROUNDS:MAX_GAP[:TOLERANCE]")
    parser.add_argument("--edge-steepness", type=float, nargs="+", metavar="K",
                        help="upsample with each of these finetune.edge_steepness values in turn (0: plain "
                             "bilinear); default: the run's own setting")
    parser.add_argument("--edge-pick-gap", type=int, nargs="+", metavar="G",
                        help="pick the edge pixels' depth by colour over the frames up to G before and after, "
                             "with each of these finetune.edge_pick_gap values in turn (0: off); default: the "
                             "run's own setting")
    args = parser.parse_args()
    if args.edge_steepness and min(args.edge_steepness) < 0:
        parser.error("--edge-steepness values must be >= 0")
    if args.edge_pick_gap and min(args.edge_pick_gap) < 0:
        parser.error("--edge-pick-gap values must be >= 0")
    run, gt = args.clip / "default", args.clip / "gt"
    weights = run / "work" / "finetune" / "windows" / "0.safetensors"
    if not weights.is_file() or not (run / "report.json").is_file():
        parser.error(f"{run} is not a finished run with fine-tuned weights ({weights})")
    report = json.loads((run / "report.json").read_text())
    work, config = run / "work", report["config"]
    if len(report["stages"]["finetune"].get("windows") or [None]) > 1:
        parser.error(f"{run} was fine-tuned in windows of keyframes; this script takes one network")
    prior = PriorDepth.load(work / "prior")
    rec = Reconstruction.load(work / "sfm")
    cfg = FinetuneConfig(**{"edge_steepness": 0.0, "edge_pick_gap": 0, **config["finetune"]})  # older runs: off
    clip = ClipTensors(rec, FlowStore(work / "flow"), prior, cfg, "cpu")
    model = build_prior(config["prior"]["name"])
    load_into(model, weights)
    cams = rec.cameras
    K, poses = torch.from_numpy(cams.intrinsics()).float(), torch.from_numpy(cams.poses()).float()
    images = frame_images(rec, (cams.width, cams.height))
    for steepness in args.edge_steepness or [cfg.edge_steepness]:
        upsampled, near, far = predict_at(model, clip, prior.scale, (cams.height, cams.width), steepness)
        for pick_gap in args.edge_pick_gap or [cfg.edge_pick_gap]:
            depth, picked, seconds = upsampled, 0.0, 0.0
            if pick_gap > 0:
                t0 = time.perf_counter()
                depth, picked = pick_edge_depths(upsampled, near, far, images, K, poses, pick_gap, cfg.edge_pick_margin)
                seconds = time.perf_counter() - t0
            print(f"edge steepness {steepness:g}, edge pick gap {pick_gap} ({100 * picked:.1f} % of the pixels "
                  f"picked, {seconds:.1f} s)")
            print(line("unfused", run, gt, depth))
            for rounds, gap, tol in args.variants:
                t0 = time.perf_counter()
                fused, views = fuse_views(depth, K, poses, gap, tol, rounds)
                seconds = time.perf_counter() - t0
                print(line(f"{rounds} x gaps 1-{gap}, {tol:g}", run, gt, fused) + f"  views {views:.1f}, {seconds:.1f} s")


if __name__ == "__main__":
    main()
