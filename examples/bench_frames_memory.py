"""Peak memory of the frames stage on a long 1080p clip (frames are streamed, never all in RAM).

    python examples/bench_frames_memory.py --frames 300 --out runs/bench_frames

Writes a 1920x1080 mp4v clip of a textured pattern sliding across the view, then runs
``cvd process CLIP --stop-after frames`` in a subprocess and prints its time and peak resident
memory (from report.json). A 300-frame clip decoded into RAM would need 1.9 GB.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_frames"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    clip = args.out / "long_1080p.mp4"
    if not clip.is_file():
        rng = np.random.default_rng(0)
        base = cv2.resize(rng.integers(0, 255, (270, 960 + 2 * args.frames, 3), dtype=np.uint8), None, fx=4, fy=4,
                          interpolation=cv2.INTER_NEAREST)
        vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 30, (1920, 1080))
        for k in range(args.frames):
            vw.write(np.ascontiguousarray(base[:, 8 * k:8 * k + 1920]))
        vw.release()
    out = args.out / "result"
    subprocess.run([sys.executable, "-m", "cvd.cli", "process", str(clip), "--out", str(out), "--stop-after", "frames",
                    "--overwrite", "--quiet"], check=True)
    report = json.loads((out / "report.json").read_text())
    print(f"{report['stages']['frames']['frames']} frames of 1920x1080: frames stage {report['seconds']['frames']:.1f} s, "
          f"peak resident memory {report['peak_rss_mb']['frames']:.0f} MB")


if __name__ == "__main__":
    main()
