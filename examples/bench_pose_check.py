"""What the check of the SfM map costs against a finished run: the flow's distance to the epipolar
lines of both directions of every pair, its share of the consistent vectors (the per-frame pose
confidence), and the path-break test over the camera path.

    python examples/bench_pose_check.py runs/clip

Prints the seconds of each part and their share of the run's end-to-end time (report.json). The
epipolar distance also masks the flow, so its time is an upper bound on what the check adds.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from cvd.device import cpu_instruction_set
from cvd.flow import FlowStore, epipolar_distance, frame_agreement
from cvd.sfm import Reconstruction, path_breaks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a complete cvd process output folder")
    args = parser.parse_args()
    if not (args.run / "report.json").is_file() or not (args.run / "work" / "flow" / "index.json").is_file():
        parser.error(f"{args.run} is not a finished cvd process folder with its work/ (report.json, work/flow)")
    report = json.loads((args.run / "report.json").read_text())
    rec = Reconstruction.load(args.run / "work" / "sfm")
    store = FlowStore(args.run / "work" / "flow")
    cams = rec.cameras.frames
    distance_s, agreement = 0.0, []
    for i, j in store.pairs:
        pair = store.load(i, j)
        t0 = time.perf_counter()
        shares = []
        for f, m, a, b in ((pair.flow_ij, pair.mask_ij, cams[i], cams[j]), (pair.flow_ji, pair.mask_ji, cams[j], cams[i])):
            d = epipolar_distance(f, a.K, b.K, b.cam_from_world @ np.linalg.inv(a.cam_from_world))
            shares.append(None if d is None else float((d[m] < 2.0).mean()) if m.any() else None)
        agreement.append(tuple(shares))
        distance_s += time.perf_counter() - t0
    t0 = time.perf_counter()
    frame_agreement(store.pairs, agreement, len(cams))
    path_breaks([f.cam_from_world for f in cams], [f.source_index for f in cams], 6.0)
    rest_s = time.perf_counter() - t0
    total = report["total_seconds"]
    print(f"{args.run}: {len(cams)} frames, {len(store.pairs)} pairs, {cpu_instruction_set()}, float32 flow")
    print(f"  epipolar distance, both directions of every pair: {distance_s:.2f} s")
    print(f"  pose confidence per frame and path breaks:        {rest_s:.4f} s")
    print(f"  together {distance_s + rest_s:.2f} s of the run's {total:.1f} s end to end "
          f"({100 * (distance_s + rest_s) / total:.2f} %)")


if __name__ == "__main__":
    main()
