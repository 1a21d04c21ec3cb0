"""Benchmark of the preprocessing stages (frames, SfM, pairs, flow) on rendered clips.

    python examples/bench_preprocess.py --out runs/bench_pre --frames 60 --clips room:31 orbit:32 street:33
    python examples/bench_preprocess.py --out runs/bench_pre --clips room:34 --moving-objects 2
    python examples/bench_preprocess.py --out runs/bench_pre --frames 100 --clips room:35   # timing
    python examples/bench_preprocess.py --clips orbit:7 --process-args "--matching sequential"

Each clip is rendered with ``cvd synth``, processed with ``cvd process --stop-after flow`` in a
subprocess (so its peak memory is its own), then scored against the ground truth: pose errors,
flow end-point error and mask keep rate (consecutive frames), and with moving objects the share
of their pixels that the flow checks remove by themselves (the flow stage is rerun with the
user masks off; the masks still go to SfM).
Prints a table and writes OUT/results.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from cvd import flow
from cvd.flow import FlowConfig
from cvd.metrics import flow_metrics, pose_metrics
from cvd.result import ResultFolder
from cvd.sfm import Reconstruction


def moving_pixel_removal(out: Path, gt: ResultFolder) -> dict:
    """Share of moving-object pixels that the flow stage's own checks remove: the flow stage
    is rerun on the same poses and pairs with the user masks switched off."""
    rec = Reconstruction.load(out / "work" / "sfm")
    pairs = [tuple(p) for p in json.loads((out / "work" / "pairs" / "pairs.json").read_text())["pairs"]]
    flow.run(rec, pairs, out / "work_unmasked", FlowConfig(use_masks=False), "unmasked", progress=False)
    per_gap = flow_metrics(out / "work_unmasked" / "flow", out, gt.root, moving_masks=True)
    total = sum(v["moving_pixels"] for v in per_gap.values())
    removed = sum(v["moving_removed"] * v["moving_pixels"] for v in per_gap.values())
    return {"all_pairs": removed / max(total, 1), "per_gap": {g: v["moving_removed"] for g, v in per_gap.items()}}


def run_clip(scene: str, seed: int, args) -> dict:
    tag = "_".join(a.lstrip("-") for a in args.process_args.split())
    root = args.out / f"{scene}_{seed}_{args.frames}f{'_moving' if args.moving_objects else ''}{'_' + tag if tag else ''}"
    gt_dir, out = root / "gt", root / "out"
    w, h = args.size.split("x")
    subprocess.run([sys.executable, "-m", "cvd.cli", "synth", str(gt_dir), "--scene", scene, "--frames", str(args.frames),
                    "--size", args.size, "--seed", str(seed), "--moving-objects", str(args.moving_objects),
                    "--overwrite", "--quiet"], check=True)
    src = gt_dir / "video.mp4" if args.input == "video" else gt_dir / "frames"
    cmd = [sys.executable, "-m", "cvd.cli", "process", str(src), "--out", str(out), "--stop-after", "flow",
           "--overwrite", "--quiet"]
    if args.moving_objects:
        cmd += ["--mask-dir", str(gt_dir / "masks")]
    cmd += args.process_args.split()
    p = subprocess.run(cmd, capture_output=True, text=True)
    row = {"clip": root.name, "scene": scene, "seed": seed, "frames": args.frames, "input": args.input, "exit": p.returncode}
    if p.returncode != 0:
        row["error"] = p.stderr.strip().splitlines()[0] if p.stderr.strip() else "?"
        return row
    report = json.loads((out / "report.json").read_text())
    gt = ResultFolder(gt_dir)
    cams = ResultFolder(out).read_cameras()
    by_index = {f.source_index: f.cam_from_world for f in gt.read_cameras().frames}
    poses = pose_metrics(cams.poses(), np.stack([by_index[f.source_index] for f in cams.frames]))
    flows = flow_metrics(out / "work" / "flow", out, gt_dir, moving_masks=bool(args.moving_objects))
    row.update({
        "registered": report["stages"]["sfm"]["registered"], "mapper": report["stages"]["sfm"]["mapper"],
        "rot_deg": poses["rotation_error_deg_median"], "ate_pct": poses["ate_percent"],
        "pairs": report["stages"]["pairs"]["pairs"], "flow_gap1": flows[1], "flow": flows,
        "seconds": report["seconds"], "peak_rss_mb": report["peak_rss_mb"],
        "flow_bytes": json.loads((out / "work" / "flow" / "stage.json").read_text())["summary"]["bytes"],
    })
    if args.moving_objects:
        row["moving_removed"] = moving_pixel_removal(out, gt)
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_pre"))
    ap.add_argument("--clips", nargs="+", default=["room:31", "orbit:32", "street:33"], help="scene:seed ...")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--input", choices=["frames", "video"], default="frames",
                    help="feed the PNG frames folder or the mp4v video.mp4 to cvd process")
    ap.add_argument("--moving-objects", type=int, default=0)
    ap.add_argument("--process-args", default="", help='extra cvd process options, e.g. "--matching sequential"')
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for spec in args.clips:
        scene, seed = spec.split(":")
        row = run_clip(scene, int(seed), args)
        rows.append(row)
        if row["exit"]:
            print(f"{row['clip']:28s} exit {row['exit']}: {row['error']}", flush=True)
            continue
        f1, s = row["flow_gap1"], row["seconds"]
        mr = row.get("moving_removed", {})
        extra = ("  moving pixels removed without masks: all pairs {:.2f}; by gap {}".format(
            mr["all_pairs"], " ".join(f"{g}:{v:.2f}" for g, v in mr["per_gap"].items()))) if mr else ""
        print(f"{row['clip']:28s} reg {row['registered']}/{row['frames']} ({row['mapper']}) rot {row['rot_deg']:.3f} deg "
              f"ATE {row['ate_pct']:.2f} %  flow EPE {f1['median_epe']:.3f} px <3px {f1['under_3px']:.3f} keep "
              f"{f1['keep_rate']:.3f}  pairs {row['pairs']}  time frames {s['frames']:.1f} sfm {s['sfm']:.1f} "
              f"pairs {s['pairs']:.1f} flow {s['flow']:.1f} s  peak {max(row['peak_rss_mb'].values()):.0f} MB{extra}",
              flush=True)
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
