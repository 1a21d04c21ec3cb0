"""``cvd process``: run the stages in order, each cached in ``OUT/work/<stage>``.

The whole configuration is one :class:`ProcessConfig`; presets are TOML files in
``pipelines/`` with one table per stage (``[frames]``, ``[sfm]``, ... ``[export]``)
plus top-level ``device`` and ``threads``. The folder is installed as the package
``cvd.presets`` (pyproject.toml), and the files are read through :mod:`importlib.resources`.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import logging
import resource
import shutil
import sys
import time
import types
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path

from . import export, finetune, flow, flow_poses, frames, inbetween, pairs, prior, sfm
from .cache import STAGES, StageDir, fingerprint
from .device import (check_device_name, cpu_ticks, limit_cpu_threads, machine_summary, proc_status_mb,
                     release_free_memory, select_device)
from .errors import CvdError
from .result import ResultFolder, read_image

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# Where presets come from: the package cvd.presets, which pyproject.toml maps onto pipelines/ (a
# Traversable: a folder in the checkout for an editable install, in site-packages for a wheel)
PRESET_PACKAGE = "cvd.presets"
PRESET_DIR = importlib.resources.files(PRESET_PACKAGE)
MIN_FRAMES = 8
log = logging.getLogger(__name__)


@dataclass
class ProcessConfig:
    """Every stage's config, in one place: its defaults are the ``default`` preset."""

    frames: frames.FramesConfig = field(default_factory=lambda: frames.FramesConfig(min_frames=MIN_FRAMES))
    """Decoding and frame selection."""
    sfm: sfm.SfmConfig = field(default_factory=sfm.SfmConfig)
    """Structure from motion."""
    pairs: pairs.PairsConfig = field(default_factory=pairs.PairsConfig)
    """Frame pairs."""
    flow: flow.FlowConfig = field(default_factory=flow.FlowConfig)
    """Optical flow and its checks."""
    prior: prior.PriorConfig = field(default_factory=prior.PriorConfig)
    """The single-image depth prior."""
    finetune: finetune.FinetuneConfig = field(default_factory=finetune.FinetuneConfig)
    """Test-time training."""
    inbetween: inbetween.InbetweenConfig = field(default_factory=inbetween.InbetweenConfig)
    """Poses and depth of the frames between keyframes."""
    export: export.ExportConfig = field(default_factory=export.ExportConfig)
    """Depth video and point cloud."""
    device: str = "auto"
    """Where the networks run: auto (CUDA when present), cpu or cuda."""
    threads: int = 0
    """CPU threads for torch, OpenCV and COLMAP (0: all cores; COLMAP's incremental mapper always runs on
    one, so that a rerun gives the same map)."""
    def validate(self) -> None:
        """Check every stage's settings, so that a bad one stops the run before any stage starts."""
        for stage_config in (self.frames, self.sfm, self.pairs, self.flow, self.prior, self.finetune, self.inbetween,
                             self.export):
            stage_config.validate()
        check_device_name(self.device)
        if self.threads < 0:
            raise CvdError(f"threads must be >= 0 (0: all cores), got {self.threads}")


RUNTIME_FIELDS = ("device", "threads")  # where and how fast it runs, not what it computes


def preset_names() -> list[str]:
    return sorted(p.name.removesuffix(".toml") for p in PRESET_DIR.iterdir() if p.name.endswith(".toml") and p.is_file())


def preset_summaries() -> dict[str, str]:
    """Each preset's name and the first line of its leading comment."""
    out = {}
    for name in preset_names():
        first = (PRESET_DIR / f"{name}.toml").read_text(encoding="utf-8").splitlines()[:1]
        out[name] = first[0].lstrip("# ").strip() if first and first[0].startswith("#") else ""
    return out


def settings_hash(config: "ProcessConfig") -> str:
    """Hash of everything that decides the result (the runtime fields are left out)."""
    settings = asdict(config)
    for name in RUNTIME_FIELDS:
        settings.pop(name)
    return fingerprint(settings)


def parse_override(text: str) -> dict:
    """``section.key=value`` (value in TOML syntax; bare words are strings) as a nested dict."""
    name, sep, raw = text.partition("=")
    parts = name.strip().split(".")
    if not sep or not all(parts) or len(parts) > 2:
        raise CvdError(f"--set {text!r} is not section.key=value", hint="e.g. --set finetune.epochs=5 or --set threads=2")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return {parts[0]: {parts[1]: value}} if len(parts) == 2 else {parts[0]: value}


def _convert(value, annotation, where: str):
    """Coerce a TOML value to a dataclass field's annotated type (Path, tuple, optional)."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _convert(value, inner[0], where) if inner else value
    if annotation is Path:
        return Path(value)
    if origin is tuple:
        return tuple(value)
    if annotation is float and isinstance(value, int):
        return float(value)
    if annotation in (int, float, str, bool) and not isinstance(value, annotation):
        raise CvdError(f"{where} must be {annotation.__name__}, got {value!r}", hint="fix the preset file or the --set value")
    return value


def apply_settings(config: ProcessConfig, settings: dict, source: str) -> ProcessConfig:
    """Set fields of ``config`` from a nested dict (a parsed preset); unknown keys are errors."""
    top = typing.get_type_hints(ProcessConfig)
    for name, value in settings.items():
        if name not in top:
            raise CvdError(f"{source}: unknown setting {name!r}", hint=f"known: {', '.join(top)}")
        is_section = dataclasses.is_dataclass(top[name])
        if is_section != isinstance(value, dict):
            raise CvdError(f"{source}: {name!r} is " + (f"a section; set its keys as {name}.KEY" if is_section else "a single value"),
                           hint=f"known in [{name}]: {', '.join(typing.get_type_hints(top[name]))}" if is_section else None)
        if is_section:
            section = getattr(config, name)
            hints = typing.get_type_hints(type(section))
            for key, v in value.items():
                if key not in hints:
                    raise CvdError(f"{source}: unknown setting {name}.{key}",
                                   hint=f"known in [{name}]: {', '.join(hints)}")
                setattr(section, key, _convert(v, hints[key], f"{name}.{key}"))
        else:
            setattr(config, name, _convert(value, top[name], name))
    return config


def load_preset(name_or_path: str | Path) -> ProcessConfig:
    """A ProcessConfig from a preset name in ``pipelines/`` (e.g. "default", "paper") or a TOML path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = PRESET_DIR / f"{name_or_path}.toml"  # a Traversable, read the same way as a Path
    if not path.is_file():
        raise CvdError(f"preset not found: {name_or_path}", hint=f"use one of {', '.join(preset_names())} or a .toml file")
    try:
        settings = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise CvdError(f"cannot parse preset {path}: {exc}", hint="fix the TOML syntax")
    return apply_settings(ProcessConfig(), settings, str(path))


@dataclass
class Result:
    """What :func:`process` returns: the result folder and its report. :meth:`load` (or any field of
    :class:`cvd.api.ClipResult` straight on it: ``result.depth``, ``result.K``, ...) reads the folder."""

    out: Path
    report: dict

    def load(self):
        """The result folder as a :class:`cvd.api.ClipResult` (depth, valid, K, cam_from_world, images, ...),
        read once and kept."""
        cached = self.__dict__.get("_clip")
        if cached is None:
            from .api import load
            cached = self.__dict__["_clip"] = load(self.out)
        return cached

    def __getattr__(self, name):
        from .api import FIELDS
        if name in FIELDS and name != "report":
            return getattr(self.load(), name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")


def _peak_rss_mb() -> float:
    """This process's peak resident memory in MB. Linux's ru_maxrss survives exec, so a ``cvd process``
    started by a large parent (a benchmark, a batch driver) would report the parent's peak: the
    kernel's per-image high-water mark (VmHWM) is read where there is one."""
    peak = proc_status_mb("VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _record_stamp(work: Path, stage: str) -> int | None:
    """When the stage's completion record was written (None: there is none); unchanged by a run that reused it."""
    record = StageDir(work, stage).record
    return record.stat().st_mtime_ns if record.is_file() else None


def _cpu_seconds() -> float:
    """User and system CPU time of this process so far, all its threads."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def process(input_path, out, config: ProcessConfig | None = None, stop_after: str | None = None,
            overwrite: bool = False, resume: bool = False, progress: bool = True) -> Result:
    """Run the pipeline on a video file or image folder; results go to ``out``.

    ``stop_after`` ends after that stage (the report then says "partial");
    stages whose inputs and config are unchanged are reused from ``out/work``.
    """
    config = config or ProcessConfig()
    input_path, out = Path(input_path), Path(out)
    if stop_after is not None and stop_after not in STAGES:
        raise CvdError(f"unknown stage {stop_after!r}", hint=f"choose one of {', '.join(STAGES)}")
    if not input_path.exists():
        raise CvdError(f"input not found: {input_path}", hint="pass a video file or a folder of images")
    config.validate()
    result = ResultFolder(out)
    if result.is_complete() and not (overwrite or resume):
        raise CvdError(f"{out} already holds a complete result", hint="pass --overwrite to replace it or --resume to reuse it")
    if overwrite and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    result.report_path.unlink(missing_ok=True)  # the folder is unfinished until the new report is written
    work = out / "work"
    times, cpu_times, summaries, peak = {}, {}, {}, {}
    last = stop_after or STAGES[-1]
    wanted = lambda stage: STAGES.index(stage) <= STAGES.index(last)

    def timed(name, fn):
        log.info("%s: started", name)
        record_before = _record_stamp(work, name)
        t0, c0 = time.perf_counter(), _cpu_seconds()
        value = fn()
        release_free_memory()
        times[name] = round(time.perf_counter() - t0, 3)
        cpu_times[name] = round(_cpu_seconds() - c0, 3)
        peak[name] = round(_peak_rss_mb(), 1)
        reused = record_before is not None and record_before == _record_stamp(work, name)
        log.info("%s: %s in %.1f s", name, "reused from the cache" if reused else "done", times[name])
        return value

    limit_cpu_threads(config.threads)  # OpenCV's pool too, from the first stage on
    t_start, ticks_start = time.perf_counter(), cpu_ticks()
    fr, key = timed("frames", lambda: frames.run(input_path, work, config.frames, progress))
    summaries["frames"] = {"frames": len(fr.frames), "depth_size": fr.depth_size, "sfm_size": fr.sfm_size}
    device = select_device(config.device, config.threads) if wanted("prior") or config.sfm.poses != "colmap" else None
    if wanted("sfm"):
        rec, key = timed("sfm", lambda: sfm.run(fr, work, config.sfm, key, config.threads,
                                                *_poses_from_flow(fr, config, device)))
        summaries["sfm"] = rec.summary
        _export_frames_and_cameras(rec, result)
    if wanted("pairs"):
        pair_list, key = timed("pairs", lambda: pairs.run(rec, work, config.pairs, key))
        summaries["pairs"] = {"pairs": len(pair_list), "per_frame": round(len(pair_list) / len(rec.cameras.frames), 2)}
    if wanted("flow"):
        store, key = timed("flow", lambda: flow.run(rec, pair_list, work, config.flow, key, progress, config.threads))
        summaries["flow"] = {"pairs": len(store.pairs), "pose_confidence": store.pose_confidence(rec.cameras.frames)}
    if wanted("prior"):
        prior_depth, prior_key = timed("prior", lambda: prior.run(rec, work, config.prior, key, device, progress))
        summaries["prior"] = prior_depth.summary
    if wanted("finetune"):
        tuned, key = timed("finetune", lambda: finetune.run(rec, store, prior_depth, config.prior, work,
                                                            config.finetune, (key, prior_key), device, progress))
        summaries["finetune"] = tuned.summary
    between = None
    if wanted("inbetween") and fr.inbetween:
        between, key = timed("inbetween", lambda: inbetween.run(fr, rec, tuned, prior_depth, work, config.inbetween,
                                                                config.finetune, config.prior, config.flow, key, device,
                                                                progress))
        summaries["inbetween"] = between.summary
        _export_inbetween(rec, between, result)
    if wanted("export"):
        images = [read_image(rec.image_path(f.name)) for f in rec.cameras.frames]
        fps = _clip_fps(rec.cameras.frames + (between.cameras if between else []))
        summaries["export"] = timed("export", lambda: export.run(result, rec.cameras, images, prior_depth.depth,
                                                                 tuned.depth, config.export, fps, progress, between))
    report = {
        "status": "complete" if last == STAGES[-1] else "partial", "stopped_after": stop_after,
        "input": str(input_path), "config": asdict(config), "config_hash": settings_hash(config),
        "stages": summaries, "seconds": times, "total_seconds": round(time.perf_counter() - t_start, 3),
        "cpu_seconds": cpu_times, "peak_rss_mb": peak,
    }
    report["machine"] = machine_summary(device)
    ticks_end = cpu_ticks()
    if ticks_start and ticks_end and ticks_end[1] > ticks_start[1]:
        report["cpu_steal_share"] = round((ticks_end[0] - ticks_start[0]) / (ticks_end[1] - ticks_start[1]), 4)
    if last == STAGES[-1]:
        report["outputs"] = {"frames": "frames/", "depth": "depth/", "depth_vis": "depth_vis/", "video": "depth.mp4",
                             "point_cloud": "pointcloud.ply", "cameras": "cameras.json"}
    result.write_report(report)
    return Result(out, report)


def _poses_from_flow(fr: frames.Frames, config: ProcessConfig, device) -> tuple:
    """The SfM stage's fallback (:func:`cvd.flow_poses.reconstruct` with the prior network) and the
    settings it reads beyond the stage's own, or (None, None) where ``sfm.poses`` is "colmap"."""
    if config.sfm.poses == "colmap":
        return None, None

    def depth_of(images):
        model, _ = prior.load_prior(config.prior.weights, device, config.prior.name)
        return prior.predict_depth(model, images, config.prior.batch_size)

    return (lambda root: flow_poses.reconstruct(fr, config.sfm, config.flow, depth_of, root),
            {"prior": asdict(config.prior), "flow": asdict(config.flow)})


def _clip_fps(cameras: list) -> float:
    """Frames per second of the written frames (from their timestamps), within 1-60."""
    t = sorted(f.timestamp for f in cameras)
    if len(t) < 2 or t[-1] <= t[0]:
        return 10.0
    return max(1.0, min(60.0, (len(t) - 1) / (t[-1] - t[0])))


def _export_frames_and_cameras(rec: sfm.Reconstruction, result: ResultFolder) -> None:
    """OUT/frames and OUT/cameras.json from the SfM stage (undistorted, depth resolution)."""
    if result.frames_dir.exists():
        shutil.rmtree(result.frames_dir)
    result.frames_dir.mkdir(parents=True)
    for f in rec.cameras.frames:
        shutil.copyfile(rec.image_path(f.name), result.frames_dir / f"{f.name}.png")
    result.write_cameras(rec.cameras)


def _export_inbetween(rec: sfm.Reconstruction, between: inbetween.Inbetween, result: ResultFolder) -> None:
    """The frames between keyframes into OUT/frames, and every frame's camera, in time order, into OUT/cameras.json."""
    for f in between.cameras:
        shutil.copyfile(between.image_path(f.name), result.frames_dir / f"{f.name}.png")
    frames_in_order = sorted(rec.cameras.frames + between.cameras, key=lambda f: f.source_index)
    result.write_cameras(dataclasses.replace(rec.cameras, frames=frames_in_order))
