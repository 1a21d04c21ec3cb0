"""Self-supervised adaptation of the prior to unlabeled clips (``cvd train-prior --data video``),
measured on held-out rendered clips with exact depth.

    python examples/bench_video_training.py --out runs/bench_video --steps 300

Renders clips of room, orbit and street (seeds 801-803, then 804-806 ... with ``--clips-per-kind``)
and trains from the shipped PyD-Net weights on the first ``--train-share`` of each clip's frames
only -- with the pose network and/or with the clips' exact poses (what ``cvd process`` results
give, ``--poses-from sfm``). It scores the per-frame prior before and after (AbsRel and delta1
with one scale per sequence, as ``cvd eval``) on two held-out sets: the rest of each clip (later
views of the footage it adapted to: the use of the mode) and new clips of the same kinds (seeds
811-813: other scenes). Prints the table and the held-out photometric loss at every validation.
``--start untrained`` starts from a randomly initialised PyD-Net instead (seed 0), to show what
self-supervision alone learns.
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
from cvd.result import ResultFolder, copy_frames

KINDS = ("room", "orbit", "street")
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
    ap.add_argument("--frames", type=int, default=60, help="frames per rendered clip")
    ap.add_argument("--train-share", type=float, default=0.67, help="share of each clip's frames to train on")
    ap.add_argument("--lr", type=float, default=5e-5)
    ap.add_argument("--frame-gap", type=int, default=1, help="cvd train-prior --frame-gap")
    ap.add_argument("--keep-prior", type=float, default=0.0, help="cvd train-prior --keep-prior")
    ap.add_argument("--clips-per-kind", type=int, default=1, help="training clips of each scene kind")
    ap.add_argument("--poses", nargs="+", choices=("network", "sfm"), default=["network", "sfm"],
                    help="the --poses-from variants to train")
    ap.add_argument("--start", choices=("shipped", "untrained"), default="shipped",
                    help="starting depth weights: the shipped PyD-Net or a random initialisation")
    args = ap.parse_args()
    start = DEFAULT_WEIGHTS
    if args.start == "untrained":
        start = args.out / "untrained.safetensors"
        torch.manual_seed(0)
        net = build_prior("pydnet")
        save_weights(net, start, {"architecture": type(net).__name__, "note": "random initialisation, seed 0"})
    train_dir, later = args.out / "train_clips", []
    for i in range(args.clips_per_kind):
        for k, scene in enumerate(KINDS):
            seed = 801 + 3 * i + k
            name = f"{scene}_{seed}"
            if not ResultFolder(args.out / "later_frames" / name).is_complete():
                full = ResultFolder(render(args.out / "rendered" / name, scene, seed, args.frames))
                n = round(args.train_share * args.frames)
                copy_frames(full, train_dir / name, 0, n)
                copy_frames(full, args.out / "later_frames" / name, n, args.frames)
            later.append(args.out / "later_frames" / name)
    held = later + [render(args.out / "held_out" / f"{scene}_{seed}", scene, seed, args.frames) for scene, seed in HELD_OUT]
    results = {"start": args.start, "before": held_out_scores(start, held, args.out / "pred_before")}
    for poses in args.poses:
        run = args.out / f"run_{poses}"
        if not (run / "weights.safetensors").is_file():
            cvd("train-prior", "--data", "video", train_dir, "--poses-from", poses, "--weights", start,
                "--steps", args.steps, "--lr", args.lr, "--frame-gap", args.frame_gap,
                "--keep-prior", args.keep_prior, "--batch-size", 4, "--size", "320x192", "--val-every", 50,
                "--out", run, "--quiet", "--resume")
        log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
        results[poses] = held_out_scores(run / "weights.safetensors", held, args.out / f"pred_{poses}")
        results[f"{poses}_curve"] = [(e["step"], e["video_loss"]) for e in log]
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    columns = ["before", *args.poses]
    names = {"before": "before AbsRel / δ1", "network": "pose network", "sfm": "SfM poses"}
    print("| held-out frames | " + " | ".join(names[c] for c in columns) + " |")
    print("| --- |" + " --- |" * len(columns))
    for k, gt in enumerate(held):
        cells = [f"{results[c][k]['abs_rel']:.3f} / {results[c][k]['delta1']:.3f}" for c in columns]
        print(f"| {gt.parent.name}/{gt.name} | " + " | ".join(cells) + " |")
    for label, part in (("later frames", slice(0, len(later))), ("new clips", slice(len(later), None))):
        mean = lambda rows: np.mean([r["abs_rel"] for r in rows[part]])
        print(f"| mean AbsRel, {label} | " + " | ".join(f"{mean(results[c]):.3f}" for c in columns) + " |")
    for poses in args.poses:
        print(f"held-out photometric loss ({poses}): " + ", ".join(f"{s}: {v:.4f}" for s, v in results[f"{poses}_curve"]))


if __name__ == "__main__":
    main()
