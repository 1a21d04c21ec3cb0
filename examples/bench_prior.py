"""Benchmark of a depth prior alone: accuracy on unseen rendered clips, depth ordering on
real KITTI frames, inference speed and memory.

    python examples/bench_prior.py --weights cvd/models/weights/pydnet_default.safetensors --out runs/bench_prior
    python examples/bench_prior.py --prior fastmde --speed-only      # untrained: speed and memory only

Accuracy: per-frame prior depth (``cvd predict``) scored by ``cvd eval`` with one scale per
sequence, next to a constant-depth baseline under the same alignment, on 60-frame 640x360 clips
of each scene kind (seeds never used in training: training draws seeds >= 10 000 000).
KITTI: on how many frames the mean predicted disparity of the bottom fifth exceeds the top fifth's.
Writes a contact sheet (frame | depth, each row normalised on its own) to OUT/kitti_contact_sheet.jpg.
Speed: ``cvd.bench.prior_speed`` in a fresh process: frames/s of batched inference at 384x224 (the prior stage's
batch size), and how much loading the model and running a batch raise the peak resident memory above the idle
interpreter (after imports).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from cvd.export import colorize
from cvd.metrics import evaluate
from cvd.bench import BenchPrior, prior_speed_in_subprocess
from cvd.models import PRIORS
from cvd.models.weights import DEFAULT_WEIGHTS
from cvd.prior import load_prior, predict_depth
from cvd.result import ResultFolder, read_image

KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "kitti_frames"


def cvd(*args):
    subprocess.run([sys.executable, "-m", "cvd.cli", *map(str, args)], check=True, capture_output=True)


def accuracy(prior: str, weights: Path, out: Path, seeds: list[int]) -> list[dict]:
    rows = []
    for scene in ("room", "orbit", "street"):
        for seed in seeds:
            gt, pred = out / f"{scene}_{seed}_gt", out / f"{scene}_{seed}_prior"
            if not ResultFolder(gt).is_complete():
                cvd("synth", gt, "--scene", scene, "--frames", 60, "--seed", seed, "--overwrite", "--quiet")
            cvd("predict", gt / "frames", "--out", pred, "--prior", prior, "--weights", weights, "--overwrite", "--quiet")
            m = evaluate(pred, gt)
            gts = [ResultFolder(gt).read_depth(f.name) for f in ResultFolder(gt).read_cameras().frames]
            g = np.concatenate([x[x > 0] for x in gts])
            const = float(np.mean(np.abs(np.median(g) - g) / g))
            rows.append({"scene": scene, "seed": seed, "abs_rel": m["depth"]["sequence"]["abs_rel"],
                         "delta1": m["depth"]["sequence"]["delta1"], "consistency": m["consistency"]["mean"],
                         "constant_abs_rel": const, "per_frame_abs_rel": m["depth"]["per_frame"]["abs_rel"]})
            print(f"{scene:6s} {seed:4d}  AbsRel {rows[-1]['abs_rel']:.3f}  delta1 {rows[-1]['delta1']:.3f}  "
                  f"consistency {rows[-1]['consistency']:.4f}  constant-depth AbsRel {const:.3f}", flush=True)
    return rows


def kitti_ordering(model, sheet: Path) -> dict | None:
    if not KITTI.is_dir():
        return None
    wins, total, rows = 0, 0, []
    for path in sorted(KITTI.glob("*.png")):
        img = read_image(path)
        h, w = img.shape[:2]
        small = torch.nn.functional.interpolate(torch.from_numpy(img).permute(2, 0, 1)[None].float(),
                                                size=(round(h * 384 / w), 384), mode="area")[0].permute(1, 2, 0)
        rgb = small.round().byte().numpy()
        depth = predict_depth(model, [rgb])[0]
        disp = 1.0 / depth
        fifth = disp.shape[0] // 5
        wins += disp[-fifth:].mean() > disp[:fifth].mean()
        total += 1
        lo, hi = np.percentile(disp, [2, 98])
        rows.append(np.concatenate([rgb, colorize(depth, lo, hi)], axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    cv2.imwrite(str(sheet), cv2.cvtColor(np.concatenate(rows), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    return {"bottom_nearer": int(wins), "frames": total, "contact_sheet": str(sheet)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--prior", default="pydnet", choices=list(PRIORS))
    ap.add_argument("--weights", type=Path, default=None, help="default: the shipped weights (pydnet)")
    ap.add_argument("--speed-only", action="store_true", help="only speed and memory; untrained without --weights")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_prior"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[41, 42, 43])
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    untrained = args.speed_only and args.weights is None and args.prior != "pydnet"
    speed = prior_speed_in_subprocess(BenchPrior(args.prior, args.weights), untrained)
    results = {"prior": args.prior, **speed}
    print(f"{args.prior}: {speed['parameters'] / 1e6:.2f} M parameters; inference {speed['fps_384x224']:.1f} frames/s at "
          f"384x224 (batch {speed['batch']}); model + batch raise the peak resident memory by "
          f"{speed['inference_increase_mb']:.0f} MB over the idle interpreter")
    if not args.speed_only:
        model, _ = load_prior(args.weights, name=args.prior)
        results["kitti"] = kitti_ordering(model, args.out / "kitti_contact_sheet.jpg")
        print(f"KITTI: bottom fifth nearer than top fifth on {results['kitti']}")
        results["accuracy"] = accuracy(args.prior, args.weights or DEFAULT_WEIGHTS, args.out, args.seeds)
    name = "results.json" if not args.speed_only else f"speed_{args.prior}.json"
    (args.out / name).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
