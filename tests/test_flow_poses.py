"""Poses from dense flow (``sfm.poses`` "flow" / "auto"): the refinement on exact correspondences, and
the whole fallback on rendered clips with the real prior, flow and COLMAP."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from cvd import flow_poses
from cvd.flow import FlowConfig
from cvd.geometry import fov_intrinsics
from cvd.metrics import pose_metrics
from cvd.prior import load_prior, predict_depth
from cvd.result import ResultFolder, read_image
from cvd.synth import SynthConfig, render_clip
from cvd.synth.camera import rotation
from tests.helpers import render_rotation_only

SIZE = (192, 128)


def _exact_matches(poses: np.ndarray, depth: np.ndarray, K: np.ndarray, pairs) -> list[flow_poses.Matches]:
    """Both directions of each pair: every sample-grid pixel moved by the true depth (N, H, W) and poses."""
    u, v = flow_poses.sample_grid(SIZE)
    out = []
    for a, b in pairs:
        for i, j in ((a, b), (b, a)):
            z = depth[i][v, u]
            cam = (np.c_[u, v, np.ones(len(u))] @ np.linalg.inv(K).T) * z[:, None]
            j_from_i = poses[j] @ np.linalg.inv(poses[i])
            p = (cam @ j_from_i[:3, :3].T + j_from_i[:3, 3]) @ K.T
            out.append(flow_poses.Matches(i, j, np.arange(len(u)), np.c_[u, v].astype(float), p[:, :2] / p[:, 2:]))
    return out


def _scene(translate: bool, n: int = 6):
    """Poses of a camera moving sideways (or only turning) past a slanted wall, its depth and K."""
    K = fov_intrinsics(SIZE, 60)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        poses[k, :3, :3] = rotation(np.array([0.01 * k, -0.02 * k, 0.005 * k]))
        poses[k, :3, 3] = poses[k, :3, :3] @ -np.array([0.04 * k, 0.01 * k, 0]) if translate else 0
    x = np.linspace(-1, 1, SIZE[0])
    depth = np.tile(1.0 + 0.3 * x + 0.1 * np.linspace(-1, 1, SIZE[1])[:, None], (n, 1, 1))
    return poses, depth, K


def test_bundle_adjustment_recovers_poses_and_focal_from_exact_correspondences():
    poses, depth, K = _scene(translate=True)
    matches = _exact_matches(poses, depth, K, flow_poses.hierarchical_pairs(len(poses), flow_poses.MAX_GAP))
    prior = depth * (1 + 0.1 * np.sin(np.arange(SIZE[0]) / 7))  # a prior 10 % off in a pattern
    K_guess = K.copy()
    K_guess[:2, :2] *= 1.05
    start, placed = flow_poses.chain_poses(list(prior), K_guess, matches)
    assert all(placed)
    u, v = flow_poses.sample_grid(SIZE)
    got = flow_poses.bundle_adjust(start, prior[:, v, u], K_guess, matches, SIZE, fit_focal=True)
    m = pose_metrics(got.cam_from_world, poses)
    assert m["rotation_error_deg_median"] < 0.05 and m["ate_percent"] < 1.0, m
    assert abs(got.K[0, 0] / K[0, 0] - 1) < 0.02 and got.residual_px < 0.05
    assert flow_poses.translation_parallax(got) > 3 * flow_poses.MIN_PARALLAX_PX


def test_a_turning_camera_is_explained_by_its_rotations_alone():
    poses, depth, K = _scene(translate=False)
    matches = _exact_matches(poses, depth, K, flow_poses.hierarchical_pairs(len(poses), flow_poses.MAX_GAP))
    turned, residual = flow_poses.rotation_only(matches, K, len(poses))
    assert pose_metrics(turned, poses)["rotation_error_deg_median"] < 0.01 and residual < 0.01
    start, _ = flow_poses.chain_poses(list(depth * 0.7), K, matches)
    u, v = flow_poses.sample_grid(SIZE)
    adjusted = flow_poses.bundle_adjust(start, depth[:, v, u] * 0.7, K, matches, SIZE, fit_focal=False)
    assert flow_poses.translation_parallax(adjusted) < 0.1 * flow_poses.MIN_PARALLAX_PX


def test_lifted_points_sit_at_their_depth_and_are_seen_by_the_frames_the_flow_reaches():
    poses, depth, K = _scene(translate=True, n=3)
    matches = _exact_matches(poses, depth, K, [(0, 1), (1, 2)])
    u, v = flow_poses.sample_grid(SIZE)
    xyz, obs_frame, obs_point, obs_uv = flow_poses.lifted_points(poses, K, depth[:, v, u], matches, SIZE)
    assert len(xyz) == 3 * len(u)  # every grid pixel of every frame has a match
    assert [int((obs_frame == k).sum()) for k in range(3)] == [2 * len(u), 3 * len(u), 2 * len(u)]
    residual = flow_poses.observation_residuals(K, poses, xyz, obs_frame, obs_point, obs_uv)
    assert residual.max() < 1e-6  # exact matches: every observation is where its point projects


@pytest.fixture(scope="module")
def prior_model():
    return load_prior()[0]


def _estimate(frames_dir, K, model):
    images = [read_image(p) for p in sorted(frames_dir.glob("*.png"))]
    depth = [np.asarray(d, np.float64) for d in predict_depth(model, images)]
    return flow_poses.estimate(flow_poses.flow_matches(images, FlowConfig()), depth, K, fit_focal=False)


def test_a_rendered_walk_gets_poses_with_translation(tmp_path, prior_model):
    gt = render_clip(SynthConfig(scene="room", frames=12, width=240, height=136, seed=93), tmp_path / "gt", progress=False)
    cams = gt.read_cameras()
    got, figures = _estimate(gt.frames_dir, cams.frames[0].K, prior_model)
    assert not figures["rotation_only"]
    m = pose_metrics(got.cam_from_world, np.stack([f.cam_from_world for f in cams.frames]))
    assert m["ate_percent"] < 3.0 and m["rotation_error_deg_median"] < 1.0, m


def test_a_rendered_pan_is_found_rotation_only(tmp_path, prior_model):
    frames = render_rotation_only(tmp_path / "pan")
    got, figures = _estimate(frames, fov_intrinsics((240, 136), 62), prior_model)
    assert figures["rotation_only"], figures
    assert np.abs(got.cam_from_world[:, :3, 3]).max() == 0
    turned = np.degrees(np.arccos((np.trace(got.cam_from_world[-1, :3, :3]) - 1) / 2))
    assert abs(turned - 20) < 1.0  # the pan turns 20 degrees


def test_auto_poses_take_over_where_colmap_refuses_a_pan(tmp_path):
    frames = render_rotation_only(tmp_path / "pan")
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "cvd.cli", "process", str(frames), "--out", str(out), "--poses", "auto",
                        "--stop-after", "sfm", "--quiet"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    sfm = json.loads((out / "report.json").read_text())["stages"]["sfm"]
    assert sfm["poses"] == "flow" and "rotation" in sfm["colmap_failure"]
    assert sfm["flow_poses"]["rotation_only"] and sfm["registered"] == 12
    assert len(ResultFolder(out).read_cameras().frames) == 12
    assert "from the optical flow (COLMAP failed" in p.stdout and "the camera only turns" in p.stdout


@pytest.mark.parametrize("clip, args, cause", [
    ("pan", ["--poses", "flow", "--intrinsics", "100,100,900,20"], "do not fit"),
    ("pan", ["--set", "sfm.poses=sideways"], "unknown poses source"),
    ("two frames", ["--poses", "flow"], "only 2 usable frame(s)"),
    ("one repeated frame", ["--poses", "flow"], "only 1 usable frame(s)"),
])
def test_bad_input_for_poses_from_flow_exits_2(tmp_path, clip, args, cause):
    frames = render_rotation_only(tmp_path / "pan", n=8)
    if clip != "pan":
        for k, path in enumerate(sorted(frames.glob("*.png"))):
            if clip == "two frames" and k >= 2:
                path.unlink()
            elif clip == "one repeated frame" and k > 0:
                shutil.copyfile(frames / "000000.png", path)
    p = subprocess.run([sys.executable, "-m", "cvd.cli", "process", str(frames), "--out", str(tmp_path / "out"),
                        *args, "--quiet"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and cause in p.stderr, p.stderr
    assert "hint:" in p.stderr and not (tmp_path / "out" / "report.json").exists()
