"""Frames between keyframes: their keyframes, their poses by PnP on the flow, and a long clip end to end."""

import cv2
import numpy as np
import pytest

from cvd.inbetween import InbetweenConfig, bracketing_keyframes, pnp_pose
from cvd.metrics import evaluate
from cvd.pipeline import apply_settings, load_preset, process
from cvd.result import ResultFolder
from cvd.synth import SynthConfig, render_clip


def test_bracketing_keyframes():
    times = [0.0, 1.0, 3.0]
    assert bracketing_keyframes(times, 0.5) == (0, 1, 0.5)
    assert bracketing_keyframes(times, 2.5) == (1, 2, 0.75)
    assert bracketing_keyframes(times, 1.0) == (1, 1, 0.0)
    assert bracketing_keyframes(times, -1.0) == (0, 0, 0.0)  # before the first keyframe: that one alone
    assert bracketing_keyframes(times, 4.0) == (2, 2, 0.0)


def _plane_and_flow(R_vec, t, W=192, H=108):
    """A keyframe at the origin seeing a tilted, bumpy surface; the flow to a camera at (R, t)."""
    K = np.array([[160.0, 0, (W - 1) / 2], [0, 160.0, (H - 1) / 2], [0, 0, 1]])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = 3.0 + 0.01 * u + 0.3 * np.sin(v / 9.0)
    X = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = cv2.Rodrigues(np.asarray(R_vec, float))[0], t
    Y = X @ pose[:3, :3].T + pose[:3, 3]
    seen = Y @ K.T
    flow = seen[..., :2] / seen[..., 2:] - np.stack([u, v], -1)
    return depth.astype(np.float32), K, pose, flow.astype(np.float32)


def _pose_error(a, b):
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1))), np.linalg.norm(a[:3, 3] - b[:3, 3])


def test_pnp_recovers_the_pose_through_outliers():
    depth, K, truth, flow = _plane_and_flow([0.01, -0.03, 0.005], [0.08, -0.02, 0.03])
    rng = np.random.default_rng(1)
    wrong = rng.random(depth.shape) < 0.3  # 30 % of the flow is garbage
    flow[wrong] += rng.normal(0, 20, (int(wrong.sum()), 2)).astype(np.float32)
    valid = np.ones(depth.shape, bool)
    pose, share = pnp_pose(depth, K, np.eye(4), flow, valid, np.eye(4), InbetweenConfig())
    rot, trans = _pose_error(pose, truth)
    assert rot < 0.02 and trans < 1e-3
    assert 0.65 < share < 0.75
    # mostly garbage: refused, so the caller keeps the interpolated pose
    flow[rng.random(depth.shape) < 0.8] += 30
    assert pnp_pose(depth, K, np.eye(4), flow, valid, np.eye(4), InbetweenConfig())[0] is None


@pytest.fixture(scope="module")
def long_clip(tmp_path_factory):
    """36 rendered frames of which 9 are keyframes, through the whole pipeline."""
    root = tmp_path_factory.mktemp("long")
    gt = render_clip(SynthConfig(scene="room", frames=36, width=320, height=180, seed=77), root / "gt", progress=False)
    settings = {"frames": {"long_clip_frames": 9},
                "finetune": {"warm_start_steps": 120, "epochs": 2, "resolution": 0.5}, "threads": 2}
    config = apply_settings(load_preset("default"), settings, "test")
    return gt, process(gt.frames_dir, root / "out", config, progress=False)


def test_every_frame_gets_depth_and_a_pose(long_clip):
    gt, result = long_clip
    out = ResultFolder(result.out)
    cams = out.read_cameras()
    assert [f.source_index for f in cams.frames] == list(range(36))
    assert sum(f.keyframe for f in cams.frames) == 9
    assert result.report["stages"]["inbetween"]["frames"] == 27
    assert result.report["stages"]["inbetween"]["registered"] >= 25  # placed by PnP, not interpolated
    for f in cams.frames:
        assert out.read_depth(f.name).shape == (cams.height, cams.width)
        assert (out.frames_dir / f"{f.name}.png").is_file()
    video = cv2.VideoCapture(str(out.root / "depth.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 36
    metrics = evaluate(out.root, gt.root)
    key, between = metrics["by_kind"]["keyframes"], metrics["by_kind"]["inbetween"]
    assert between["abs_rel"] <= 1.15 * key["abs_rel"] + 0.005
    assert between["consistency"] <= 1.15 * key["consistency"] + 0.002
    assert metrics["poses"]["rotation_error_deg_mean"] < 0.5
