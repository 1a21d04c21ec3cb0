"""``cvd bench``: the headline figures, on clips the project renders itself.

Each clip of a suite is rendered with ``cvd synth`` (fixed seeds) and processed by every
method: the prior alone (the prior stage's per-frame depth, scaled to the SfM units) and
``cvd process --preset P`` for each preset, in a subprocess so that peak memory is that run's
own. Later presets start from the first run's preprocessing folders; a stage whose key still
matches is reused and its time is taken from the run that computed it. Everything is written to
``OUT`` and reused by a rerun, so an interrupted benchmark continues where it stopped.
Outputs: ``OUT/results.json``, ``OUT/results.md`` and plots ``OUT/*.png``.
"""

from __future__ import annotations

import json
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .cache import STAGES
from .errors import CvdError
from .metrics import evaluate
from .result import ResultFolder, read_json, write_json_atomic

PREPROCESSING = ("frames", "sfm", "pairs", "flow")
PARAMETERS = 1_971_624  # PyD-Net; model + gradients + Adam moments are 4 copies of float32


@dataclass
class BenchClip:
    name: str
    scene: str
    seed: int
    moving_objects: int = 0
    noise: float = 0.0
    blur: bool = False
    jerk: bool = False

    def synth_args(self) -> list[str]:
        args = ["--scene", self.scene, "--seed", str(self.seed), "--moving-objects", str(self.moving_objects),
                "--noise", str(self.noise)]
        return args + (["--blur"] if self.blur else []) + (["--jerk"] if self.jerk else [])


def _clips(base_seed: int) -> list[BenchClip]:
    return [BenchClip("room", "room", base_seed + 1), BenchClip("orbit", "orbit", base_seed + 2),
            BenchClip("street", "street", base_seed + 3),
            BenchClip("room_moving", "room", base_seed + 4, moving_objects=2),
            BenchClip("shaky", "room", base_seed + 5, noise=4.0, blur=True, jerk=True)]


@dataclass
class BenchSuite:
    frames: int
    size: tuple[int, int]
    clips: list[BenchClip]
    presets: tuple[str, ...] = ("default", "fast", "paper")
    settings: list[str] = field(default_factory=list)  # --set overrides for every preset


SUITES = {
    # 16 frames at 320x180, depth at 256x144: the paper preset's 20 epochs stay short
    "quick": BenchSuite(16, (320, 180), _clips(900), settings=["frames.depth_long_side=256"]),
    "full": BenchSuite(60, (640, 360), _clips(600)),
}


def _run(cmd: list[str]) -> tuple[int, str]:
    p = subprocess.run(cmd, capture_output=True, text=True)
    return p.returncode, p.stderr


def _render(clip: BenchClip, suite: BenchSuite, gt: Path) -> None:
    if ResultFolder(gt).is_complete():
        return
    code, err = _run([sys.executable, "-m", "cvd", "synth", str(gt), "--frames", str(suite.frames),
                      "--size", f"{suite.size[0]}x{suite.size[1]}", *clip.synth_args(), "--overwrite", "--quiet"])
    if code:
        raise CvdError(f"rendering {clip.name} failed: {err.strip().splitlines()[-1:]}")


def prior_folder(run: Path, dst: Path) -> Path:
    """The prior stage's depth (SfM units) of a run as a result folder."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    prior = ResultFolder(dst)
    shutil.copy(run / "cameras.json", prior.cameras_path)
    for f, d in zip(ResultFolder(run).read_cameras().frames, np.load(run / "work" / "prior" / "depth.npy")):
        prior.write_depth(f.name, d)
    return dst


def scores(pred: Path, gt: Path) -> dict:
    m = evaluate(pred, gt)
    d, p = m["depth"], m["poses"]
    return {"abs_rel": d["sequence"]["abs_rel"], "delta1": d["sequence"]["delta1"],
            "consistency": m["consistency"]["mean"], "abs_rel_by_frame": d["abs_rel_by_frame"],
            "rotation_error_deg": p.get("rotation_error_deg_median"), "ate_percent": p.get("ate_percent")}


def _stage_key(run: Path, stage: str) -> str | None:
    path = run / "work" / stage / "stage.json"
    return read_json(path, "stage record").get("key") if path.is_file() else None


def _process(clip_dir: Path, preset: str, suite: BenchSuite, first: Path | None, threads: int) -> dict:
    """One preset on one clip (reusing a complete earlier run); its row."""
    out = clip_dir / preset
    if not ResultFolder(out).is_complete():
        if first is not None:
            if out.exists():
                shutil.rmtree(out)
            for stage in PREPROCESSING:  # a stage whose key differs for this preset is recomputed
                shutil.copytree(first / "work" / stage, out / "work" / stage)
        cmd = [sys.executable, "-m", "cvd", "process", str(clip_dir / "gt" / "frames"), "--out", str(out),
               "--preset", preset, "--quiet", "--resume" if first is not None else "--overwrite",
               "--threads", str(threads)]
        for text in suite.settings:
            cmd += ["--set", text]
        code, err = _run(cmd)
        if code:
            lines = [ln for ln in err.splitlines() if ln.startswith("cvd: error:")] or err.strip().splitlines()[-1:]
            return {"method": preset, "exit": code, "error": lines[0] if lines else "?"}
    report = json.loads((out / "report.json").read_text())
    seconds, peak = dict(report["seconds"]), max(report["peak_rss_mb"].values())
    if first is not None:
        base = json.loads((first / "report.json").read_text())
        for stage in PREPROCESSING:
            if _stage_key(out, stage) == _stage_key(first, stage):
                seconds[stage] = base["seconds"][stage]
                peak = max(peak, base["peak_rss_mb"][stage])
    ft = report["stages"]["finetune"]
    return {"method": preset, "exit": 0, **scores(out, clip_dir / "gt"), "seconds": seconds,
            "end_to_end_s": round(sum(seconds.values()), 1), "peak_rss_mb": peak,
            "working_size": ft["working_size"], "pairs": ft["pairs"]}


def run_bench(suite_name: str, out: Path, threads: int = 0, progress: bool = True) -> dict:
    """Run (or continue) a suite into ``out``; returns the results."""
    if suite_name not in SUITES:
        raise CvdError(f"unknown suite {suite_name!r}", hint=f"use one of {', '.join(SUITES)}")
    suite = SUITES[suite_name]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.json"
    done = {(r["clip"], r["method"]): r for r in (read_json(results_path, "bench results")["rows"]
                                                  if results_path.is_file() else [])}
    rows = []
    t0 = time.perf_counter()
    for clip in suite.clips:
        clip_dir = out / clip.name
        _render(clip, suite, clip_dir / "gt")
        first = None
        for preset in suite.presets:
            row = done.get((clip.name, preset))
            if row is None or row["exit"]:
                row = {"clip": clip.name, **_process(clip_dir, preset, suite, first, threads)}
            if first is None and row["exit"] == 0:
                first = clip_dir / preset
                prior = done.get((clip.name, "prior")) or {
                    "clip": clip.name, "method": "prior", "exit": 0,
                    **scores(prior_folder(first, clip_dir / "prior"), clip_dir / "gt"),
                    "seconds": {"prior": row["seconds"]["prior"]}}
                rows.append(prior)
            rows.append(row)
            if progress:
                print(format_row(row), flush=True)
            write_json_atomic(results_path, _results(suite_name, suite, rows, time.perf_counter() - t0))
    results = _results(suite_name, suite, rows, time.perf_counter() - t0)
    write_json_atomic(results_path, results)
    (out / "results.md").write_text(markdown(results))
    plot(results, out)
    return results


def _results(name: str, suite: BenchSuite, rows: list[dict], seconds: float) -> dict:
    _add_ratios(rows)
    return {"suite": name, "machine": _machine(), "date": time.strftime("%Y-%m-%d"),
            "suite_config": asdict(suite), "seconds": round(seconds, 1),
            "finetune_static_working_set_mb": round(4 * 4 * PARAMETERS / 2**20, 1), "rows": rows}


def _add_ratios(rows: list[dict]) -> None:
    """Time against ``paper`` and accuracy / consistency against the prior, per clip."""
    by = {(r["clip"], r["method"]): r for r in rows}
    for r in rows:
        if r["exit"]:
            continue
        prior, paper = by.get((r["clip"], "prior")), by.get((r["clip"], "paper"))
        if prior and r["method"] != "prior":
            r["abs_rel_vs_prior"] = round(r["abs_rel"] / prior["abs_rel"], 3)
            r["consistency_vs_prior"] = round(r["consistency"] / prior["consistency"], 3)
        if paper and not paper["exit"] and "end_to_end_s" in r:
            r["speedup_vs_paper"] = round(paper["end_to_end_s"] / r["end_to_end_s"], 2)


def _machine() -> str:
    import os

    return f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, Python {platform.python_version()}"


def format_row(r: dict) -> str:
    if r["exit"]:
        return f"{r['clip']:12s} {r['method']:8s} exit {r['exit']}: {r['error']}"
    timing = f"{r['end_to_end_s']:8.1f} s {r['peak_rss_mb']:6.0f} MB" if "end_to_end_s" in r else ""
    return (f"{r['clip']:12s} {r['method']:8s} AbsRel {r['abs_rel']:.4f} d1 {r['delta1']:.3f} "
            f"cons {r['consistency']:.4f} {timing}")


def markdown(results: dict) -> str:
    lines = [f"`cvd bench --suite {results['suite']}`, {results['date']}, {results['machine']}; "
             f"{results['seconds']:.0f} s in all.", "",
             "| clip | method | AbsRel | δ1 | consistency | rot. err (°) | ATE % | end to end (s) | peak MB "
             "| AbsRel / prior | consistency / prior | speed-up vs paper |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    fmt = lambda v, f: "" if v is None else format(v, f)
    for r in results["rows"]:
        if r["exit"]:
            lines.append(f"| {r['clip']} | {r['method']} | exit {r['exit']}: {r['error'].replace('|', '/')} "
                         "| | | | | | | | | |")
            continue
        lines.append(f"| {r['clip']} | {r['method']} | {r['abs_rel']:.4f} | {r['delta1']:.3f} | {r['consistency']:.4f} "
                     f"| {fmt(r.get('rotation_error_deg'), '.3f')} | {fmt(r.get('ate_percent'), '.3f')} "
                     f"| {fmt(r.get('end_to_end_s'), '.1f')} | {fmt(r.get('peak_rss_mb'), '.0f')} "
                     f"| {fmt(r.get('abs_rel_vs_prior'), '.2f')} | {fmt(r.get('consistency_vs_prior'), '.2f')} "
                     f"| {fmt(r.get('speedup_vs_paper'), '.1f')} |")
    lines += ["", "Time per stage (s):", "", "| clip | method | " + " | ".join(STAGES) + " |",
              "| --- | --- | " + " | ".join("---" for _ in STAGES) + " |"]
    for r in results["rows"]:
        if not r["exit"] and "end_to_end_s" in r:
            lines.append(f"| {r['clip']} | {r['method']} | "
                         + " | ".join(f"{r['seconds'].get(s, 0):.1f}" for s in STAGES) + " |")
    lines += ["", f"Fine-tuning working set without activations (model, gradients, Adam moments): "
              f"{results['finetune_static_working_set_mb']} MB."]
    return "\n".join(lines) + "\n"


def plot(results: dict, out: Path) -> None:
    """Per-frame error over time (prior vs each preset), time per stage, accuracy vs time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in results["rows"] if not r["exit"]]
    clips = list(dict.fromkeys(r["clip"] for r in rows))
    fig, axes = plt.subplots(1, len(clips), figsize=(4 * len(clips), 3), squeeze=False)
    for ax, clip in zip(axes[0], clips):
        for r in rows:
            if r["clip"] == clip:
                ax.plot(r["abs_rel_by_frame"], label=r["method"])
        ax.set_title(clip)
        ax.set_xlabel("frame")
        ax.set_ylabel("AbsRel (sequence scale)")
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(out / "error_per_frame.png", dpi=100)
    plt.close(fig)

    timed = [r for r in rows if "end_to_end_s" in r]
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(timed)), 3.5))
    bottom = np.zeros(len(timed))
    for stage in STAGES:
        v = np.array([r["seconds"].get(stage, 0.0) for r in timed])
        ax.bar(range(len(timed)), v, bottom=bottom, label=stage)
        bottom += v
    ax.set_xticks(range(len(timed)), [f"{r['clip']}\n{r['method']}" for r in timed], fontsize=7)
    ax.set_ylabel("seconds")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "time_per_stage.png", dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for method in dict.fromkeys(r["method"] for r in timed):
        pts = [(r["end_to_end_s"], r["abs_rel"]) for r in timed if r["method"] == method]
        ax.scatter(*zip(*pts), label=method)
    ax.set_xscale("log")
    ax.set_xlabel("end-to-end seconds")
    ax.set_ylabel("AbsRel")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "accuracy_vs_time.png", dpi=100)
    plt.close(fig)
