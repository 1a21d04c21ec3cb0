"""Render a result's ``pointcloud.ply`` to a PNG with Open3D's offscreen renderer (CPU).

    python examples/render_point_cloud.py runs/example --out runs/example/pointcloud.png

The virtual camera sits behind, above and to the right of the clip's middle camera, looking along its optical
axis, so the cloud is seen from a little outside the recorded path. Needs the Debian packages
libvulkan1 mesa-vulkan-drivers libegl1 libgl1 (see the README's set-up).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.visualization.rendering as rendering

from cvd.result import ResultFolder


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("result", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="PNG path (default: RESULT/pointcloud.png)")
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--back", type=float, default=0.6, help="how far behind the camera, in median depths")
    ap.add_argument("--side", type=float, default=0.5, help="how far to its right, in median depths")
    args = ap.parse_args()
    res = ResultFolder(args.result).require()
    cloud = o3d.io.read_point_cloud(str(res.root / "pointcloud.ply"))
    cams = res.read_cameras()
    cam = cams.frames[len(cams.frames) // 2]
    R, t = cam.cam_from_world[:3, :3], cam.cam_from_world[:3, 3]
    centre = -R.T @ t
    forward, down, right = R.T @ np.array([0, 0, 1.0]), R.T @ np.array([0, 1.0, 0]), R.T @ np.array([1.0, 0, 0])
    depth = float(np.median(res.read_depth(cam.name)))
    eye = centre - args.back * depth * forward - 0.3 * depth * down + args.side * depth * right
    w, h = (int(v) for v in args.size.split("x"))
    renderer = rendering.OffscreenRenderer(w, h)
    material = rendering.MaterialRecord()
    material.shader = "defaultUnlit"
    material.point_size = 2.0
    renderer.scene.set_background([1, 1, 1, 1])
    renderer.scene.add_geometry("cloud", cloud, material)
    fov = float(np.degrees(2 * np.arctan(cams.height / (2 * cam.K[1, 1]))))
    renderer.setup_camera(fov * 1.2, (centre + depth * forward).astype(np.float32), eye.astype(np.float32),
                          (-down).astype(np.float32))
    out = args.out or res.root / "pointcloud.png"
    o3d.io.write_image(str(out), renderer.render_to_image())
    print(f"wrote {out} ({len(cloud.points)} points)")


if __name__ == "__main__":
    main()
