"""``cvd batch`` on a folder of rendered clips plus two broken inputs: --jobs 1 vs --jobs 2, a rerun, Ray.

    python examples/bench_batch.py --out runs/bench_batch
    python examples/bench_batch.py --out runs/bench_batch --clips 6 --frames 16 --preset fast --ray

Renders ``--clips`` static clips (room, orbit, street in turn, seeds 700...) as image folders and
video files in sub-folders, adds a corrupt video and a 3-frame clip, then times ``cvd batch`` with
``--jobs 1`` and ``--jobs 2`` into separate output folders, reruns the second (everything should be
skipped) and, with ``--ray``, runs the batch once more as Ray tasks on a local instance. Prints the
wall times and each run's status counts, and checks that all runs agree clip by clip.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from cvd.synth import SynthConfig, render_clip

SCENES = ("room", "orbit", "street")


def make_input(root: Path, clips: int, frames: int, size: tuple[int, int]) -> Path:
    src = root / "in"
    if src.exists():
        return src
    tmp = root / "in.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    for k in range(clips):
        scene = SCENES[k % len(SCENES)]
        gt = render_clip(SynthConfig(scene=scene, frames=frames, width=size[0], height=size[1], seed=700 + k),
                         root / "gt" / f"{scene}_{k}", overwrite=True, progress=False)
        if k % 2 == 0:
            shutil.copytree(gt.frames_dir, tmp / "folders" / f"{scene}_{k}")
        else:
            (tmp / "videos").mkdir(parents=True, exist_ok=True)
            shutil.copy(gt.root / "video.mp4", tmp / "videos" / f"{scene} {k}.mp4")
    (tmp / "videos" / "corrupt.mp4").write_bytes(b"not a video" * 1000)
    short = render_clip(SynthConfig(scene="room", frames=3, width=size[0], height=size[1], seed=799),
                        root / "gt" / "short", overwrite=True, progress=False)
    shutil.copytree(short.frames_dir, tmp / "folders" / "three_frames")
    os.replace(tmp, src)
    return src


def run_batch(src: Path, out: Path, args, extra: list[str]) -> tuple[float, dict]:
    cmd = ["cvd", "batch", str(src), "--out", str(out), "--preset", args.preset, "--quiet", *extra]
    t0 = time.perf_counter()
    rc = subprocess.call(cmd)
    seconds = time.perf_counter() - t0
    summary = json.loads((out / "batch_summary.json").read_text())
    print(f"{' '.join(cmd[3:])}: exit {rc}, {seconds:.1f} s, {summary['counts']}", flush=True)
    return seconds, summary


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_batch"))
    ap.add_argument("--clips", type=int, default=6)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--size", default="320x180")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--ray", action="store_true", help="also run the batch with --ray (local)")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    src = make_input(args.out, args.clips, args.frames, size)
    results = {}
    for name, extra in [("jobs1", ["--jobs", "1"]), ("jobs2", ["--jobs", "2"])]:
        out = args.out / name
        shutil.rmtree(out, ignore_errors=True)
        results[name] = run_batch(src, out, args, extra)
    results["rerun"] = run_batch(src, args.out / "jobs2", args, ["--jobs", "2"])
    if args.ray:
        shutil.rmtree(args.out / "ray", ignore_errors=True)
        results["ray"] = run_batch(src, args.out / "ray", args, ["--ray"])

    def statuses(summary):
        return {r["clip"]: (r["status"], r["exit_code"]) for r in summary["clips"]}

    base = statuses(results["jobs1"][1])
    for name in ("jobs2",) + (("ray",) if args.ray else ()):
        same = statuses(results[name][1]) == base
        print(f"{name} agrees with jobs1 clip by clip: {same}")
    print(f"--jobs 1 {results['jobs1'][0]:.1f} s, --jobs 2 {results['jobs2'][0]:.1f} s "
          f"(x{results['jobs1'][0] / results['jobs2'][0]:.2f}); rerun {results['rerun'][0]:.1f} s")
    (args.out / "results.json").write_text(json.dumps(
        {k: {"seconds": round(v[0], 1), "counts": v[1]["counts"]} for k, v in results.items()}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
