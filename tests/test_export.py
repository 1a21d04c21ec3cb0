"""``cvd export``: point-cloud formats, per-frame clouds, frame ranges, TSDF meshes against the true geometry."""

import numpy as np
import open3d as o3d
import pytest

from cvd.cli import main
from cvd.export import ExportConfig, GeometryExport, export_geometry
from cvd.result import ResultFolder
from cvd.synth import SynthConfig, build_scene, render_clip
from cvd.synth.render import Renderer

ORBIT_SEED = 21


@pytest.fixture(scope="module")
def orbit(tmp_path_factory) -> ResultFolder:
    """A rendered orbit clip: exact depth and cameras, in the result format."""
    return render_clip(SynthConfig(scene="orbit", frames=12, width=320, height=180, seed=ORBIT_SEED),
                       tmp_path_factory.mktemp("export") / "orbit", progress=False)


def test_tsdf_mesh_matches_the_true_geometry(orbit, tmp_path):
    path = tmp_path / "mesh.ply"
    export_geometry(orbit.root, GeometryExport(format="mesh", out=path), ExportConfig())
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert len(mesh.triangles) > 5000 and mesh.has_vertex_colors()
    vertices = np.asarray(mesh.vertices)
    distance = Renderer(build_scene("orbit", ORBIT_SEED), threads=1).distance_to_surface(vertices)
    median_depth = float(np.median(np.stack([orbit.read_depth(f.name) for f in orbit.read_cameras().frames])))
    voxel = median_depth / 128
    print(f"mesh: {len(vertices)} vertices, mean surface distance {distance.mean():.4f} "
          f"({distance.mean() / voxel:.2f} voxels), 95th percentile {np.percentile(distance, 95):.4f}")
    assert distance.mean() < 0.5 * voxel and np.percentile(distance, 95) < 1.5 * voxel
    # a depth map 10 % too far fuses a surface that is clearly off
    bad = ResultFolder(tmp_path / "bad")
    bad.write_cameras(orbit.read_cameras())
    for f in orbit.read_cameras().frames:
        bad.write_frame(f.name, orbit.read_frame(f.name))
        bad.write_depth(f.name, 1.1 * orbit.read_depth(f.name))
    export_geometry(bad.root, GeometryExport(format="mesh", out=tmp_path / "bad.ply"), ExportConfig())
    off = Renderer(build_scene("orbit", ORBIT_SEED), threads=1).distance_to_surface(
        np.asarray(o3d.io.read_triangle_mesh(str(tmp_path / "bad.ply")).vertices))
    assert off.mean() > 4 * distance.mean()


@pytest.mark.parametrize("fmt", ["ply", "pcd", "xyz"])
def test_point_cloud_formats(orbit, tmp_path, fmt):
    path = tmp_path / f"cloud.{fmt}"
    assert main(["export", str(orbit.root), "--format", fmt, "--out", str(path), "--frames", "0:4"]) == 0
    cloud = o3d.io.read_point_cloud(str(path))
    assert len(cloud.points) > 1000
    # points lie on the true surfaces (within a few voxels of 1/256 of the median depth)
    distance = Renderer(build_scene("orbit", ORBIT_SEED), threads=1).distance_to_surface(np.asarray(cloud.points))
    assert np.median(distance) < 0.01


def test_per_frame_clouds_and_normals(orbit, tmp_path):
    written = export_geometry(orbit.root, GeometryExport(format="ply", out=tmp_path / "frames", per_frame=True,
                                                         frames=(2, 5), normals=True), ExportConfig())
    assert [p.name for p in written] == [f"{f.name}.ply" for f in orbit.read_cameras().frames[2:5]]
    cloud = o3d.io.read_point_cloud(str(written[0]))
    assert cloud.has_normals() and len(cloud.points) > 500


def test_export_errors(orbit, tmp_path, capsys):
    assert main(["export", str(tmp_path / "nothing")]) == 2
    assert "result folder not found" in capsys.readouterr().err
    assert main(["export", str(orbit.root), "--frames", "50:60"]) == 2
    assert "selects none" in capsys.readouterr().err
    assert main(["export", str(orbit.root), "--format", "mesh", "--out", str(tmp_path / "m.stl")]) == 2
    assert ".ply or .obj" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["export", str(orbit.root), "--frames", "abc"])
    assert exit_info.value.code == 2 and "START:STOP" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.ply"))
