"""``cvd batch``: every clip under a folder through ``cvd process``, resumable and failure-tolerant.

Each clip runs as its own ``python -m cvd process`` (locally, in a pool of ``jobs`` processes,
or as a Ray task), so one failure, crash or memory blow-up never takes the batch down. Per clip
``OUT/<clip>/`` is the result folder and ``OUT/logs/<clip>.log`` / ``.json`` its log and
status; ``OUT/batch_summary.json`` and ``.csv`` are rebuilt from the statuses after every clip.
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import io
import os
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from .errors import CvdError
from .frames import IMAGE_SUFFIXES, VIDEO_SUFFIXES
from .progress import progress_bar
from .result import ResultFolder, read_json, write_json_atomic

SAFE_CHARS = re.compile(r"[^A-Za-z0-9._-]")
SUMMARY_FIELDS = ("clip", "output", "status", "exit_code", "error", "seconds", "frames", "registered",
                  "consistency_px_prior", "consistency_px_final", "log")


@dataclass
class BatchConfig:
    """jobs: clips processed at once on this machine; threads: torch/COLMAP threads per clip
    (0: the machine's cores divided by ``jobs``); retry_failed: rerun clips that failed before;
    ray_address: run the clips as Ray tasks ("local" starts a private instance on 127.0.0.1)."""

    preset: str = "default"
    overrides: list[str] = field(default_factory=list)
    jobs: int = 1
    threads: int = 0
    retry_failed: bool = False
    ray_address: str | None = None


@dataclass
class Clip:
    source: Path  # a video file or a folder of images, inside the input folder
    name: str  # the source's path relative to the input folder (posix), as shown to the user
    output: str  # the derived, safe output path relative to OUT_DIR (posix)


def _safe_component(part: str) -> str:
    cleaned = SAFE_CHARS.sub("_", part).lstrip(".")
    return cleaned or "_"


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root)
        return True
    except ValueError:
        return False


def find_clips(in_dir: Path) -> tuple[list[Clip], list[str]]:
    """The clips under ``in_dir`` (video files, and folders that hold images) and the notes on
    what was skipped. Symbolic links are not followed out of ``in_dir``."""
    in_dir = Path(in_dir)
    if not in_dir.is_dir():
        raise CvdError(f"input folder not found: {in_dir}", hint="cvd batch IN_DIR --out OUT_DIR")
    root = in_dir.resolve()
    found: list[tuple[Path, str]] = []
    skipped = []
    for dirpath, dirnames, filenames in os.walk(in_dir, followlinks=False):
        here = Path(dirpath)
        for d in list(dirnames):
            if (here / d).is_symlink():
                skipped.append(f"{(here / d).relative_to(in_dir).as_posix()}: symbolic link to a folder, not followed")
                dirnames.remove(d)
            elif d.startswith("."):
                dirnames.remove(d)
        dirnames.sort()
        images = False
        for name in sorted(filenames):
            path = here / name
            suffix = path.suffix.lower()
            if suffix not in VIDEO_SUFFIXES and suffix not in IMAGE_SUFFIXES:
                continue
            if path.is_symlink() and not _inside(path, root):
                skipped.append(f"{path.relative_to(in_dir).as_posix()}: symbolic link out of the input folder")
                continue
            if suffix in VIDEO_SUFFIXES:
                found.append((path, path.relative_to(in_dir).as_posix()))
            else:
                images = True
        if images:
            rel = here.relative_to(in_dir).as_posix()
            found.append((here, rel if rel != "." else in_dir.resolve().name))
    return _assign_outputs(found), skipped


def _assign_outputs(found: list[tuple[Path, str]]) -> list[Clip]:
    """Safe output paths that mirror the input layout: components sanitised, a video's suffix
    dropped; where two clips would share a folder (or one would sit inside another's), each
    of them gets a short hash of its source name appended."""
    def base(name: str, is_video: bool) -> list[str]:
        parts = [_safe_component(p) for p in PurePosixPath(name).parts]
        if is_video:
            stem = PurePosixPath(name).stem
            parts[-1] = _safe_component(stem)
        return parts

    proposals = [base(name, path.is_file()) for path, name in found]
    keys = ["/".join(p).lower() for p in proposals]
    clash = set()
    for a, ka in enumerate(keys):
        for b, kb in enumerate(keys):
            if a != b and (ka == kb or kb.startswith(ka + "/")):
                clash.add(a)
    clips = []
    for k, ((path, name), parts) in enumerate(zip(found, proposals)):
        if k in clash:
            parts = parts[:-1] + [f"{parts[-1]}-{hashlib.sha1(name.encode()).hexdigest()[:6]}"]
        clips.append(Clip(path, name, "/".join(parts)))
    return clips


def _status_path(out_dir: Path, clip: Clip) -> Path:
    return out_dir / "logs" / f"{clip.output}.json"


def _log_path(out_dir: Path, clip: Clip) -> Path:
    return out_dir / "logs" / f"{clip.output}.log"


def _is_done(out_dir: Path, clip: Clip, config_hash: str) -> bool:
    result = ResultFolder(out_dir / clip.output)
    if not result.is_complete():
        return False
    return result.read_report().get("config_hash") == config_hash


def _last_error(log: Path) -> str:
    lines = log.read_text(errors="replace").splitlines() if log.is_file() else []
    errors = [ln for ln in lines if ln.startswith("cvd: error:")]
    if errors:
        return errors[-1][len("cvd: error:"):].strip()
    return lines[-1].strip() if lines else "no output"


def clip_command(clip: Clip, out_dir: Path, cfg: BatchConfig, threads: int) -> list[str]:
    cmd = [sys.executable, "-m", "cvd", "process", str(clip.source), "--out", str(out_dir / clip.output),
           "--preset", cfg.preset, "--threads", str(threads), "--resume", "--quiet"]
    for text in cfg.overrides:
        cmd += ["--set", text]
    return cmd


def process_clip(clip: Clip, out_dir: Path, cfg: BatchConfig, threads: int, config_hash: str) -> dict:
    """Run one clip (holding its lock) and write its status file; returns the status."""
    out_dir = Path(out_dir)
    status_path, log = _status_path(out_dir, clip), _log_path(out_dir, clip)
    log.parent.mkdir(parents=True, exist_ok=True)
    lock_path = out_dir / "logs" / f"{clip.output}.lock"
    with open(lock_path, "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return {"clip": clip.name, "output": clip.output, "status": "busy",
                    "error": "another cvd batch is processing this clip", "exit_code": None}
        t0 = time.perf_counter()
        cmd = clip_command(clip, out_dir, cfg, threads)
        with open(log, "w") as fh:
            fh.write("$ " + " ".join(cmd) + "\n")
            fh.flush()
            rc = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL)
        status = {"clip": clip.name, "output": clip.output, "config_hash": config_hash, "exit_code": rc,
                  "seconds": round(time.perf_counter() - t0, 1), "log": log.relative_to(out_dir).as_posix()}
        if rc == 0 and _is_done(out_dir, clip, config_hash):
            status["status"], status["error"] = "complete", ""
        else:
            status["status"], status["error"] = "failed", _last_error(log) if rc else "no complete result was written"
        write_json_atomic(status_path, status)
        return status


def _row(out_dir: Path, clip: Clip, status: dict) -> dict:
    """One summary row: the clip's status plus figures from its report."""
    row = {k: status.get(k, "") for k in SUMMARY_FIELDS}
    row["clip"], row["output"] = clip.name, clip.output
    report = ResultFolder(out_dir / clip.output).read_report() if status.get("status") in ("complete", "skipped") else None
    if report:
        st = report.get("stages", {})
        row["frames"] = st.get("export", {}).get("frames") or st.get("frames", {}).get("frames", "")  # with in-between frames
        row["registered"] = st.get("sfm", {}).get("registered", "")
        ft = st.get("finetune", {})
        if ft:
            row["consistency_px_prior"] = round(ft["initial"]["spatial"], 4)
            row["consistency_px_final"] = round(ft["final"]["spatial"], 4)
    return row


def write_summary(out_dir: Path, clips: list[Clip], statuses: dict[str, dict], skipped_inputs: list[str]) -> dict:
    rows = [_row(out_dir, c, statuses.get(c.output, {"status": "pending"})) for c in clips]
    counts = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    summary = {"clips": rows, "counts": counts, "inputs_skipped": skipped_inputs}
    write_json_atomic(out_dir / "batch_summary.json", summary)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=SUMMARY_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    tmp = out_dir / "batch_summary.csv.tmp"
    tmp.write_text(buf.getvalue())
    os.replace(tmp, out_dir / "batch_summary.csv")
    return summary


def _plan(out_dir: Path, clips: list[Clip], cfg: BatchConfig, config_hash: str) -> tuple[list[Clip], dict[str, dict]]:
    """Which clips to run, and the status of the ones left as they are."""
    todo, statuses = [], {}
    for clip in clips:
        if _is_done(out_dir, clip, config_hash):
            statuses[clip.output] = {"status": "skipped", "error": "complete with the same settings",
                                     "exit_code": 0, "log": _log_path(out_dir, clip).relative_to(out_dir).as_posix()}
            continue
        path = _status_path(out_dir, clip)
        previous = read_json(path, "clip status") if path.is_file() else None
        if previous and previous.get("status") == "failed" and previous.get("config_hash") == config_hash \
                and not cfg.retry_failed:
            statuses[clip.output] = {**previous, "error": previous["error"] + " (not rerun; --retry-failed reruns it)"}
            continue
        todo.append(clip)
    return todo, statuses


def _threads_per_job(cfg: BatchConfig, preset_threads: int) -> int:
    if cfg.threads > 0:
        return cfg.threads
    if preset_threads > 0:
        return preset_threads
    return max(1, (os.cpu_count() or 1) // max(1, cfg.jobs))


def run_batch(in_dir: Path, out_dir: Path, cfg: BatchConfig, progress: bool = True) -> dict:
    """Process every clip under ``in_dir`` into ``out_dir``; returns the summary."""
    from .pipeline import apply_settings, load_preset, parse_override, settings_hash

    if cfg.jobs < 1:
        raise CvdError("--jobs must be at least 1")
    ray = _import_ray() if cfg.ray_address is not None else None
    config = load_preset(cfg.preset)  # checks the preset and the overrides before any clip runs
    for text in cfg.overrides:
        apply_settings(config, parse_override(text), f"--set {text}")
    config.validate()
    config_hash = settings_hash(config)
    clips, skipped_inputs = find_clips(in_dir)
    if not clips:
        raise CvdError(f"no clips found under {in_dir}",
                       hint=f"a clip is a video ({', '.join(sorted(VIDEO_SUFFIXES))}) or a folder of jpg/png images")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    threads = _threads_per_job(cfg, config.threads)
    todo, statuses = _plan(out_dir, clips, cfg, config_hash)
    write_summary(out_dir, clips, statuses, skipped_inputs)

    bar = progress_bar(None, progress, total=len(clips), initial=len(clips) - len(todo), unit="clip",
                       desc="cvd batch")

    def done(clip: Clip, status: dict) -> None:
        statuses[clip.output] = status
        write_summary(out_dir, clips, statuses, skipped_inputs)
        bar.update(1)
        line = f"{clip.name}: {status['status']}" + (f" in {status['seconds']:.0f} s" if status.get("seconds") else "")
        if status["status"] != "complete":
            line += f" ({status.get('error', '')})"
        if progress:
            bar.write(line)

    if ray is not None:
        _run_with_ray(ray, todo, out_dir, cfg, threads, config_hash, done)
    else:
        with ThreadPoolExecutor(max_workers=cfg.jobs) as pool:
            futures = {pool.submit(process_clip, c, out_dir, cfg, threads, config_hash): c for c in todo}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
    bar.close()
    return write_summary(out_dir, clips, statuses, skipped_inputs)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise CvdError("--ray needs Ray, which is not installed", hint="pip install 'cvd[ray]' (or pip install ray)")
    return ray


def _run_with_ray(ray, todo: list[Clip], out_dir: Path, cfg: BatchConfig, threads: int, config_hash: str, done) -> None:
    """One Ray task per clip, ``num_cpus=threads``; a local instance binds to 127.0.0.1 without a dashboard."""
    local = cfg.ray_address in ("", "local")
    if local:
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, _node_ip_address="127.0.0.1",
                 log_to_driver=False, configure_logging=False)
    else:
        ray.init(address=cfg.ray_address, log_to_driver=False, configure_logging=False)
    try:
        task = ray.remote(num_cpus=threads)(process_clip)
        pending = {task.remote(c, out_dir.resolve(), cfg, threads, config_hash): c for c in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            clip = pending.pop(ready[0])
            done(clip, ray.get(ready[0]))
    finally:
        ray.shutdown()
