"""``cvd process``: run the stages in order, each cached in ``OUT/work/<stage>``."""

from __future__ import annotations

import resource
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from . import flow, frames, pairs, sfm
from .cache import fingerprint
from .errors import CvdError
from .result import ResultFolder

STAGES = ("frames", "sfm", "pairs", "flow", "prior", "finetune", "export")
AVAILABLE = ("frames", "sfm", "pairs", "flow")


@dataclass
class ProcessConfig:
    """Every stage's config, in one place."""

    frames: frames.FramesConfig = field(default_factory=frames.FramesConfig)
    sfm: sfm.SfmConfig = field(default_factory=sfm.SfmConfig)
    pairs: pairs.PairsConfig = field(default_factory=pairs.PairsConfig)
    flow: flow.FlowConfig = field(default_factory=flow.FlowConfig)


@dataclass
class Result:
    out: Path
    report: dict


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def process(input_path, out, config: ProcessConfig | None = None, stop_after: str | None = None,
            overwrite: bool = False, resume: bool = False, progress: bool = True) -> Result:
    """Run the pipeline on a video file or image folder; results go to ``out``."""
    config = config or ProcessConfig()
    input_path, out = Path(input_path), Path(out)
    if stop_after is not None and stop_after not in STAGES:
        raise CvdError(f"unknown stage {stop_after!r}", hint=f"choose one of {', '.join(STAGES)}")
    if stop_after not in AVAILABLE:
        raise CvdError("the prior, fine-tuning and export stages are not available in this version",
                       hint="run with --stop-after flow (or frames, sfm, pairs)")
    if not input_path.exists():
        raise CvdError(f"input not found: {input_path}", hint="pass a video file or a folder of images")
    result = ResultFolder(out)
    if result.is_complete() and not (overwrite or resume):
        raise CvdError(f"{out} already holds a complete result", hint="pass --overwrite to replace it or --resume to reuse it")
    if overwrite and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    result.report_path.unlink(missing_ok=True)  # the folder is unfinished until the new report is written
    work = out / "work"
    times, summaries, peak = {}, {}, {}

    def timed(name, fn):
        t0 = time.perf_counter()
        value = fn()
        times[name] = round(time.perf_counter() - t0, 3)
        peak[name] = round(_peak_rss_mb(), 1)
        return value

    fr, key = timed("frames", lambda: frames.run(input_path, work, config.frames, progress))
    summaries["frames"] = {"frames": len(fr.frames), "depth_size": fr.depth_size, "sfm_size": fr.sfm_size}
    if stop_after != "frames":
        rec, key = timed("sfm", lambda: sfm.run(fr, work, config.sfm, key))
        summaries["sfm"] = rec.summary
        _export_frames_and_cameras(rec, result)
    if stop_after in ("pairs", "flow"):
        pair_list, key = timed("pairs", lambda: pairs.run(rec, work, config.pairs, key))
        summaries["pairs"] = {"pairs": len(pair_list), "per_frame": round(len(pair_list) / len(rec.cameras.frames), 2)}
    if stop_after == "flow":
        store, key = timed("flow", lambda: flow.run(rec, pair_list, work, config.flow, key, progress))
        summaries["flow"] = {"pairs": len(store.pairs)}
    report = {
        "status": "partial", "stopped_after": stop_after, "input": str(input_path),
        "config": asdict(config), "config_hash": fingerprint(config),
        "stages": summaries, "seconds": times, "peak_rss_mb": peak,
    }
    result.write_report(report)
    return Result(out, report)


def _export_frames_and_cameras(rec: sfm.Reconstruction, result: ResultFolder) -> None:
    """OUT/frames and OUT/cameras.json from the SfM stage (undistorted, depth resolution)."""
    if result.frames_dir.exists():
        shutil.rmtree(result.frames_dir)
    result.frames_dir.mkdir(parents=True)
    for f in rec.cameras.frames:
        shutil.copyfile(rec.image_path(f.name), result.frames_dir / f"{f.name}.png")
    result.write_cameras(rec.cameras)
