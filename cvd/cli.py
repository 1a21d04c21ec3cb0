"""The ``cvd`` command line. Each sub-command mirrors one config dataclass."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from . import __version__
from .cache import STAGES
from .errors import EXIT_USAGE, CvdError
from .models import PRIORS
from .settings import plain_text, setting


class _Parser(argparse.ArgumentParser):
    """argparse with the project's one-line error format."""

    def error(self, message: str):
        sys.stderr.write(f"cvd: error: {message}\nhint: see '{self.prog} --help'\n")
        sys.exit(EXIT_USAGE)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 640x360, got {text!r}")
    return w, h


def _cmd_synth(args) -> int:
    from .synth import SynthConfig, render_clip

    w, h = args.size
    config = SynthConfig(scene=args.scene, frames=args.frames, width=w, height=h, fps=args.fps, seed=args.seed,
                         moving_objects=args.moving_objects, noise=args.noise, blur=args.blur, jerk=args.jerk,
                         exposure=args.exposure, hfov=args.hfov)
    result = render_clip(config, args.out, overwrite=args.overwrite, progress=not args.quiet)
    print(f"wrote {config.frames} frames of '{config.scene}' to {result.root}")
    return 0


def _rgbd_config(args):
    from .rgbd import RgbdConfig

    return RgbdConfig(layout=args.layout, depth_scale=args.depth_scale, color_intrinsics=args.color_intrinsics,
                      depth_intrinsics=args.depth_intrinsics)


def _add_rgbd_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--layout", default="auto", choices=["auto", "frames", "tum"],
                   help="RGB-D folder layout: frames (rgb/, depth/, pose/, camera-intrinsics.txt; 7-Scenes) or tum "
                        "(rgb.txt, depth.txt, groundtruth.txt); auto: whichever the folder holds (default: auto)")
    p.add_argument("--depth-scale", type=float, default=None, metavar="UNITS",
                   help="depth file units per metre (default: the layout's, 1000 for frames, 5000 for tum)")
    p.add_argument("--color-intrinsics", type=_intrinsics, default=None, metavar="FX,FY,CX,CY",
                   help="the colour camera's intrinsics when depth comes from another, unregistered sensor "
                        "(default: those of the folder's intrinsics file, i.e. registered depth)")
    p.add_argument("--depth-intrinsics", type=_intrinsics, default=None, metavar="FX,FY,CX,CY",
                   help="the depth camera's intrinsics (default: the folder's intrinsics file)")


def _eval_ground_truth(args, tmp: Path) -> Path:
    """GT as a result folder: itself, or the frames --gt-frames of an RGB-D folder written to ``tmp``."""
    from .rgbd import looks_like_rgbd, read_rgbd, select_frames, write_ground_truth

    if args.gt_frames is None and ((args.gt / "cameras.json").is_file() or not looks_like_rgbd(args.gt)):
        return args.gt  # a result folder, or neither kind: evaluate() says what a result folder needs
    seq = read_rgbd(args.gt, _rgbd_config(args))
    start, stop, step = args.gt_frames or (0, None, 1)
    return write_ground_truth(seq, select_frames(len(seq), start, stop, step), tmp).root


def _gt_frames(text: str) -> tuple[int, int | None, int]:
    try:
        parts = [int(v) if v else None for v in text.split(":")]
    except ValueError:
        parts = []
    if not 1 <= len(parts) <= 3 or parts[0] is None:
        raise argparse.ArgumentTypeError(f"expected START[:STOP[:STEP]] such as 0:50:2, got {text!r}")
    parts += [None] * (3 - len(parts))
    return parts[0], parts[1], parts[2] or 1


def _cmd_eval(args) -> int:
    import tempfile

    from .metrics import evaluate, format_table
    from .result import write_json_atomic

    with tempfile.TemporaryDirectory(prefix="cvd-eval-gt-") as tmp:
        metrics = evaluate(args.pred, _eval_ground_truth(args, Path(tmp) / "gt"))
    if args.json:
        write_json_atomic(Path(args.json), metrics)
    print(format_table(metrics, by_depth=args.by_depth))
    return 0


def _scene_weights(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated weights such as 0.4,0.3,0.3, got {text!r}")


def _cmd_train_prior(args) -> int:
    from .train_prior import TrainPriorConfig, format_validation, train_prior

    w, h = args.size
    cfg = TrainPriorConfig(prior=args.prior, data=args.data, data_dir=args.data_dir, out=args.out, steps=args.steps,
                           batch_size=args.batch_size, lr=args.lr, width=w, height=h, val_every=args.val_every,
                           seed=args.seed, threads=args.threads, poses_from=args.poses_from, hfov=args.hfov,
                           frame_gap=args.frame_gap, keep_prior=args.keep_prior,
                           pose_warmup=args.pose_warmup, abs_rel_weight=args.abs_rel_weight, ema=args.ema,
                           data_workers=args.data_workers, device=args.device, init=args.weights,
                           command="cvd " + " ".join(sys.argv[1:]),
                           **({"scene_weights": args.scene_weights} if args.scene_weights else {}))
    final = train_prior(cfg, resume=args.resume, progress=not args.quiet)
    print(f"weights: {cfg.out / 'weights.safetensors'}  {format_validation(final)}")
    return 0


def _intrinsics(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected fx,fy,cx,cy such as 500,500,320,180, got {text!r}")
    return values


def _cmd_predict(args) -> int:
    from .frames import FramesConfig
    from .prior import PriorConfig, run_predict

    cfg = PriorConfig(name=args.prior, weights=args.weights, batch_size=args.batch_size)
    frames_cfg = FramesConfig(fps=args.fps, max_frames=args.max_frames, depth_long_side=args.depth_long_side,
                              min_frames=1)
    result = run_predict(args.input, args.out, cfg, frames_cfg, intrinsics=args.intrinsics, hfov=args.hfov,
                         device=args.device, threads=args.threads, overwrite=args.overwrite, progress=not args.quiet)
    print(f"wrote per-frame prior depth for {len(result.read_cameras().frames)} frames to {result.root}")
    return 0


# CLI option -> (config section, field); None means a top-level ProcessConfig field.
PROCESS_OPTIONS = {
    "fps": ("frames", "fps"), "max_frames": ("frames", "max_frames"), "start": ("frames", "start"),
    "end": ("frames", "end"), "sfm_long_side": ("frames", "sfm_long_side"),
    "depth_long_side": ("frames", "depth_long_side"), "keyframes": ("frames", "long_clip_frames"),
    "camera_model": ("sfm", "camera_model"), "intrinsics": ("sfm", "intrinsics"), "fov": ("sfm", "initial_fov"), "mapper": ("sfm", "mapper"),
    "poses": ("sfm", "poses"), "matching": ("sfm", "matching"), "mask_dir": ("sfm", "mask_dir"),
    "max_gap": ("pairs", "max_gap"), "flow_method": ("flow", "method"), "dis_preset": ("flow", "dis_preset"),
    "prior": ("prior", "name"), "weights": ("prior", "weights"),
    "epochs": ("finetune", "epochs"), "lr": ("finetune", "lr"), "resolution": ("finetune", "resolution"),
    "warm_start_steps": ("finetune", "warm_start_steps"), "precision": ("finetune", "precision"),
    "max_depth": ("export", "max_depth"), "voxel_size": ("export", "voxel_size"),
    "device": (None, "device"), "threads": (None, "threads"),
}


def process_config(args):
    """The ProcessConfig of a ``process`` / ``batch`` command line: the preset, then --set, then the options."""
    from .pipeline import apply_settings, load_preset, parse_override

    config = load_preset(args.preset)
    for text in args.set:
        apply_settings(config, parse_override(text), f"--set {text}")
    for option, (section, name) in PROCESS_OPTIONS.items():
        value = getattr(args, option)
        if value is not None:
            setattr(getattr(config, section) if section else config, name, value)
    return config


def _cmd_process(args) -> int:
    from .pipeline import process

    config = process_config(args)
    result = process(args.input, args.out, config, stop_after=args.stop_after, overwrite=args.overwrite,
                     resume=args.resume, progress=not args.quiet)
    print(summary_text(result.report, result.out))
    return 0


LOW_TRIANGULATED = 0.3  # warn below this share of triangulated pixels (measured: rendered clips 0.64-0.98)
LOW_POSE_CONFIDENCE = 0.5  # warn below this share of a frame's flow on its epipolar lines (rendered, right poses: > 0.95)
STEAL_NOTE = 0.05  # note the hypervisor's share of the CPU time above this (a shared cloud machine)


def _focal_lines(focal) -> list[str]:
    """The camera's focal length (a :class:`cvd.sfm.FocalCheck`), with a warning when the clip does not determine it."""
    if not focal:
        return []
    lines = [f"  focal       {focal.px:.0f} px ({'from --intrinsics' if focal.source == 'given' else focal.source})"]
    if not focal.determined:
        used = (f"used the {focal.px:.0f} px of the field-of-view guess instead of the {focal.sfm_px:.0f} px fitted"
                if focal.source == "field of view" else f"kept the {focal.sfm_px:.0f} px fitted")
        lines.append(f"  warning     the clip does not pin down the focal length (9 in 10 of its points are seen from "
                     f"directions under {focal.parallax_deg:.1f} deg apart); {used}. A wrong focal length distorts "
                     "depth and shape: pass --intrinsics fx,fy,cx,cy (or --fov DEG) if you know the camera")
    return lines


def _poses_lines(sfm) -> list[str]:
    """Where the poses came from when not from COLMAP (a :class:`cvd.report.SfmSummary`), and a warning
    for a camera that only turns."""
    if sfm.poses != "flow":
        return []
    # the cause's first clause; report.json holds COLMAP's whole message
    why = f"COLMAP failed: {sfm.colmap_failure.split(': ')[0]}" if sfm.colmap_failure else "--poses flow"
    lines = [f"  poses       from the optical flow ({why})"]
    if sfm.rotation_only:
        lines.append("  warning     the camera only turns (its translation moves points by under 1 px), so depth cannot "
                     "be seen from motion: the depth is the prior's, fine-tuned for consistency between frames only")
    return lines


def _cut_path_lines(sfm) -> list[str]:
    """A warning when the SfM path (:class:`cvd.report.SfmSummary`) was in pieces and the frames off
    its longest piece were dropped."""
    if not sfm.cut_off:
        return []
    cut = sfm.cut_off
    return [f"  warning     the camera path jumps at frame(s) {', '.join(sfm.path_breaks)} with every mapper "
            f"tried: kept its longest piece and dropped the {len(cut)} frame(s) off it ({cut[0]} ... {cut[-1]})"]


def _pose_confidence_lines(confidence: dict[str, float | None]) -> list[str]:
    """A warning naming the frames whose flow mostly leaves their poses' epipolar lines."""
    low = sorted((c, name) for name, c in confidence.items() if c is not None and c < LOW_POSE_CONFIDENCE)
    if not low:
        return []
    named = ", ".join(f"{name} ({100 * c:.0f} %)" for c, name in low[:5]) + (" ..." if len(low) > 5 else "")
    return [f"  warning     {len(low)} frame(s) have under {100 * LOW_POSE_CONFIDENCE:.0f} % of their flow on the epipolar "
            f"lines of their SfM poses: {named}. Moving content (pass --mask-dir) or wrong poses; their depth "
            "rests more on the prior"]


def _finetune_lines(ft) -> list[str]:
    """Pairs used, warm-start warnings and losses of the fine-tuning (a :class:`cvd.report.FinetuneSummary`)."""
    lines = [f"  pairs       {ft.pairs} used ({ft.epoch_pairs} of them in the epochs), "
             f"{ft.pairs_dropped} dropped (too little valid flow)"]
    warm = ft.warm_start
    if warm and warm.triangulated_fraction < LOW_TRIANGULATED:
        lines.append(f"  warning     only {100 * warm.triangulated_fraction:.0f} % of the pixels could be triangulated "
                     "from the flow (little parallax or mostly moving content); the depth elsewhere rests on the prior")
    if warm and warm.restarts:
        lines.append(f"  note        the warm-start loss climbed; it went back to its best state {warm.restarts} time(s) "
                     f"and finished at {warm.lr_scale:.2g}x the learning rate")
    a, b = ft.initial, ft.final
    lines.append(f"  loss        {a.total:.4f} (prior) -> {b.total:.4f} (spatial {a.spatial:.3f} -> {b.spatial:.3f} px, "
                 f"disparity {a.disparity:.3f} -> {b.disparity:.3f})")
    return lines


def _machine_lines(machine, training_dtype: str | None) -> list[str]:
    """What the times were measured on (a :class:`cvd.report.MachineSummary`): device, CPU instruction set,
    training precision."""
    if not machine:
        return []
    where = machine.gpu or f"{machine.cpu} ({machine.instruction_set}, {machine.threads} threads)"
    return [f"  machine     {machine.device}: {where}" + (f", fine-tuned in {training_dtype}" if training_dtype else "")]


def summary_text(report: dict, out: Path) -> str:
    """The one-screen summary printed at the end of ``cvd process``, from its report (see :class:`cvd.report.RunSummary`)."""
    from .report import RunSummary

    r = RunSummary.from_report(report)
    lines = [f"cvd process: {r.status}" + (f" (stopped after '{r.stopped_after}')" if r.stopped_after else "")
             + f" in {r.total_seconds:.1f} s"]
    if r.sfm:
        lines.append(f"  frames      {r.frames} at {r.depth_size[0]}x{r.depth_size[1]}, "
                     f"registered {r.sfm.registered}, sparse points {r.sfm.points}")
        lines += _poses_lines(r.sfm) + _focal_lines(r.sfm.focal) + _cut_path_lines(r.sfm)
    if r.pose_confidence is not None:
        lines += _pose_confidence_lines(r.pose_confidence)
    if r.finetune:
        lines += _finetune_lines(r.finetune)
    if r.inbetween:
        lines.append(f"  in-between  {r.inbetween.frames} frames between the keyframes: {r.inbetween.registered} placed "
                     f"from the flow, {r.inbetween.interpolated} with interpolated poses")
    lines.append("  seconds     " + ", ".join(f"{k} {v:.1f}" for k, v in r.seconds.items())
                 + f"; peak memory {r.peak_rss_mb:.0f} MB")
    lines += _machine_lines(r.machine, r.finetune.training_dtype if r.finetune else None)
    if r.cpu_steal_share > STEAL_NOTE:
        lines.append(f"  note        the hypervisor gave {100 * r.cpu_steal_share:.0f} % of this machine's CPU time to "
                     "others during the run, so these times are longer than the work needs")
    lines.append(f"  results     {out}/: " + ", ".join(r.outputs) + ", report.json")
    return "\n".join(lines)


def _add_setting_option(group, option: str, **kwargs) -> None:
    """``--OPTION`` for the setting ``PROCESS_OPTIONS[option]``; its help is the field's docstring and default."""
    from .pipeline import ProcessConfig

    section, name = PROCESS_OPTIONS[option]
    field = setting(ProcessConfig(), section, name)
    key = f"{section}.{name}" if section else name
    value = format(field.default, "g") if isinstance(field.default, float) else field.default
    shown = "" if field.default is None else f"default: {value}; "  # a None default is explained in the doc
    group.add_argument("--" + option.replace("_", "-"), default=None, help=f"{plain_text(field.doc)} ({shown}{key})",
                       **kwargs)


def _add_config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="default", metavar="NAME|FILE",
                   help="settings preset: a name in pipelines/ (see 'cvd presets') or a .toml file (default: default)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one preset setting, e.g. --set finetune.epochs=5 (repeatable; the value is TOML, "
                        "bare words are strings; docs/presets.md lists every key); the options below win over --set")


def _cmd_batch(args) -> int:
    from .batch import BatchConfig, run_batch

    cfg = BatchConfig(preset=args.preset, overrides=args.set, jobs=args.jobs, threads=args.threads,
                      retry_failed=args.retry_failed, ray_address=args.ray)
    summary = run_batch(args.in_dir, args.out, cfg, progress=not args.quiet)
    counts = ", ".join(f"{v} {k}" for k, v in sorted(summary["counts"].items()))
    print(f"cvd batch: {len(summary['clips'])} clips: {counts}; summary in {args.out / 'batch_summary.json'} and .csv")
    return 0 if all(r["status"] in ("complete", "skipped") for r in summary["clips"]) else 1


def _scale_from(text: str):
    from .interop.scale import parse_scale_from

    return parse_scale_from(text)


def _frame_range(text: str) -> tuple[int | None, int | None]:
    start, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return (int(start) if start else None, int(stop) if stop else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP frame indices such as 0:30 or 10:, got {text!r}")


def _cmd_export(args) -> int:
    from .export import GEOMETRY_FORMATS, ExportConfig, GeometryExport, check_export_request, export_geometry
    from .interop.scale import metric_scale
    from .interop.scene import InteropExport, check_options_used, export_scene
    from .result import ResultFolder

    check_export_request(ResultFolder(args.result), args.out)
    cfg = ExportConfig(max_depth=args.max_depth, voxel_size=args.voxel, point_stride=args.stride,
                       outlier_neighbors=0 if args.no_outlier_removal else ExportConfig.outlier_neighbors)
    scale = metric_scale(ResultFolder(args.result).require(), args.scale_from) if args.scale_from else 1.0
    if args.format in GEOMETRY_FORMATS:
        check_options_used(args.format, half=args.half, mesh=args.mesh, points=args.points, depth_unit=args.depth_unit)
        req = GeometryExport(format=args.format, out=args.out, frames=args.frames, per_frame=args.per_frame,
                             normals=args.normals, tsdf_voxel=args.tsdf_voxel, preview=args.preview, scale=scale)
        written = export_geometry(args.result, req, cfg)
    else:
        written = export_scene(args.result, InteropExport(
            format=args.format, out=args.out, frames=args.frames, scale=scale, depth_unit=args.depth_unit,
            half=args.half, mesh=args.mesh, points=args.points, tsdf_voxel=args.tsdf_voxel, preview=args.preview,
            per_frame=args.per_frame), cfg)
    if args.scale_from:
        print(f"scale: {scale:.6g} m per result unit (--scale-from {args.scale_from.frame})")
    shown = written if len(written) <= 3 else written[:2] + [f"... {len(written) - 2} more"]
    print("wrote " + ", ".join(map(str, shown)))
    return 0


def _cmd_export_model(args) -> int:
    from .models.onnx_export import export_onnx, onnx_max_difference
    from .prior import load_prior

    w, h = args.size
    model, _ = load_prior(args.weights, "cpu", args.prior)
    unchecked = args.onnx.with_name(args.onnx.name + ".unchecked")  # FILE appears only once it passed
    try:
        export_onnx(model, unchecked, w, h)
        if not args.no_check:
            diff = onnx_max_difference(unchecked, model, w, h)
            print(f"onnxruntime vs PyTorch: largest depth difference {diff:.2e}")
            if diff > 1e-4:
                raise CvdError(f"the exported graph differs from PyTorch by {diff:.2e} (more than 1e-4)",
                               hint="report this with the prior and the torch / onnxruntime versions")
        os.replace(unchecked, args.onnx)
    finally:
        unchecked.unlink(missing_ok=True)
    print(f"wrote {args.onnx} ({args.prior}, input 1x3x{h}x{w}, dynamic batch)")
    return 0


def _cmd_bench(args) -> int:
    from .bench import BenchPrior, run_bench

    from dataclasses import replace

    from .bench import SUITES, real_suite

    suite = None
    if args.suite == "real":
        if args.data is None:
            raise CvdError("--suite real needs --data DIR, a real RGB-D folder", hint="see docs/benchmarks.md, 'Real RGB-D'")
        suite = real_suite(args.data, _rgbd_config(args), args.clip_frames, tuple(args.steps), args.clips_per_step,
                           tuple(args.presets))
    elif args.data is not None:
        raise CvdError("--data is for --suite real", hint="the quick and full suites render their own clips")
    if args.set:
        suite = replace(suite or SUITES[args.suite], settings=[*(suite or SUITES[args.suite]).settings, *args.set])
    results = run_bench(args.suite, args.out, threads=args.threads, progress=not args.quiet,
                        priors=[BenchPrior.parse(text) for text in args.prior], suite=suite)
    print(f"cvd bench: {len(results['rows'])} rows in {results['seconds']:.0f} s; "
          f"{args.out / 'results.md'}, results.json and plots in {args.out}")
    return 0


def _cmd_presets(args) -> int:
    from .pipeline import PRESET_DIR, preset_summaries

    summaries = preset_summaries()
    width = max(map(len, summaries))
    for name, line in summaries.items():
        print(f"{name:<{width}}  {line}")
    print(f"(files in {PRESET_DIR}; use --preset NAME or --preset FILE.toml)")
    return 0


LOG_LEVELS = ("debug", "info", "warning", "error")


def configure_logging(level: str) -> None:
    """The ``cvd`` logger's messages at ``level`` and above, one short line each on stderr."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", datefmt="%H:%M:%S"))
    logger = logging.getLogger("cvd")
    logger.handlers[:] = [handler]  # main() may run more than once in a process (tests, notebooks)
    logger.setLevel(level.upper())
    logger.propagate = False


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="cvd", description="Consistent video depth: flicker-free depth maps and point clouds from hand-held clips.")
    parser.add_argument("--version", action="version", version=f"cvd {__version__}")
    parser.add_argument("--debug", action="store_true", help="show Python tracebacks on errors")
    parser.add_argument("--log-level", choices=LOG_LEVELS, default="info",
                        help="messages on stderr: stage starts and ends, and decisions such as fallbacks at info "
                             "(default: info)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("synth", help="render a synthetic hand-held clip with exact depth and poses",
                       description="Render a clip with ground-truth depth and cameras into a result folder (plus video.mp4).")
    p.add_argument("out", type=Path, help="output folder")
    p.add_argument("--scene", default="room", choices=["room", "orbit", "street"], help="scene kind (default: room)")
    p.add_argument("--frames", type=int, default=60, help="number of frames (default: 60)")
    p.add_argument("--size", type=_size, default=(640, 360), metavar="WxH", help="frame size (default: 640x360)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of video.mp4 and the timestamps (default: 30)")
    p.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives the same clip (default: 0)")
    p.add_argument("--moving-objects", type=int, default=0, metavar="K",
                   help="number of independently moving rigid objects; writes masks/ (default: 0)")
    p.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                   help="Gaussian sensor noise, sigma in 8-bit levels (default: 0)")
    p.add_argument("--blur", action="store_true", help="motion blur over one frame interval")
    p.add_argument("--exposure", type=float, default=0.0, metavar="STEP",
                   help="auto exposure: the frames' log gain is a random walk with this step per frame, "
                        "e.g. 0.05 (default: 0, a fixed gain)")
    p.add_argument("--jerk", action="store_true", help="add one sudden rotational jerk of the camera")
    p.add_argument("--hfov", type=float, default=None, metavar="DEG",
                   help="horizontal field of view in degrees (default: drawn from the seed in [55, 70])")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("eval", help="compare a result folder with ground truth",
                       description="Depth, consistency and pose metrics of PRED against GT (frames matched by source_index).")
    p.add_argument("pred", type=Path, help="result folder to evaluate")
    p.add_argument("gt", type=Path, help="ground truth: a result folder (e.g. written by cvd synth), or a real RGB-D "
                                         "folder (see --layout); PRED's frame k is matched to its frame START + k * STEP")
    p.add_argument("--gt-frames", type=_gt_frames, default=None, metavar="START[:STOP[:STEP]]",
                   help="the RGB-D frames PRED was made from, e.g. 300:400:2 for every second frame from 300 "
                        "(default: all, from 0)")
    _add_rgbd_options(p)
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the metrics as JSON")
    p.add_argument("--by-depth", action="store_true",
                   help="also print the error per ground-truth depth band (0-2 m, 2-4 m, ... >= 256 m): the share of "
                        "pixels, of delta1's misses and of AbsRel each holds, and whether it comes out too near or too far")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("train-prior", help="train a depth prior (PyD-Net by default)",
                       description="Train a depth prior; checkpoints every 50 steps into --out, --resume continues.")
    p.add_argument("--prior", default="pydnet", choices=list(PRIORS),
                   help="architecture: pydnet (2.0 M parameters), fastmde (4.2 M), lapdepth-lite (3.3 M) (default: pydnet)")
    p.add_argument("--data", default="synthetic", choices=["synthetic", "rgbd", "stereo", "video"],
                   help="training data: 'synthetic' streams random rendered scenes (default); 'rgbd' reads "
                        "DATA_DIR/frames (or rgb) + DATA_DIR/depth (.npy, or 16-bit png in mm); 'stereo' reads "
                        "rectified pairs in the KITTI raw layout (image_02/data + image_03/data) and trains "
                        "self-supervised (Monodepth losses); 'video' trains self-supervised on frame triplets of "
                        "the videos, image folders and cvd result folders under DATA_DIR (Monodepth2 losses)")
    p.add_argument("data_dir", type=Path, nargs="?", default=None, help="dataset folder for --data rgbd|stereo|video")
    p.add_argument("--poses-from", default="network", choices=["network", "sfm"],
                   help="--data video: camera motion from a pose network trained alongside (default), or from "
                        "the SfM poses of cvd result folders under DATA_DIR (e.g. the output of cvd batch)")
    p.add_argument("--hfov", type=float, default=60.0,
                   help="--data video: horizontal field of view of clips without cameras.json (default: 60)")
    p.add_argument("--frame-gap", type=int, default=1, metavar="N",
                   help="--data video: each target frame t is supervised by frames t-N and t+N; a wider gap "
                        "gives more parallax on slow footage (default: 1)")
    p.add_argument("--keep-prior", type=float, default=0.0, metavar="W",
                   help="--data video with --weights: add W x a scale-invariant loss towards the starting "
                        "weights' depth (a frozen copy), so that what the video leaves unconstrained -- far, "
                        "textureless or static regions -- stays near the prior; 0.1 is measured in "
                        "docs/model_card.md (default: 0)")
    p.add_argument("--pose-warmup", type=int, default=100, metavar="N",
                   help="--data video with the pose network: the depth network stays frozen for the first N "
                        "steps while the fresh pose network learns the motion (default: 100)")
    p.add_argument("--abs-rel-weight", type=float, default=0.0, metavar="W",
                   help="--data synthetic|rgbd: add W x the AbsRel of each image's median-aligned depth to the "
                        "log-depth loss; unlike the log loss it charges an over-estimate linearly, as the "
                        "benchmark does (default: 0)")
    p.add_argument("--scene-weights", type=_scene_weights, default=None, metavar="ROOM,ORBIT,STREET",
                   help="--data synthetic: relative weights of the rendered scene kinds in the training stream, "
                        "e.g. 0.2,0.2,0.6 for more streets (default: 0.4,0.3,0.3)")
    p.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                   help="keep an exponential moving average of the depth network's weights with this decay per "
                        "step (0.998: about the last 500 steps); validation, best.safetensors and "
                        "weights.safetensors use the average; a run resumed with --ema starts averaging there "
                        "(default: 0, off)")
    p.add_argument("--out", type=Path, default=Path("runs/prior"), help="run folder (default: runs/prior)")
    p.add_argument("--steps", type=int, default=4000, help="optimiser steps (default: 4000)")
    p.add_argument("--batch-size", type=int, default=8, help="images per step (default: 8)")
    p.add_argument("--lr", type=float, default=3e-4, help="peak Adam learning rate (default: 3e-4)")
    p.add_argument("--size", type=_size, default=(320, 192), metavar="WxH",
                   help="training resolution, multiples of 64 (default: 320x192)")
    p.add_argument("--val-every", type=int, default=250,
                   help="validate every N steps (default: 250); with --data synthetic on held-out views and on 9 "
                        "held-out rendered sequences (one scale per sequence, as the benchmark scores the prior), "
                        "keeping the weights with the lowest sequence AbsRel in OUT/best.safetensors")
    p.add_argument("--seed", type=int, default=0, help="seed of the data stream and initialisation (default: 0)")
    p.add_argument("--weights", type=Path, default=None, metavar="PATH", help="start from these weights")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="torch device (default: auto)")
    p.add_argument("--threads", type=int, default=0, help="CPU threads for torch, 0 = all (default: 0)")
    p.add_argument("--data-workers", type=int, default=1, choices=[0, 1],
                   help="1: render or read the next batches in a child process while the network trains "
                        "(default); 0: in this process")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train_prior)

    p = sub.add_parser("predict", help="the depth prior alone, frame by frame (the flickering baseline)",
                       description="Run the depth prior on every frame of a video, an image folder or a single "
                                   "image; writes frames/, depth/ (network units) and cameras.json.")
    p.add_argument("input", type=Path, help="video file, jpg/png image, or folder of images")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--prior", default="pydnet", choices=list(PRIORS), help="prior architecture (default: pydnet)")
    p.add_argument("--weights", type=Path, default=None, metavar="PATH",
                   help="checkpoint of that prior (default: the weights shipped with cvd, pydnet only)")
    p.add_argument("--intrinsics", type=_intrinsics, default=None, metavar="FX,FY,CX,CY",
                   help="pinhole intrinsics in input pixels for cameras.json (default: from --hfov)")
    p.add_argument("--hfov", type=float, default=60.0, help="horizontal field of view when --intrinsics is not given (default: 60)")
    p.add_argument("--fps", type=float, default=None, help="resample the clip to this frame rate")
    p.add_argument("--max-frames", type=int, default=None, help="keep at most N frames, uniformly spaced")
    p.add_argument("--depth-long-side", type=int, default=384, help="long side of the depth maps (default: 384)")
    p.add_argument("--batch-size", type=int, default=2, help="frames per forward pass (default: 2)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="torch device (default: auto)")
    p.add_argument("--threads", type=int, default=0, help="CPU threads for torch, 0 = all (default: 0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing result in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_predict)

    p = sub.add_parser("process", help="consistent depth for a video or image folder",
                       description="Run the pipeline on a clip: frames -> sfm -> pairs -> flow -> prior -> "
                                   "finetune -> export. Each stage is cached in OUT/work/ and skipped on rerun "
                                   "when its inputs and config are unchanged. Options override the preset.")
    p.add_argument("input", type=Path, help="video file (mp4, mov, avi, mkv, webm) or folder of jpg/png images")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    _add_config_options(p)
    s = _add_setting_option
    p.add_argument("--stop-after", choices=list(STAGES), default=None, help="last stage to run (default: all)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing result in --out")
    p.add_argument("--resume", action="store_true",
                   help="reuse the cached stages of an existing --out and continue an interrupted fine-tuning")
    s(p, "device", choices=["auto", "cpu", "cuda"])
    s(p, "threads", type=int)
    s(p, "precision", choices=["auto", "fp32", "bf16"])
    g = p.add_argument_group("frames")
    s(g, "fps", type=float)
    s(g, "max_frames", type=int)
    s(g, "start", type=float)
    s(g, "end", type=float)
    s(g, "sfm_long_side", type=int)
    s(g, "depth_long_side", type=int)
    s(g, "keyframes", type=int)
    g = p.add_argument_group("structure from motion")
    s(g, "poses", choices=["colmap", "flow", "auto"])
    s(g, "camera_model", choices=["auto", "SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"])
    s(g, "intrinsics", type=_intrinsics, metavar="FX,FY,CX,CY")
    s(g, "fov", type=float, metavar="DEG")
    s(g, "mapper", choices=["incremental", "global"])
    s(g, "matching", choices=["auto", "exhaustive", "sequential"])
    s(g, "mask_dir", type=Path)
    g = p.add_argument_group("pairs and flow")
    s(g, "max_gap", type=int)
    s(g, "flow_method", choices=["dis", "deepflow", "farneback"])
    s(g, "dis_preset", choices=["ultrafast", "fast", "medium"])
    g = p.add_argument_group("prior and fine-tuning")
    s(g, "prior", choices=list(PRIORS))
    s(g, "weights", type=Path)
    s(g, "epochs", type=int)
    s(g, "lr", type=float)
    s(g, "resolution", type=float)
    s(g, "warm_start_steps", type=int)
    g = p.add_argument_group("export")
    s(g, "max_depth", type=float)
    s(g, "voxel_size", type=float)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_process)

    p = sub.add_parser("batch", help="process every clip under a folder",
                       description="Run cvd process on every clip under IN_DIR (video files, and folders of "
                                   "images), mirroring the layout under OUT_DIR. Rerunning skips clips that are "
                                   "complete with the same settings and resumes interrupted ones; one failing clip "
                                   "never stops the batch. OUT_DIR/batch_summary.json and .csv list every clip "
                                   "(status, error, time, frames, consistency); OUT_DIR/logs/ has one log per clip. "
                                   "Exit code 0 when every clip is complete, 1 when some failed.")
    p.add_argument("in_dir", type=Path, help="folder to search for clips (recursively)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    _add_config_options(p)
    p.add_argument("--jobs", type=int, default=1, help="clips processed at once on this machine (default: 1)")
    p.add_argument("--threads", type=int, default=0,
                   help="threads per clip; 0 = the preset's, or else the cores divided by --jobs (default: 0)")
    p.add_argument("--retry-failed", action="store_true", help="rerun clips that failed in an earlier run")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the clips as Ray tasks: on a private local instance (127.0.0.1, no dashboard) "
                        "without ADDRESS, or on the cluster at ADDRESS (needs pip install 'cvd[ray]')")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_batch)

    p = sub.add_parser("export", help="point clouds, meshes and datasets for other tools from a result folder",
                       description="Point clouds (fused over frames or one per frame) or a TSDF-fused triangle mesh "
                                   "from the depth, frames and cameras of a result folder, written with Open3D; "
                                   "optionally a PNG preview rendered offscreen (no display needed). Or the result "
                                   "for other tools: a COLMAP model (pycolmap), a nerfstudio dataset, 16-bit PNG or "
                                   "EXR depth per frame, a GLB scene with the camera frusta. Units, axes and "
                                   "conventions of each: docs/output_format.md.")
    p.add_argument("result", type=Path, help="result folder (from cvd process, or any folder in the result format)")
    p.add_argument("--format", choices=["ply", "pcd", "xyz", "mesh", "colmap", "nerfstudio", "depth-png", "exr", "glb"],
                   default="ply",
                   help="ply|pcd|xyz: point cloud; mesh: TSDF fusion + marching cubes; colmap: OUT/sparse/0 "
                        "(binary and text) and OUT/images; nerfstudio: OUT/transforms.json, images/, depths/; "
                        "depth-png: 16-bit PNG per frame, named by its frame number in the input, and "
                        "depth_scale.json; exr: float EXR per frame (OpenCV, else the OpenEXR package: "
                        "pip install 'cvd[exr]'); glb: cloud or mesh and camera frusta (pip install 'cvd[glb]') "
                        "(default: ply)")
    p.add_argument("--out", type=Path, default=None,
                   help="output file (a folder with --per-frame and for colmap, nerfstudio, depth-png, exr); a mesh "
                        "is .ply or .obj (default: RESULT/pointcloud.FORMAT, RESULT/mesh.ply, RESULT/pointclouds/, "
                        "RESULT/colmap, RESULT/nerfstudio, RESULT/depth_png, RESULT/depth_exr or RESULT/scene.glb)")
    p.add_argument("--scale-from", type=_scale_from, default=None, metavar="FRAME:X1,Y1:X2,Y2:METRES",
                   help="metric scale for every format: pixels X1,Y1 and X2,Y2 of frame FRAME (its name in "
                        "RESULT/frames, or its index) are METRES apart; depth, poses and points are scaled to "
                        "metres, and --voxel, --max-depth, --tsdf-voxel are then in metres (default: the result's units)")
    p.add_argument("--depth-unit", type=float, default=0.001, metavar="U",
                   help="depth-png and nerfstudio: depth per step of the 16-bit PNGs, depth = value * U; nerfstudio "
                        "reads it as its dataparser's depth_unit_scale_factor (default: 0.001, millimetres of metres)")
    p.add_argument("--half", action="store_true", help="exr: half-float (16-bit) instead of single-float values")
    p.add_argument("--mesh", action="store_true", help="glb: the TSDF mesh instead of the fused point cloud")
    p.add_argument("--points", choices=["auto", "sparse", "fused"], default="auto",
                   help="colmap: points3D from structure from motion's sparse points with their tracks (in "
                        "RESULT/work/sfm) or the fused depth cloud without tracks; auto: sparse where present "
                        "(default: auto)")
    p.add_argument("--frames", type=_frame_range, default=(None, None), metavar="START:STOP",
                   help="frame indices to use, Python-style and STOP excluded, e.g. 0:30 (default: all)")
    p.add_argument("--per-frame", action="store_true", help="one point cloud per frame instead of one fused cloud")
    p.add_argument("--voxel", type=float, default=None,
                   help="point-cloud voxel size in the result's units (default: median depth / 256)")
    p.add_argument("--max-depth", type=float, default=None,
                   help="leave out depth beyond this, in the result's units (default: 95th percentile)")
    p.add_argument("--stride", type=int, default=2, help="use every N-th pixel in x and y for point clouds (default: 2)")
    p.add_argument("--no-outlier-removal", action="store_true", help="keep points that statistical outlier removal drops")
    p.add_argument("--normals", action="store_true", help="estimate point normals, oriented towards the cameras")
    p.add_argument("--tsdf-voxel", type=float, default=None, help="TSDF voxel size for meshes (default: median depth / 128)")
    p.add_argument("--preview", type=Path, default=None, metavar="PNG",
                   help="also render the cloud or mesh to this PNG (Open3D offscreen, CPU)")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("export-model", help="export a depth prior as ONNX",
                       description="Write a prior as an ONNX graph: input 'image' (B, 3, H, W) float32 RGB in [0, 1], "
                                   "output 'depth' (B, 1, H, W) in network units; the batch is dynamic, the size fixed. "
                                   "Then runs it with onnxruntime and compares with PyTorch (must agree within 1e-4).")
    p.add_argument("--prior", default="pydnet", choices=list(PRIORS), help="architecture (default: pydnet)")
    p.add_argument("--weights", type=Path, default=None, metavar="PATH",
                   help="checkpoint of that prior (default: the weights shipped with cvd, pydnet only)")
    p.add_argument("--onnx", type=Path, required=True, metavar="FILE", help="ONNX file to write")
    p.add_argument("--size", type=_size, default=(384, 224), metavar="WxH", help="input size (default: 384x224)")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime comparison")
    p.set_defaults(func=_cmd_export_model)

    p = sub.add_parser("bench", help="accuracy, consistency, time and memory on rendered clips",
                       description="Render the suite's clips (room, orbit, street, room with 2 moving objects, a "
                                   "shaky clip with blur and noise; fixed seeds) and run the prior alone and the "
                                   "default, fast and paper presets on each. Writes OUT/results.json, results.md "
                                   "and plots; a rerun continues an interrupted benchmark.")
    p.add_argument("--suite", choices=["quick", "full", "real"], default="quick",
                   help="quick: 12 frames at 320x180, depth at 192x108 (about 17 minutes on 2 AVX2 cores); full: 60 frames at "
                        "640x360 (about 2 hours, mostly the paper preset); real: clips cut from the real RGB-D folder "
                        "--data, scored against its sensor depth and poses (default: quick)")
    p.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help="--suite real: the RGB-D folder (layouts: see --layout)")
    p.add_argument("--clip-frames", type=int, default=50, metavar="N", help="--suite real: frames per clip (default: 50)")
    p.add_argument("--steps", type=int, nargs="+", default=[1, 2], metavar="STEP",
                   help="--suite real: clips take every STEP-th frame, for each STEP given (default: 1 2)")
    p.add_argument("--clips-per-step", type=int, default=None, metavar="K",
                   help="--suite real: K clips per step spread over the sequence (default: every non-overlapping one)")
    p.add_argument("--presets", nargs="+", default=["default"], metavar="PRESET",
                   help="--suite real: the presets run on each clip (default: default)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a setting for every run, as in cvd process (e.g. sfm.initial_fov=60; repeatable): measure a "
                        "setting on your own captures; give another --out for each variant")
    _add_rgbd_options(p)
    p.add_argument("--out", type=Path, default=Path("runs/bench"), help="output folder (default: runs/bench)")
    p.add_argument("--threads", type=int, default=0, help="threads per run, 0 = all cores (default: 0)")
    p.add_argument("--prior", action="append", default=[], metavar="NAME[=WEIGHTS]",
                   help="also run the default preset with this prior (e.g. fastmde=runs/fastmde/weights.safetensors; "
                        "repeatable) and add a table of the priors: parameters, speed, memory, AbsRel alone and "
                        "fine-tuned. PyD-Net with the shipped weights is always in it")
    p.add_argument("--quiet", action="store_true", help="no per-run lines")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("presets", help="list the settings presets", description="List the presets in pipelines/ with one line each.")
    p.set_defaults(func=_cmd_presets)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return EXIT_USAGE
    configure_logging(args.log_level)
    try:
        code = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, inside the handlers below
        return code
    except CvdError as exc:
        if args.debug:
            raise
        sys.stderr.write(f"cvd: error: {exc.message}\n")
        sys.stderr.write(f"hint: {exc.hint or f'see cvd {args.command} --help'}\n")
        return exc.code
    except BrokenPipeError:  # stdout closed early (cvd ... | head): stop quietly, as other tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except KeyboardInterrupt:
        if args.debug:
            raise
        sys.stderr.write("cvd: interrupted\nhint: finished stages and fine-tuning checkpoints are kept in OUT/work; "
                         "rerun the same command with --resume to continue\n")
        return 130
    except Exception as exc:  # an unexpected failure: short message unless --debug
        if args.debug:
            raise
        sys.stderr.write(f"cvd: error: internal error: {type(exc).__name__}: {exc}\n"
                         "hint: rerun with --debug for the traceback and report it\n")
        return 1


if __name__ == "__main__":
    sys.exit(main())
