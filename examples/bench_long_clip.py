"""Long clips: depth for every frame, cost and memory against the clip's length.

    python examples/bench_long_clip.py --out runs/bench_long --frames 1800 --lengths 300 900 1800

Renders one ``cvd synth`` clip of ``--frames`` frames (640x360, 30 fps; reused when OUT/gt holds it)
and runs ``cvd process --max-frames N`` on its frames for each N of ``--lengths``, each in its own
subprocess (so peak memory is that run's own): N frames spread over the same camera path, of which
at most ``frames.long_clip_frames`` (300) are keyframes. Prints per run the wall time, time per
frame, per-stage seconds, peak memory and the depth metrics of all frames, of the keyframes and of
the frames between them (``cvd eval``'s ``by_kind``); writes OUT/results.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from cvd.metrics import evaluate
from cvd.result import ResultFolder, write_json_atomic


def _cvd(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "cvd", *args], check=True)


def measure(gt: Path, out: Path, frames: int, preset: str) -> dict:
    """One ``cvd process`` run on ``frames`` of the clip's frames, scored against the ground truth."""
    run_dir = out / f"n{frames}"
    if not ResultFolder(run_dir).is_complete():
        _cvd("process", str(gt / "frames"), "--out", str(run_dir), "--preset", preset, "--max-frames", str(frames),
             "--overwrite", "--quiet")
    report = json.loads((run_dir / "report.json").read_text())
    metrics = evaluate(run_dir, gt)
    row = {"frames": metrics["frames"], "seconds": report["total_seconds"], "stages": report["seconds"],
           "peak_rss_mb": max(report["peak_rss_mb"].values()), "abs_rel": metrics["depth"]["sequence"]["abs_rel"],
           "delta1": metrics["depth"]["sequence"]["delta1"], "consistency": metrics["consistency"]["mean"],
           "machine": report.get("machine")}
    row["seconds_per_frame"] = row["seconds"] / row["frames"]
    row["by_kind"] = metrics.get("by_kind")
    return row


def table(rows: list[dict]) -> str:
    lines = ["| frames | keyframes | end to end (s) | s / frame | peak MB | AbsRel | δ1 | consistency "
             "| keyframes AbsRel / cons. | in-between AbsRel / cons. | seconds per stage |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        kinds = r["by_kind"] or {"keyframes": {"frames": r["frames"], "abs_rel": r["abs_rel"],
                                               "consistency": r["consistency"]}}
        key, between = kinds["keyframes"], kinds.get("inbetween")
        stages = ", ".join(f"{k} {v:.0f}" for k, v in r["stages"].items())
        lines.append(f"| {r['frames']} | {key['frames']} | {r['seconds']:.0f} | {r['seconds_per_frame']:.3f} "
                     f"| {r['peak_rss_mb']:.0f} | {r['abs_rel']:.4f} | {r['delta1']:.3f} | {r['consistency']:.4f} "
                     f"| {key['abs_rel']:.4f} / {key['consistency']:.4f} | "
                     + (f"{between['abs_rel']:.4f} / {between['consistency']:.4f}" if between else "--")
                     + f" | {stages} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench_long"))
    ap.add_argument("--frames", type=int, default=1800, help="frames of the rendered clip")
    ap.add_argument("--lengths", type=int, nargs="+", default=[300, 900, 1800], help="--max-frames of each run")
    ap.add_argument("--scene", default="room")
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--preset", default="default")
    args = ap.parse_args()
    gt = args.out / "gt"
    if not ResultFolder(gt).is_complete():
        _cvd("synth", str(gt), "--scene", args.scene, "--frames", str(args.frames), "--size", args.size,
             "--seed", str(args.seed), "--overwrite", "--quiet")
    rows = [measure(gt, args.out, n, args.preset) for n in args.lengths]
    write_json_atomic(args.out / "results.json", {"clip": vars(args) | {"out": str(args.out)}, "rows": rows})
    machine = rows[0]["machine"] or {}
    print(f"machine: {machine}")
    print(table(rows))


if __name__ == "__main__":
    main()
