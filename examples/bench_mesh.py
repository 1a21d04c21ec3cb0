"""Accuracy of ``cvd export --format mesh``: the TSDF mesh of a result against the rendered geometry.

    python examples/bench_mesh.py runs/bench_process/orbit_502_60f/default \
        --gt runs/bench_process/orbit_502_60f/gt --scene orbit --seed 502

The result's cameras are aligned to the ground-truth cameras by a similarity transform (Umeyama
on the camera centres: the result is in SfM units), the mesh is moved with it, and every vertex's
distance to the nearest surface of the scene (re-built from its kind and seed) is measured. With
``--gt`` only (no result) the mesh is fused from the exact depth, which isolates the fusion's own
error. Prints vertices, mean / median / 95th-percentile distance and the distance in TSDF voxels.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from cvd.export import ExportConfig, GeometryExport, export_geometry
from cvd.metrics import camera_centres, umeyama
from cvd.result import ResultFolder
from cvd.synth import build_scene
from cvd.synth.render import Renderer


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("result", type=Path, nargs="?", default=None, help="result folder (default: the --gt folder)")
    ap.add_argument("--gt", type=Path, required=True, help="ground-truth folder written by cvd synth")
    ap.add_argument("--scene", required=True, choices=["room", "orbit", "street"])
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_mesh/mesh.ply"))
    ap.add_argument("--preview", type=Path, default=None, help="also render the mesh to this PNG")
    args = ap.parse_args()
    import open3d as o3d

    source = ResultFolder(args.result or args.gt).require()
    t0 = time.perf_counter()
    export_geometry(source.root, GeometryExport(format="mesh", out=args.out, preview=args.preview), ExportConfig())
    seconds = time.perf_counter() - t0
    mesh = o3d.io.read_triangle_mesh(str(args.out))
    vertices = np.asarray(mesh.vertices)
    gt = ResultFolder(args.gt).require()
    by_index = {f.source_index: f for f in gt.read_cameras().frames}
    pred_frames = [f for f in source.read_cameras().frames if f.source_index in by_index]
    P = np.stack([f.cam_from_world for f in pred_frames])
    G = np.stack([by_index[f.source_index].cam_from_world for f in pred_frames])
    s, R, t = umeyama(camera_centres(P), camera_centres(G))
    aligned = s * vertices @ R.T + t
    distance = Renderer(build_scene(args.scene, args.seed), threads=0).distance_to_surface(aligned)
    median_depth = float(np.median(np.concatenate([gt.read_depth(f.name).ravel() for f in gt.read_cameras().frames])))
    voxel = median_depth / 128
    print(f"{args.result or args.gt}: {len(vertices)} vertices, {len(mesh.triangles)} triangles in {seconds:.1f} s; "
          f"surface distance mean {distance.mean():.4f}, median {np.median(distance):.4f}, "
          f"95th percentile {np.percentile(distance, 95):.4f} (scene units; {distance.mean() / voxel:.2f} "
          f"TSDF voxels of {voxel:.4f} at the true scale)")


if __name__ == "__main__":
    main()
