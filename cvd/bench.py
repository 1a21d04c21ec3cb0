"""``cvd bench``: the headline figures, on clips the project renders itself or on real RGB-D.

Each clip of a suite is rendered with ``cvd synth`` (fixed seeds), or cut from a real RGB-D
sequence (``--suite real --data DIR``: clips of ``clip_frames`` frames every ``step`` frames,
ground truth from the sensor depth and poses, see :mod:`cvd.rgbd`), and processed by every
method: a constant depth (the floor any method must beat), the prior alone (the prior stage's
per-frame depth, scaled to the SfM units) and
``cvd process --preset P`` for each preset, in a subprocess so that peak memory is that run's
own. Other priors (``--prior NAME=WEIGHTS``) add, per clip, their prior-only row
``prior[NAME]`` and a ``default[NAME]`` run, and a table of the priors: parameters, inference
speed and memory (measured in a fresh process), mean AbsRel alone and after fine-tuning. Later presets start from the first run's preprocessing folders; a stage whose key still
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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .cache import STAGES
from .device import cpu_instruction_set, cpu_model, proc_status_mb
from .errors import CvdError
from .metrics import evaluate
from .models import PRIORS
from .result import ResultFolder, read_json, write_json_atomic
from .rgbd import RgbdConfig, clip_windows, read_rgbd, select_frames, write_ground_truth

PREPROCESSING = ("frames", "sfm", "pairs", "flow")
PARAMETERS = 1_971_624  # PyD-Net; model + gradients + Adam moments are 4 copies of float32
DEFAULT_PRIOR = "pydnet"
PRIOR_PRESET = "default"  # the preset that other priors are compared under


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
class RgbdClip:
    """``frames`` frames of a real RGB-D sequence from ``start``, every ``step`` frames."""

    name: str
    start: int
    step: int


@dataclass
class BenchSuite:
    frames: int
    size: tuple[int, int] | None  # rendered clips' size; None: the RGB-D sequence's own
    clips: list[BenchClip | RgbdClip]
    presets: tuple[str, ...] = ("default", "fast", "paper")
    settings: list[str] = field(default_factory=list)  # --set overrides for every preset
    data: str | None = None  # the RGB-D folder of a real suite
    rgbd: RgbdConfig | None = None  # how to read it


SUITES = {
    # 12 frames at 320x180, depth at 192x108: the paper preset's 20 epochs stay short
    "quick": BenchSuite(12, (320, 180), _clips(900), settings=["frames.depth_long_side=192"]),
    "full": BenchSuite(60, (640, 360), _clips(600)),
}


def real_suite(data: Path, rgbd: RgbdConfig = RgbdConfig(), clip_frames: int = 50, steps: tuple[int, ...] = (1, 2),
               per_step: int | None = None, presets: tuple[str, ...] = ("default",)) -> BenchSuite:
    """The suite of clips cut from a real RGB-D folder (checked here, before anything runs)."""
    if clip_frames < 2:
        raise CvdError(f"--clip-frames must be at least 2, got {clip_frames}")
    n = len(read_rgbd(data, rgbd))
    clips = [RgbdClip(f"s{step}_{start:05d}", start, step)
             for start, step in clip_windows(n, clip_frames, steps, per_step)]
    return BenchSuite(clip_frames, None, clips, presets, data=str(data), rgbd=rgbd)


def _run(cmd: list[str]) -> tuple[int, str]:
    p = subprocess.run(cmd, capture_output=True, text=True)
    return p.returncode, p.stderr


def _render(clip: BenchClip | RgbdClip, suite: BenchSuite, gt: Path) -> None:
    if ResultFolder(gt).is_complete():
        return
    if isinstance(clip, RgbdClip):
        seq = read_rgbd(Path(suite.data), suite.rgbd)
        write_ground_truth(seq, select_frames(len(seq), clip.start, clip.start + suite.frames * clip.step, clip.step), gt)
        return
    code, err = _run([sys.executable, "-m", "cvd", "synth", str(gt), "--frames", str(suite.frames),
                      "--size", f"{suite.size[0]}x{suite.size[1]}", *clip.synth_args(), "--overwrite", "--quiet"])
    if code:
        raise CvdError(f"rendering {clip.name} failed: {err.strip().splitlines()[-1:]}")


def prior_folder(run: Path, dst: Path) -> Path:
    """The prior stage's depth (SfM units) of a run's keyframes as a result folder (the prior has no
    depth for the frames between keyframes)."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    prior = ResultFolder(dst)
    cameras = ResultFolder(run).read_cameras()
    keyframes = replace(cameras, frames=[f for f in cameras.frames if f.keyframe])
    prior.write_cameras(keyframes)
    for f, d in zip(keyframes.frames, np.load(run / "work" / "prior" / "depth.npy", mmap_mode="r"), strict=True):
        prior.write_depth(f.name, d)
    return dst


def scores(pred: Path, gt: Path, depth: np.ndarray | None = None) -> dict:
    """A run's figures against ground truth (``depth`` (N, H, W) scored in place of its own),
    with its focal length and the true one, both in the ground truth's pixels."""
    m = evaluate(pred, gt, depth)
    d, p = m["depth"], m["poses"]
    pc, gc = ResultFolder(pred).read_cameras(), ResultFolder(gt).read_cameras()
    return {"abs_rel": d["sequence"]["abs_rel"], "delta1": d["sequence"]["delta1"],
            "consistency": m["consistency"]["mean"], "abs_rel_by_frame": d["abs_rel_by_frame"],
            "rotation_error_deg": p.get("rotation_error_deg_median"), "ate_percent": p.get("ate_percent"),
            "focal_px": round(float(pc.frames[0].K[0, 0]) * gc.width / pc.width, 1),
            "true_focal_px": round(float(gc.frames[0].K[0, 0]), 1)}


def constant_row(clip: str, run: Path, gt: Path) -> dict:
    """One depth for every pixel of every frame, on a run's cameras: the floor any method must beat."""
    cams = ResultFolder(run).read_cameras()
    flat = np.ones((len(cams.frames), cams.height, cams.width), np.float32)
    return {"clip": clip, "method": "constant", "exit": 0, **scores(run, gt, flat)}


def _stage_key(run: Path, stage: str) -> str | None:
    path = run / "work" / stage / "stage.json"
    return read_json(path, "stage record").get("key") if path.is_file() else None


@dataclass
class BenchPrior:
    """A prior compared with the default one: its name and weights (None: the shipped default)."""

    name: str
    weights: Path | None = None

    @classmethod
    def parse(cls, text: str) -> "BenchPrior":
        """``NAME`` or ``NAME=WEIGHTS``, checked."""
        name, _, weights = text.partition("=")
        if name not in PRIORS:
            raise CvdError(f"unknown prior {name!r} in --prior {text}", hint=f"use one of {', '.join(PRIORS)}")
        if weights and not Path(weights).is_file():
            raise CvdError(f"no weights file {weights}", hint="give --prior NAME=PATH to a file from cvd train-prior")
        if not weights and name != DEFAULT_PRIOR:
            raise CvdError(f"the {name} prior has no shipped weights",
                           hint=f"train them with cvd train-prior --prior {name} and give --prior {name}=PATH")
        return cls(name, Path(weights) if weights else None)

    def process_args(self) -> list[str]:
        return ["--prior", self.name] + (["--weights", str(self.weights)] if self.weights else [])


def _method(preset: str, prior: BenchPrior | None) -> str:
    return preset if prior is None else f"{preset}[{prior.name}]"


def _folder(clip_dir: Path, method: str) -> Path:
    """Where a method's run on a clip lives: ``default[fastmde]`` in ``default-fastmde``."""
    return clip_dir / method.replace("[", "-").rstrip("]")


def _process(clip_dir: Path, preset: str, suite: BenchSuite, first: Path | None, threads: int,
             prior: BenchPrior | None = None) -> dict:
    """One preset (with another prior, if given) on one clip, reusing a complete earlier run; its row."""
    method = _method(preset, prior)
    out = _folder(clip_dir, method)
    if not ResultFolder(out).is_complete():
        if first is not None:
            if out.exists():
                shutil.rmtree(out)
            for stage in PREPROCESSING:  # a stage whose key differs for this preset is recomputed
                shutil.copytree(first / "work" / stage, out / "work" / stage)
        cmd = [sys.executable, "-m", "cvd", "process", str(clip_dir / "gt" / "frames"), "--out", str(out),
               "--preset", preset, "--quiet", "--resume" if first is not None else "--overwrite",
               "--threads", str(threads), *(prior.process_args() if prior else [])]
        for text in suite.settings:
            cmd += ["--set", text]
        code, err = _run(cmd)
        if code:
            lines = [ln for ln in err.splitlines() if ln.startswith("cvd: error:")] or err.strip().splitlines()[-1:]
            return {"method": method, "exit": code, "error": lines[0] if lines else "?"}
    report = json.loads((out / "report.json").read_text())
    seconds, peak = dict(report["seconds"]), max(report["peak_rss_mb"].values())
    if first is not None:
        base = json.loads((first / "report.json").read_text())
        for stage in PREPROCESSING:
            if _stage_key(out, stage) == _stage_key(first, stage):
                seconds[stage] = base["seconds"][stage]
                peak = max(peak, base["peak_rss_mb"][stage])
    ft = report["stages"]["finetune"]
    return {"method": method, "exit": 0, **({"weights": str(prior.weights)} if prior else {}),
            **scores(out, clip_dir / "gt"), "seconds": seconds,
            "end_to_end_s": round(sum(seconds.values()), 1), "peak_rss_mb": peak,
            "working_size": ft["working_size"], "pairs": ft["pairs"],
            "focal_source": report["stages"]["sfm"].get("focal", {}).get("source"),
            "precision": ft.get("training_dtype"), "instruction_set": report.get("machine", {}).get("instruction_set")}


def _prior_row(clip: str, run: Path, run_row: dict, clip_dir: Path, prior: BenchPrior | None) -> dict:
    """The prior-only row of a run's prior stage (``run_row``: that run's row)."""
    method = _method("prior", prior)
    return {"clip": clip, "method": method, "exit": 0,
            **scores(prior_folder(run, _folder(clip_dir, method)), clip_dir / "gt"),
            "seconds": {"prior": run_row["seconds"]["prior"]}}


def run_bench(suite_name: str, out: Path, threads: int = 0, progress: bool = True,
              priors: list[BenchPrior] = (), suite: BenchSuite | None = None) -> dict:
    """Run (or continue) a suite into ``out`` (with ``priors`` compared under the default
    preset); returns the results. ``suite``: the clips of a suite that is not in SUITES
    (:func:`real_suite`)."""
    suite = suite or SUITES.get(suite_name)
    if suite is None:
        raise CvdError(f"unknown suite {suite_name!r}", hint=f"use one of {', '.join(SUITES)}, or real with --data DIR")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.json"
    previous = read_json(results_path, "bench results") if results_path.is_file() else {}
    done = {(r["clip"], r["method"]): r for r in previous.get("rows", [])}
    speeds = {p["name"]: p for p in previous.get("priors", []) if "fps_384x224" in p}
    rows: list[dict] = []
    t0 = time.perf_counter() - previous.get("seconds", 0.0)  # a continued run adds to the earlier time

    def record(row: dict) -> None:
        rows.append(row)
        if progress:
            print(format_row(row), flush=True)
        write_json_atomic(results_path, _results(suite_name, suite, rows, list(speeds.values()), time.perf_counter() - t0))

    for clip in suite.clips:
        clip_dir = out / clip.name
        _render(clip, suite, clip_dir / "gt")
        first = None
        runs = [(preset, None) for preset in suite.presets] + [(PRIOR_PRESET, p) for p in priors]
        for preset, prior in runs:
            method = _method(preset, prior)
            row = done.get((clip.name, method))
            if prior and row and row.get("weights") != str(prior.weights):
                raise CvdError(f"{out} holds {method} runs with the weights {row.get('weights')}, not {prior.weights}",
                               hint="give another --out for other weights")
            if row is None or row["exit"]:
                row = {"clip": clip.name, **_process(clip_dir, preset, suite, first, threads, prior)}
            run = _folder(clip_dir, method)
            if row["exit"] == 0 and (first is None or prior is not None):
                alone = _method("prior", prior)
                rows.append(done.get((clip.name, alone)) or _prior_row(clip.name, run, row, clip_dir, prior))
            if row["exit"] == 0 and first is None:
                rows.append(done.get((clip.name, "constant")) or constant_row(clip.name, run, clip_dir / "gt"))
            first = first or (run if row["exit"] == 0 else None)
            record(row)
    for prior in [BenchPrior(DEFAULT_PRIOR)] + list(priors):
        if prior.name not in speeds:
            speeds[prior.name] = prior_speed_in_subprocess(prior)
    results = _results(suite_name, suite, rows, list(speeds.values()), time.perf_counter() - t0)
    write_json_atomic(results_path, results)
    (out / "results.md").write_text(markdown(results))
    plot(results, out)
    return results


def _results(name: str, suite: BenchSuite, rows: list[dict], speeds: list[dict], seconds: float) -> dict:
    _add_ratios(rows)
    return {"suite": name, "machine": _machine(), "date": time.strftime("%Y-%m-%d"),
            "suite_config": asdict(suite), "seconds": round(seconds, 1),
            "finetune_static_working_set_mb": round(4 * 4 * PARAMETERS / 2**20, 1), "rows": rows,
            "priors": [_prior_summary(speed, rows) for speed in speeds]}


def _prior_summary(speed: dict, rows: list[dict]) -> dict:
    """A prior's speed and memory with its mean figures over the clips, alone and fine-tuned
    with :data:`PRIOR_PRESET`."""
    name = speed["name"]
    tag = "" if name == DEFAULT_PRIOR else f"[{name}]"
    tuned = PRIOR_PRESET + tag
    mean = lambda method, key: _mean([r[key] for r in rows if r["method"] == method and not r["exit"]])
    return {**speed, "preset": PRIOR_PRESET, "prior_abs_rel": mean("prior" + tag, "abs_rel"),
            "finetuned_abs_rel": mean(tuned, "abs_rel"), "finetuned_consistency": mean(tuned, "consistency"),
            "clips": sum(r["method"] == tuned and not r["exit"] for r in rows)}


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 4) if values else None


def prior_speed(name: str, weights: Path | None, untrained: bool = False, batch: int = 2, runs: int = 20) -> dict:
    """Parameters, frames/s at 384x224 (batches of ``batch``) and the rise of peak resident
    memory over the interpreter before the model was built (model + one batch). ``untrained``:
    random weights (speed does not depend on them)."""
    import torch

    from .models import build_prior
    from .prior import load_prior, predict_depth

    Path("/proc/self/clear_refs").write_text("5")  # Linux: the peak so far (imports) is forgotten
    idle = _proc_status_mb("VmRSS")
    if untrained:
        model = build_prior(name).to(memory_format=torch.channels_last).eval()
    else:
        model, _ = load_prior(weights, name=name)
    x = [np.random.default_rng(k).integers(0, 255, (224, 384, 3), dtype=np.uint8) for k in range(batch)]
    predict_depth(model, x, batch)
    t0 = time.perf_counter()
    for _ in range(runs):
        predict_depth(model, x, batch)
    fps = batch * runs / (time.perf_counter() - t0)
    return {"name": name, "weights": "untrained" if untrained else str(weights) if weights else "shipped", "batch": batch,
            "parameters": sum(p.numel() for p in model.parameters()), "fps_384x224": round(fps, 1),
            "inference_increase_mb": round(_proc_status_mb("VmHWM") - idle, 1)}


def _proc_status_mb(field: str) -> float:
    """:func:`cvd.device.proc_status_mb`, which the prior's memory figure needs."""
    mb = proc_status_mb(field)
    if mb is None:
        raise CvdError(f"/proc/self/status has no {field}")
    return mb


def prior_speed_in_subprocess(prior: BenchPrior, untrained: bool = False) -> dict:
    """:func:`prior_speed` in a fresh interpreter, so that the memory figure is the prior's own."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:  # the worker exits cleanly
        return pool.submit(prior_speed, prior.name, prior.weights, untrained).result()


def _add_ratios(rows: list[dict]) -> None:
    """Time against ``paper`` and accuracy / consistency against the prior, per clip."""
    by = {(r["clip"], r["method"]): r for r in rows}
    for r in rows:
        if r["exit"]:
            continue
        own = r["method"].partition("[")[2].rstrip("]")  # default[NAME] against prior[NAME]
        prior = by.get((r["clip"], f"prior[{own}]" if own else "prior"))
        paper = by.get((r["clip"], "paper"))
        if prior and not r["method"].startswith("prior"):
            r["abs_rel_vs_prior"] = round(r["abs_rel"] / prior["abs_rel"], 3)
            r["consistency_vs_prior"] = round(r["consistency"] / prior["consistency"], 3)
        if paper and not paper["exit"] and "end_to_end_s" in r:
            r["speedup_vs_paper"] = round(paper["end_to_end_s"] / r["end_to_end_s"], 2)


def _machine() -> str:
    import os

    return (f"{cpu_model()} ({cpu_instruction_set()}), {os.cpu_count()} cores, {platform.system()} "
            f"{platform.release()}, Python {platform.python_version()}")


def format_row(r: dict) -> str:
    if r["exit"]:
        return f"{r['clip']:12s} {r['method']:8s} exit {r['exit']}: {r['error']}"
    timing = f"{r['end_to_end_s']:8.1f} s {r['peak_rss_mb']:6.0f} MB" if "end_to_end_s" in r else ""
    return (f"{r['clip']:12s} {r['method']:8s} AbsRel {r['abs_rel']:.4f} d1 {r['delta1']:.3f} "
            f"cons {r['consistency']:.4f} {timing}")


def markdown(results: dict) -> str:
    lines = [f"`cvd bench --suite {results['suite']}`, {results['date']}, {results['machine']}; "
             f"{results['seconds']:.0f} s in all.", "",
             "| clip | method | AbsRel | δ1 | consistency | rot. err (°) | ATE % | focal px (true) | end to end (s) "
             "| peak MB | AbsRel / prior | consistency / prior | speed-up vs paper |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    fmt = lambda v, f: "" if v is None else format(v, f)
    for r in results["rows"]:
        if r["exit"]:
            lines.append(f"| {r['clip']} | {r['method']} | exit {r['exit']}: {r['error'].replace('|', '/')} "
                         "| | | | | | | | | | |")
            continue
        lines.append(f"| {r['clip']} | {r['method']} | {r['abs_rel']:.4f} | {r['delta1']:.3f} | {r['consistency']:.4f} "
                     f"| {fmt(r.get('rotation_error_deg'), '.3f')} | {fmt(r.get('ate_percent'), '.3f')} "
                     f"| {_focal(r)} | {fmt(r.get('end_to_end_s'), '.1f')} | {fmt(r.get('peak_rss_mb'), '.0f')} "
                     f"| {fmt(r.get('abs_rel_vs_prior'), '.2f')} | {fmt(r.get('consistency_vs_prior'), '.2f')} "
                     f"| {fmt(r.get('speedup_vs_paper'), '.1f')} |")
    lines += ["", "Time per stage (s), with the instruction set and the fine-tuning's precision:", "",
              "| clip | method | " + " | ".join(STAGES) + " | CPU | precision |",
              "| --- | --- | " + " | ".join("---" for _ in STAGES) + " | --- | --- |"]
    for r in results["rows"]:
        if not r["exit"] and "end_to_end_s" in r:
            lines.append(f"| {r['clip']} | {r['method']} | "
                         + " | ".join(f"{r['seconds'].get(s, 0):.1f}" for s in STAGES)
                         + f" | {r.get('instruction_set') or '?'} | {r.get('precision') or '?'} |")
    lines += ["", f"Fine-tuning working set without activations (model, gradients, Adam moments): "
              f"{results['finetune_static_working_set_mb']} MB (PyD-Net)."]
    if results.get("priors"):
        preset = results["priors"][0]["preset"]
        lines += ["", "Priors (speed at 384x224 in batches of 2, memory: rise of peak resident memory for the model and "
                  "one batch; AbsRel and consistency: means over the clips):", "",
                  f"| prior | weights | parameters | frames/s | memory MB | prior AbsRel | {preset} AbsRel "
                  f"| {preset} consistency | clips |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for p in results["priors"]:
            lines.append(f"| {p['name']} | {p['weights']} | {p['parameters'] / 1e6:.2f} M | {p['fps_384x224']:.1f} "
                         f"| {p['inference_increase_mb']:.0f} | {fmt(p['prior_abs_rel'], '.4f')} "
                         f"| {fmt(p['finetuned_abs_rel'], '.4f')} | {fmt(p['finetuned_consistency'], '.4f')} | {p['clips']} |")
    return "\n".join(lines) + "\n"


def _focal(row: dict) -> str:
    """The focal length found (true), with where it came from when that was not SfM."""
    if not row.get("focal_px"):
        return ""
    source = row.get("focal_source")
    return f"{row['focal_px']:.0f} ({row['true_focal_px']:.0f})" + (f", {source}" if source not in (None, "sfm") else "")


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
