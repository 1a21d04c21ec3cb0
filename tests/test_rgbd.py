"""Real RGB-D folders as ground truth: both layouts, unregistered depth, and the bad inputs a user
meets (missing depth or poses, sizes that differ, a wrong depth unit)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cvd.cli import main
from cvd.errors import CvdError
from cvd.geometry import quaternion_from_matrix
from cvd.metrics import evaluate
from cvd.rgbd import RgbdConfig, clip_windows, depth_in_color_camera, read_rgbd, select_frames, write_ground_truth

from tests.conftest import copy_result

SHARED_RGBD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_rgbd" / "7scenes_kitchen"


def _frames_layout(gt, root: Path, depth_scale: float = 1000.0) -> Path:
    """A rendered clip written as a 7-Scenes folder: JPEG colour, millimetre PNG depth, camera-to-world poses."""
    cams = gt.read_cameras()
    for sub in ("rgb", "depth", "pose"):
        (root / sub).mkdir(parents=True)
    for k, f in enumerate(cams.frames):
        stem = f"frame-{k:06d}"
        cv2.imwrite(str(root / "rgb" / f"{stem}.color.png"), cv2.cvtColor(gt.read_frame(f.name), cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"{stem}.depth.png"), np.round(gt.read_depth(f.name) * depth_scale).astype(np.uint16))
        np.savetxt(root / "pose" / f"{stem}.pose.txt", np.linalg.inv(f.cam_from_world))
    np.savetxt(root / "camera-intrinsics.txt", cams.frames[0].K)
    return root


def _tum_layout(gt, root: Path) -> Path:
    """The same clip in the TUM RGB-D layout (depth at 5000 per metre, quaternion poses, timestamps)."""
    cams = gt.read_cameras()
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb, depth, poses = [], [], []
    for k, f in enumerate(cams.frames):
        t = 1000.0 + k / 30
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), cv2.cvtColor(gt.read_frame(f.name), cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"{t + 0.004:.6f}.png"), np.round(gt.read_depth(f.name) * 5000).astype(np.uint16))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        T = np.linalg.inv(f.cam_from_world)
        w, x, y, z = quaternion_from_matrix(T[:3, :3])
        poses.append(f"{t - 0.003:.6f} {T[0, 3]} {T[1, 3]} {T[2, 3]} {x} {y} {z} {w}")
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", poses)):
        (root / name).write_text("# timestamp data\n" + "\n".join(lines) + "\n")
    return root


def _fx_fy_cx_cy(K) -> tuple[float, float, float, float]:
    return K[0, 0], K[1, 1], K[0, 2], K[1, 2]


@pytest.mark.parametrize("layout", ["frames", "tum"])
def test_an_rgbd_folder_reads_back_as_the_clip_it_was_written_from(room_clip, tmp_path, layout):
    root = (_frames_layout if layout == "frames" else _tum_layout)(room_clip, tmp_path / "rgbd")
    K = room_clip.read_cameras().frames[0].K
    cfg = RgbdConfig(color_intrinsics=_fx_fy_cx_cy(K)) if layout == "tum" else RgbdConfig()
    seq = read_rgbd(root, cfg)
    assert seq.layout == layout and len(seq) == 20 and seq.registered
    gt = write_ground_truth(seq, select_frames(len(seq), 2, 20, 3), tmp_path / "gt")
    cams, truth = gt.read_cameras(), room_clip.read_cameras()
    assert [f.source_index for f in cams.frames] == list(range(6)) and cams.units == "metric"
    for f, k in zip(cams.frames, range(2, 20, 3)):
        np.testing.assert_allclose(f.cam_from_world, truth.frames[k].cam_from_world, atol=1e-5)
        want = room_clip.read_depth(truth.frames[k].name)
        np.testing.assert_allclose(gt.read_depth(f.name), want, atol=1 / (1000 if layout == "frames" else 5000))
    # a prediction that is the true depth scaled by 3 scores perfectly against the RGB-D ground truth
    pred = copy_result(gt, tmp_path / "pred", depth_fn=lambda k, d: 3 * d)
    m = evaluate(pred.root, gt.root)
    assert m["depth"]["sequence"]["abs_rel"] < 1e-3 and m["consistency"]["mean"] < 2e-3


def test_unregistered_depth_is_resampled_along_the_colour_cameras_rays():
    K_d = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    K_c = np.array([[525.0, 0, 320], [0, 525, 240], [0, 0, 1]])
    depth = np.zeros((480, 640), np.float32)
    depth[200:280, 300:340] = 2.0  # a patch at the depth camera's centre
    out = depth_in_color_camera(depth, K_d, K_c, (640, 480))
    ys, xs = np.nonzero(out)
    # the colour camera sees the same rays 525/585 as far from the centre
    assert abs(xs.min() - (320 + (300 - 320) * 525 / 585)) <= 1 and abs(ys.max() - (240 + (279 - 240) * 525 / 585)) <= 1
    assert np.all(out[ys, xs] == 2.0)
    edge = depth_in_color_camera(np.ones((480, 640), np.float32), K_d, K_c, (640, 480))
    assert edge[240, 0] == 0 and edge[240, 320] == 1  # the wider colour view's border has no depth


def test_clip_windows_cover_the_sequence_without_overlap():
    assert clip_windows(700, 50, (1,)) == [(s, 1) for s in range(0, 651, 50)]
    assert clip_windows(700, 50, (2,)) == [(s, 2) for s in range(0, 601, 100)]
    assert clip_windows(700, 50, (1, 2), per_step=2) == [(0, 1), (650, 1), (0, 2), (600, 2)]
    with pytest.raises(CvdError, match="no clip of 50 frames"):
        clip_windows(40, 50, (1,))


def _error(root: Path, capsys, *extra: str) -> str:
    pred = root.parent / "pred_for_eval"
    code = main(["eval", str(pred), str(root), *extra])
    assert code == 2
    return capsys.readouterr().err


@pytest.fixture
def rgbd_folder(room_clip, tmp_path) -> Path:
    root = _frames_layout(room_clip, tmp_path / "rgbd")
    copy_result(room_clip, tmp_path / "pred_for_eval")
    return root


def test_eval_reads_an_rgbd_folder_directly(rgbd_folder, tmp_path, capsys):
    assert main(["eval", str(tmp_path / "pred_for_eval"), str(rgbd_folder), "--gt-frames", "0:20"]) == 0
    out = capsys.readouterr().out
    assert "frames evaluated        20" in out and "abs_rel" in out


def test_missing_depth_is_refused_with_the_frames_named(rgbd_folder, capsys):
    (rgbd_folder / "depth" / "frame-000004.depth.png").unlink()
    err = _error(rgbd_folder, capsys)
    assert "1 of 20 colour frames have no depth image (frame-000004)" in err and "hint:" in err


def test_fewer_poses_than_images_are_refused(rgbd_folder, capsys):
    for k in (17, 18, 19):
        (rgbd_folder / "pose" / f"frame-{k:06d}.pose.txt").unlink()
    assert "3 of 20 colour frames have no pose file (frame-000017, frame-000018, frame-000019)" in _error(rgbd_folder, capsys)


def test_colour_and_depth_of_different_sizes_need_the_colour_intrinsics(rgbd_folder, capsys):
    for p in (rgbd_folder / "depth").glob("*.png"):
        cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), (80, 48), interpolation=cv2.INTER_NEAREST))
    err = _error(rgbd_folder, capsys)
    assert "colour is 160x96, depth 80x48" in err and "--color-intrinsics" in err


def test_a_wrong_depth_unit_is_refused(rgbd_folder, capsys):
    # depth written in metres x 1 (an 8 m room reads 0.008 m as millimetres)
    err = _error(rgbd_folder, capsys, "--depth-scale", "1000000")
    assert "median depth is" in err and "--depth-scale" in err
    shutil.rmtree(rgbd_folder / "pose")
    assert "no pose file" in _error(rgbd_folder, capsys)


def test_the_real_kitchen_sequence_reads_with_its_colour_camera():
    if not SHARED_RGBD.is_dir():
        pytest.skip(f"{SHARED_RGBD} is absent (shared data folder not mounted)")
    seq = read_rgbd(SHARED_RGBD, RgbdConfig(color_intrinsics=(525, 525, 320, 240)))
    assert len(seq) == 700 and not seq.registered and seq.K_depth[0, 0] == 585
    depth = seq.read_depth(0)
    assert depth.shape == (480, 640) and 1.0 < np.median(depth[depth > 0]) < 2.5
    assert depth[:, :20].max() == 0  # beyond the depth camera's narrower view
