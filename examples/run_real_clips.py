"""Run the pipeline on every real clip in ../shared/data/real and report how each ends.

    python examples/run_real_clips.py --out runs/real                    # the whole pipeline
    python examples/run_real_clips.py --out runs/real --stop-after flow  # preprocessing only

A clip must either finish or stop with a clear one-line message: exit code 3 when structure
from motion cannot explain it, 2 when the input is not a clip (e.g. frames of different sizes).
A crash (any other code, or a Python traceback) or a hang (--timeout) is a failure.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def clips(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.suffix.lower() in {".mp4", ".mov"} or p.is_dir())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--real", type=Path, default=REAL, help="folder of real clips (default: ../shared/data/real)")
    ap.add_argument("--out", type=Path, default=Path("runs/real"), help="one result folder per clip goes here")
    ap.add_argument("--stop-after", default=None, help="last stage (default: all)")
    # the slowest clip alone takes about 455 s on 2 cores (dolphins.mp4, 2026-12-17); boat_pan.mp4
    # ran past 900 s while another fine-tuning job shared the cores
    ap.add_argument("--timeout", type=float, default=1800, help="seconds before a clip counts as hung (default 1800)")
    args = ap.parse_args()
    if not args.timeout > 0:
        ap.error(f"--timeout must be a positive number of seconds, got {args.timeout:g}")
    if not args.real.is_dir():
        print(f"no real clips at {args.real}")
        return 2
    bad = 0
    for clip in clips(args.real):
        t0 = time.time()
        cmd = [sys.executable, "-m", "cvd.cli", "process", str(clip), "--out", str(args.out / clip.stem),
               "--overwrite", "--quiet"] + (["--stop-after", args.stop_after] if args.stop_after else [])
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
            code, err = p.returncode, p.stderr
        except subprocess.TimeoutExpired:
            code, err = "timeout", ""
        lines = [line for line in err.splitlines() if line.startswith(("cvd:", "hint:"))]
        if code == 0:
            lines = [line.strip() for line in p.stdout.splitlines() if line.strip().startswith(("frames", "loss"))]
        # COLMAP may log to stderr before cvd's own one-line message
        ok = code == 0 or (code in (2, 3) and any(line.startswith("cvd: error:") for line in err.splitlines())
                           and "Traceback" not in err)
        bad += not ok
        print(f"{clip.name:18s} exit {code}  {time.time() - t0:6.1f} s  {'ok' if ok else 'FAILED'}  {' | '.join(lines)}",
              flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
