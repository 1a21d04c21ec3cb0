"""A 5-minute 4K clip end to end: that it completes, its wall time and its peak memory per stage.

    python examples/bench_4k_clip.py --frames ../shared/data/real_rgbd/7scenes_kitchen/rgb --out runs/bench_4k

Builds OUT/clip.mp4 (reused when present) from a folder of frames: each frame centre-cropped to
16:9 and scaled to ``--size``, played forwards and backwards until ``--minutes`` are filled (H.264,
x264 ultrafast, CRF 26), then runs ``cvd process`` on it with the default settings in its own
subprocess and prints the report's per-stage seconds and peak memory, and the depth maps written.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2  # noqa: F401  (cvd's import order: cv2 before pycolmap, see cvd/__init__.py)
import av
import numpy as np

from cvd.result import ResultFolder


def ping_pong(count: int, length: int) -> list[int]:
    """``length`` indices into ``count`` frames, forwards then backwards, turning points shown once."""
    cycle = list(range(count)) + list(range(count - 2, 0, -1))
    return [cycle[i % len(cycle)] for i in range(length)]


def write_clip(frames: list[Path], path: Path, size: tuple[int, int], fps: int, seconds: float) -> None:
    w, h = size
    tmp = path.with_suffix(".part.mp4")
    with av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=fps, options={"preset": "ultrafast", "crf": "26"})
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        order = ping_pong(len(frames), round(seconds * fps))
        for n, i in enumerate(order):
            bgr = cv2.imread(str(frames[i]))
            fh, fw = bgr.shape[:2]
            ch = min(fh, round(fw * h / w))  # centre crop to the output's aspect
            crop = bgr[(fh - ch) // 2:(fh - ch) // 2 + ch]
            rgb = cv2.cvtColor(cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR), cv2.COLOR_BGR2RGB)
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")))
            if n % 900 == 0:
                print(f"encoded {n}/{len(order)} frames", flush=True)
        container.mux(stream.encode(None))
    tmp.replace(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=Path, required=True, help="folder of frames (sorted by name)")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_4k"))
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--size", default="3840x2160")
    ap.add_argument("--fps", type=int, default=30)
    args = ap.parse_args()
    clip = args.out / "clip.mp4"
    if not clip.is_file():
        frames = sorted(p for p in args.frames.iterdir()
                        if p.suffix.lower() in (".png", ".jpg", ".jpeg")) if args.frames.is_dir() else []
        if not frames:
            ap.error(f"{args.frames} is not a folder of .png/.jpg frames")
        args.out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        write_clip(frames, clip, tuple(int(v) for v in args.size.split("x")), args.fps, args.minutes * 60)
        print(f"wrote {clip} ({clip.stat().st_size / 2**20:.0f} MiB) in {time.perf_counter() - t0:.0f} s")
    run = args.out / "run"
    if not ResultFolder(run).is_complete():
        subprocess.run([sys.executable, "-m", "cvd", "process", str(clip), "--out", str(run), "--resume", "--quiet"],
                       check=True)
    report = json.loads((run / "report.json").read_text())
    print(f"machine: {report.get('machine')}")
    print(f"status {report['status']}, {len(list((run / 'depth').glob('*.npy')))} depth maps, "
          f"depth.mp4 {'written' if (run / 'depth.mp4').is_file() else 'missing'}, "
          f"end to end {report['total_seconds']:.0f} s")
    for stage, seconds in report["seconds"].items():
        print(f"  {stage:10s} {seconds:8.0f} s  peak {report['peak_rss_mb'].get(stage, float('nan')):6.0f} MB")


if __name__ == "__main__":
    main()
