"""Benchmark of ``cvd process`` end to end: prior alone vs the ``paper`` and ``default`` presets.

    python examples/bench_process.py --out runs/bench_process --clips room:501 orbit:502 street:503
    python examples/bench_process.py --clips room:504 --frames 100 --presets default   # the 100-frame timing
    python examples/bench_process.py --reuse    # rebuild the table from the complete runs already in OUT

Each clip is rendered with ``cvd synth`` (static scene, 640x360 by default) and processed with
``cvd process --preset P`` in a subprocess, so peak memory is that run's own. The first preset
runs every stage; later presets reuse its preprocessing (frames, sfm, pairs, flow: their config
is the same in both presets; where a preset's own settings differ, the cache reruns those
stages) and their end-to-end time adds the first run's time for the stages they reused, their
peak memory is then the larger of both runs'. The "prior" row is the prior stage's depth
(scaled to the SfM units) of the first run. All depth metrics use one scale per sequence.
"CPU s" is the CPU time of all the run's threads, "steal" the share of the machine's CPU time
its hypervisor gave to others during the run (it inflates the wall-clock times, not the CPU
times). Prints a table and writes OUT/results.json (rows of earlier calls for other clips are kept).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path


from cvd.bench import prior_folder, scores
from cvd.result import ResultFolder, write_json_atomic
from cvd.synth.scenes import SCENES

PREPROCESSING = ("frames", "sfm", "pairs", "flow")


def reused_stages(first: dict, later: dict) -> list[str]:
    """The preprocessing stages a later preset reused from the first one (their settings, and
    those of every stage before them, agree): its time for these is the first run's."""
    same = []
    for stage in PREPROCESSING:
        if first[stage] != later[stage] or first["threads"] != later["threads"]:
            break
        same.append(stage)
    return same


def run_clip(scene: str, seed: int, args) -> list[dict]:
    root = args.out / f"{scene}_{seed}_{args.frames}f"
    gt = root / "gt"
    if not ResultFolder(gt).is_complete():
        subprocess.run([sys.executable, "-m", "cvd.cli", "synth", str(gt), "--scene", scene, "--frames", str(args.frames),
                        "--size", args.size, "--seed", str(seed), "--overwrite", "--quiet"], check=True)
    rows, first = [], None
    for preset in args.presets:
        out = root / preset
        code, err = 0, ""
        if not (args.reuse and ResultFolder(out).is_complete()):
            if first is not None:  # reuse the first run's preprocessing
                if out.exists():
                    shutil.rmtree(out)
                for stage in PREPROCESSING:
                    shutil.copytree(first / "work" / stage, out / "work" / stage)
            cmd = [sys.executable, "-m", "cvd.cli", "process", str(gt / "frames"), "--out", str(out), "--preset", preset,
                   "--quiet", "--resume" if first is not None else "--overwrite", *args.process_args.split()]
            p = subprocess.run(cmd, capture_output=True, text=True)
            code, err = p.returncode, p.stderr
        row = {"clip": root.name, "scene": scene, "seed": seed, "preset": preset, "exit": code}
        if code:
            row["error"] = (err.strip().splitlines() or ["?"])[0]
            rows.append(row)
            continue
        report = json.loads((out / "report.json").read_text())
        seconds, peak = dict(report["seconds"]), max(report["peak_rss_mb"].values())
        cpu = dict(report["cpu_seconds"])
        if first is not None:
            base = json.loads((first / "report.json").read_text())
            reused = reused_stages(base["config"], report["config"])
            seconds.update({s: base["seconds"][s] for s in reused})
            cpu.update({s: base["cpu_seconds"][s] for s in reused})
            if reused:
                peak = max(peak, max(base["peak_rss_mb"].values()))
        else:
            first = out
            rows.append({"clip": root.name, "scene": scene, "seed": seed, "preset": "prior", "exit": 0,
                         **scores(prior_folder(out, root / "prior"), gt), "seconds": {"prior": seconds["prior"]}})
        row.update(scores(out, gt))
        row.update({"seconds": seconds, "end_to_end_s": sum(seconds.values()), "finetune_s": seconds["finetune"],
                    "cpu_seconds": cpu, "end_to_end_cpu_s": sum(cpu.values()), "steal_share": report.get("cpu_steal_share"),
                    "peak_rss_mb": peak, "pairs": report["stages"]["finetune"]["pairs"],
                    "working_size": report["stages"]["finetune"]["working_size"]})
        rows.append(row)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_process"),
                    help="folder of the rendered clips, their runs and results.json (default: %(default)s)")
    ap.add_argument("--clips", nargs="+", default=["room:501", "orbit:502", "street:503"],
                    help="clips to render and process, as scene:seed (scenes: room, orbit, street)")
    ap.add_argument("--presets", nargs="+", default=["default", "paper"],
                    help="presets to run on each clip; the first one's preprocessing is reused by the others")
    ap.add_argument("--frames", type=int, default=60, help="frames per rendered clip (default: %(default)s)")
    ap.add_argument("--size", default="640x360", help="rendered frame size WxH (default: %(default)s)")
    ap.add_argument("--process-args", default="", help='extra cvd process options, e.g. "--threads 2"')
    ap.add_argument("--reuse", action="store_true", help="score complete runs already in OUT instead of rerunning them")
    args = ap.parse_args()
    clips = [spec.split(":") for spec in args.clips]
    for spec, parts in zip(args.clips, clips):
        if len(parts) != 2 or parts[0] not in SCENES or not parts[1].isdigit():
            ap.error(f"--clips takes scene:seed with a scene of {', '.join(SCENES)}, e.g. room:501; got {spec!r}")
    results_path = args.out / "results.json"
    try:
        earlier = json.loads(results_path.read_text()) if results_path.is_file() else []
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        ap.error(f"cannot read the earlier results {results_path} ({e}); move it away or pass another --out")
    if not isinstance(earlier, list) or not all(isinstance(r, dict) and {"clip", "preset"} <= r.keys() for r in earlier):
        ap.error(f"{results_path} is not a results file of this script; move it away or pass another --out")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    print(f"{'clip':22s} {'preset':8s} {'AbsRel':>7s} {'delta1':>7s} {'consist':>8s} {'finetune s':>10s} "
          f"{'end-to-end s':>12s} {'peak MB':>8s} {'CPU s':>7s} {'steal':>6s}")
    for scene, seed in clips:
        for row in run_clip(scene, int(seed), args):
            rows.append(row)
            if row["exit"]:
                print(f"{row['clip']:22s} {row['preset']:8s} exit {row['exit']}: {row['error']}", flush=True)
                continue
            timing = (f"{row['finetune_s']:10.1f} {row['end_to_end_s']:12.1f} {row['peak_rss_mb']:8.0f} "
                      f"{row['end_to_end_cpu_s']:7.1f} {100 * (row['steal_share'] or 0):5.1f}%"
                      if "finetune_s" in row else f"{'':10s} {'':12s} {'':8s}")
            print(f"{row['clip']:22s} {row['preset']:8s} {row['abs_rel']:7.4f} {row['delta1']:7.3f} "
                  f"{row['consistency']:8.4f} {timing}", flush=True)
            done = {(r["clip"], r["preset"]) for r in rows}  # earlier calls' rows for other clips stay
            kept = [r for r in earlier if (r["clip"], r["preset"]) not in done]
            write_json_atomic(results_path, kept + rows)


if __name__ == "__main__":
    main()
