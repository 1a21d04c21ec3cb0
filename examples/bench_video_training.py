"""Self-supervised adaptation of the prior to unlabeled clips (``cvd train-prior --data video``),
measured on held-out rendered clips with exact depth.

    python examples/bench_video_training.py --out runs/bench_video --steps 300

Renders training clips (room, orbit, street; seeds 801-803) and held-out clips of the same kinds
(seeds 811-813), trains from the shipped PyD-Net weights on the training clips' frames only -- once
with the pose network and once with the clips' exact poses (what ``cvd process`` results give,
``--poses-from sfm``) -- and scores the per-frame prior on the held-out clips before and after
(AbsRel and delta1 with one scale per sequence, as ``cvd eval``). Prints the table and the
held-out photometric loss at every validation. ``--start untrained`` starts from a randomly
initialised PyD-Net instead (seed 0), to show what self-supervision alone learns.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from cvd.metrics import evaluate
from cvd.models import build_prior
from cvd.models.weights import DEFAULT_WEIGHTS, save_weights
from cvd.result import ResultFolder

TRAIN = [("room", 801), ("orbit", 802), ("street", 803)]
HELD_OUT = [("room", 811), ("orbit", 812), ("street", 813)]


def cvd(*args) -> None:
    subprocess.run([sys.executable, "-m", "cvd", *map(str, args)], check=True, capture_output=True)


def render(folder: Path, scene: str, seed: int, frames: int) -> Path:
    if not ResultFolder(folder).is_complete():
        cvd("synth", folder, "--scene", scene, "--frames", frames, "--size", "320x180", "--seed", seed,
            "--overwrite", "--quiet")
    return folder


def held_out_scores(weights: Path, clips: list[Path], out: Path) -> list[dict]:
    rows = []
    for gt in clips:
        pred = out / gt.name
        cvd("predict", gt / "frames", "--out", pred, "--weights", weights, "--depth-long-side", 320,
            "--overwrite", "--quiet")
        d = evaluate(pred, gt)["depth"]["sequence"]
        rows.append({"clip": gt.name, "abs_rel": d["abs_rel"], "delta1": d["delta1"]})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_video"))
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--frames", type=int, default=40, help="frames per rendered clip")
    ap.add_argument("--lr", type=float, default=5e-5)
    ap.add_argument("--start", choices=("shipped", "untrained"), default="shipped",
                    help="starting depth weights: the shipped PyD-Net or a random initialisation")
    args = ap.parse_args()
    start = DEFAULT_WEIGHTS
    if args.start == "untrained":
        start = args.out / "untrained.safetensors"
        torch.manual_seed(0)
        net = build_prior("pydnet")
        save_weights(net, start, {"architecture": type(net).__name__, "note": "random initialisation, seed 0"})
    train_dir = args.out / "train_clips"
    for scene, seed in TRAIN:
        render(train_dir / f"{scene}_{seed}", scene, seed, args.frames)
    held = [render(args.out / "held_out" / f"{scene}_{seed}", scene, seed, args.frames) for scene, seed in HELD_OUT]
    results = {"start": args.start, "before": held_out_scores(start, held, args.out / "pred_before")}
    for poses in ("network", "sfm"):
        run = args.out / f"run_{poses}"
        if not (run / "weights.safetensors").is_file():
            cvd("train-prior", "--data", "video", train_dir, "--poses-from", poses, "--weights", start,
                "--steps", args.steps, "--lr", args.lr, "--batch-size", 4, "--size", "320x192", "--val-every", 50,
                "--out", run, "--quiet", "--resume")
        log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
        results[poses] = held_out_scores(run / "weights.safetensors", held, args.out / f"pred_{poses}")
        results[f"{poses}_curve"] = [(e["step"], e["video_loss"]) for e in log]
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print("| held-out clip | before AbsRel / δ1 | pose network | SfM poses |")
    print("| --- | --- | --- | --- |")
    for k, gt in enumerate(held):
        cell = lambda r: f"{r[k]['abs_rel']:.3f} / {r[k]['delta1']:.3f}"
        print(f"| {gt.name} | {cell(results['before'])} | {cell(results['network'])} | {cell(results['sfm'])} |")
    mean = lambda rows: np.mean([r["abs_rel"] for r in rows])
    print(f"| mean AbsRel | {mean(results['before']):.3f} | {mean(results['network']):.3f} | {mean(results['sfm']):.3f} |")
    for poses in ("network", "sfm"):
        print(f"held-out photometric loss ({poses}): " + ", ".join(f"{s}: {v:.4f}" for s, v in results[f"{poses}_curve"]))


if __name__ == "__main__":
    main()
