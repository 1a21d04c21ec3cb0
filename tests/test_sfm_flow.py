import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from cvd.errors import CvdError
from cvd.metrics import flow_metrics, flows_with_truth, pose_metrics
from cvd.pipeline import ProcessConfig, process
from cvd.result import ResultFolder
from cvd.sfm import (distortion_shift_px, fill_unregistered, off_the_longest_piece, path_breaks, plausible_distortion,
                     pose_outliers)
from cvd.synth import SynthConfig, render_clip
from cvd.synth.camera import distort_radial
from cvd.synth.scenes import Scene, SceneObject, quad
from cvd.synth.textures import make_texture, mip_pyramid
from tests.helpers import render_rotation_only, rendered_pair_with_true_flow


@pytest.fixture(scope="module")
def room_run(tmp_path_factory):
    """24 rendered frames through frames -> sfm -> pairs -> flow."""
    root = tmp_path_factory.mktemp("sfm")
    gt = render_clip(SynthConfig(scene="room", frames=24, width=320, height=180, seed=101), root / "gt", progress=False)
    result = process(gt.frames_dir, root / "out", stop_after="flow", progress=False)
    return gt, result


def _poses(gt, out):
    by_index = {f.source_index: f.cam_from_world for f in gt.read_cameras().frames}
    cams = ResultFolder(out).read_cameras()
    return np.stack([f.cam_from_world for f in cams.frames]), np.stack([by_index[f.source_index] for f in cams.frames])


def _assert_accurate_poses(gt, out):
    m = pose_metrics(*_poses(gt, out))
    assert m["rotation_error_deg_median"] < 0.5
    assert m["ate_percent"] < 1.0


def _assert_same_map(run_a, run_b):
    """The same frames registered with the same poses and intrinsics, not the same bits.

    Threads change the last digits (matching and verification keep all of them, and so does the
    global bundle adjustment): CI saw a focal length 0.0066 px (2e-5) off, and incremental-mapper
    poses 9e-6 apart; on 2026-12-20 a fresh machine's CI run gave a focal length 0.086 px (2.8e-4)
    off with the poses within 1e-3, so the focal length may differ by 0.1 %; on a later run there
    the poses differed by 1.4e-3, so they may differ by 5e-3 (pose entries; translations in
    units of the median scene depth). A different map, as before seeding, moved poses by 0.077.
    """
    first, second = (ResultFolder(r.out).read_cameras() for r in (run_a, run_b))
    assert [(f.name, f.registered) for f in second.frames] == [(f.name, f.registered) for f in first.frames]
    assert np.abs(np.stack(second.poses()) - np.stack(first.poses())).max() < 5e-3
    assert np.allclose([f.K for f in second.frames], [f.K for f in first.frames], rtol=1e-3)


def test_poses_are_accurate(room_run):
    gt, result = room_run
    assert result.report["stages"]["sfm"]["registered"] == 24
    _assert_accurate_poses(gt, result.out)
    focal = result.report["stages"]["sfm"]["focal"]
    true_f = gt.read_cameras().frames[0].K[0, 0]
    assert focal["determined"] and focal["source"] == "sfm" and focal["parallax_deg"] > 6
    assert abs(focal["px"] / true_f - 1) < 0.02


@pytest.mark.parametrize("weak_focal", ["fov", "keep"])
def test_a_focal_length_the_clip_does_not_determine_is_flagged_and_replaced_by_the_fov_guess(room_run, tmp_path,
                                                                                              weak_focal):
    """A parallax floor above the clip's: the focal length counts as weak; "fov" maps again with the
    field-of-view guess held fixed, "keep" keeps SfM's; the summary says which."""
    from cvd.cli import summary_text
    from cvd.sfm import SfmConfig

    gt, first = room_run
    cfg = ProcessConfig(sfm=SfmConfig(min_focal_parallax=90.0, weak_focal=weak_focal, initial_fov=70.0))
    result = process(gt.frames_dir, tmp_path / "out", cfg, stop_after="sfm", progress=False)
    focal = result.report["stages"]["sfm"]["focal"]
    assert not focal["determined"] and focal["sfm_px"] == pytest.approx(first.report["stages"]["sfm"]["focal"]["px"], rel=1e-3)
    K = ResultFolder(result.out).read_cameras().frames[0].K
    guess = 0.5 * 320 / np.tan(np.radians(35))
    if weak_focal == "fov":
        assert focal["source"] == "field of view" and focal["px"] == pytest.approx(guess)
        assert K[0, 0] * 320 / ResultFolder(result.out).read_cameras().width == pytest.approx(guess, rel=1e-6)
        assert any(k.endswith("/fixed") for k in result.report["stages"]["sfm"]["mappers_tried"])
    else:
        assert focal["source"] == "sfm" and focal["px"] == focal["sfm_px"]
    text = summary_text(result.report, result.out)
    assert "does not pin down the focal length" in text and "--intrinsics" in text
    assert ("field-of-view guess" in text) == (weak_focal == "fov")


def test_sequential_matching_gives_accurate_poses(room_run, tmp_path):
    gt, _ = room_run
    cfg = ProcessConfig()
    cfg.sfm.matching, cfg.sfm.overlap = "sequential", 5  # a window of 5 on the 24 frames
    result = process(gt.frames_dir, tmp_path / "out", cfg, stop_after="sfm", progress=False)
    assert result.report["stages"]["sfm"]["registered"] == 24
    _assert_accurate_poses(gt, result.out)


def test_the_incremental_mapper_gives_accurate_poses_and_the_same_map_twice(room_run, tmp_path):
    gt, _ = room_run
    cfg = ProcessConfig()
    cfg.sfm.mapper, cfg.sfm.fallback_global = "incremental", False
    runs = [process(gt.frames_dir, tmp_path / f"out{k}", cfg, stop_after="sfm", progress=False) for k in range(2)]
    assert list(runs[0].report["stages"]["sfm"]["mappers_tried"]) == ["SIMPLE_RADIAL/incremental"]
    assert runs[0].report["stages"]["sfm"]["registered"] == 24
    _assert_accurate_poses(gt, runs[0].out)
    _assert_same_map(*runs)


def test_sift_on_the_images_themselves_finds_fewer_points_and_still_maps(room_run, tmp_path):
    gt, result = room_run  # SIFT on the images doubled, the default
    cfg = ProcessConfig()
    cfg.sfm.sift_upsample = False
    own = process(gt.frames_dir, tmp_path / "out", cfg, stop_after="sfm", progress=False)
    assert own.report["stages"]["sfm"]["points"] < 0.8 * result.report["stages"]["sfm"]["points"]
    assert own.report["stages"]["sfm"]["registered"] == 24
    _assert_accurate_poses(gt, own.out)


def test_a_rerun_gives_the_same_reconstruction(room_run, tmp_path):
    gt, result = room_run
    again = process(gt.frames_dir, tmp_path / "out", stop_after="sfm", progress=False)
    _assert_same_map(result, again)


def test_distortion_shift_is_the_corner_displacement():
    import pycolmap  # cvd.sfm, imported above, has loaded cv2 first

    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 500.0, 640, 360)
    cam.params = [500.0, 320.0, 180.0, 0.01]
    r = np.hypot(320, 180) / 500  # the corner's normalised radius; the shift is about f k r^3
    assert distortion_shift_px(cam) == pytest.approx(500 * 0.01 * r**3, rel=0.05)
    cam.params = [500.0, 320.0, 180.0, 0.0]
    assert distortion_shift_px(cam) == pytest.approx(0.0, abs=1e-9)


def test_auto_camera_model_maps_once_when_the_distortion_is_plausible(room_run):
    tried = room_run[1].report["stages"]["sfm"]["mappers_tried"]
    assert tried["SIMPLE_RADIAL/global"]["registered"] == 24
    assert list(tried) == ["SIMPLE_RADIAL/global"]  # no second mapping with SIMPLE_PINHOLE


def test_plausible_distortion_is_a_share_of_the_diagonal():
    import pycolmap

    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 500.0, 640, 360)
    cam.params = [500.0, 320.0, 180.0, -0.05]  # about 9 px at the corners: a real lens
    assert plausible_distortion(cam)
    cam.params = [500.0, 320.0, 180.0, 0.6]  # about 110 px: the mapper bent the camera to fit something else
    assert not plausible_distortion(cam)


def test_a_distorted_lens_is_mapped_and_undistorted(room_run, tmp_path):
    """Frames through a lens with k = -0.08 (about 7 px at the corners of 320x180): the auto
    camera model keeps the distortion, recovers k and the focal length, and gives accurate poses."""
    gt, _ = room_run
    K = gt.read_cameras().frames[0].K
    frames = tmp_path / "distorted"
    frames.mkdir()
    for path in sorted(gt.frames_dir.glob("*.png")):
        cv2.imwrite(str(frames / path.name), distort_radial(cv2.imread(str(path)), K, -0.08))
    result = process(frames, tmp_path / "out", stop_after="sfm", progress=False)
    sfm = result.report["stages"]["sfm"]
    assert sfm["camera_model"] == "SIMPLE_RADIAL" and sfm["registered"] == 24
    f, _, _, k = sfm["camera_params"]
    scale = 320 / result.report["stages"]["frames"]["sfm_size"][0]
    assert f * scale == pytest.approx(K[0, 0], rel=0.03)
    assert k == pytest.approx(-0.08, rel=0.25)
    m = pose_metrics(*_poses(gt, result.out))
    assert m["rotation_error_deg_median"] < 0.5


def test_flow_is_accurate_and_masks_keep_most_visible_pixels(room_run):
    gt, result = room_run
    m = flow_metrics(result.out / "work" / "flow", result.out, gt.root)
    assert m[1]["median_epe"] < 1.0
    assert m[1]["under_3px"] >= 0.95
    assert m[1]["keep_rate"] >= 0.6
    assert max(m) >= 8  # the hierarchy reaches long gaps
    assert result.report["stages"]["pairs"]["per_frame"] < 3.5
    pair = next(p for p in flows_with_truth(result.out / "work" / "flow", result.out, gt.root, at_infinity=True) if p["gap"] >= 4)
    parallax = np.linalg.norm(pair["true_flow"] - pair["flow_at_infinity"], axis=-1)
    near, far = pair["depth"] < np.percentile(pair["depth"], 20), pair["depth"] > np.percentile(pair["depth"], 80)
    assert np.median(parallax[near]) > 1.5 * np.median(parallax[far]) > 0  # parallax falls with depth


def test_pose_confidence_is_the_share_of_flow_on_its_epipolar_lines(room_run, tmp_path):
    """Right poses: nearly all self-consistent flow lies on its epipolar lines. The same flow with
    every pose turned by 2 degrees (a map that registers every frame yet is wrong): most of it
    leaves them, and the report's per-frame confidence says so."""
    from cvd import flow
    from cvd.pairs import PairsConfig
    from cvd.pairs import run as make_pairs
    from cvd.sfm import Reconstruction

    _, result = room_run
    confidence = result.report["stages"]["flow"]["pose_confidence"]
    assert len(confidence) == 24 and min(confidence.values()) > 0.95
    rec = Reconstruction.load(result.out / "work" / "sfm")
    rng = np.random.default_rng(0)
    for f in rec.cameras.frames:
        turn = np.eye(4)
        turn[:3, :3] = cv2.Rodrigues(rng.normal(size=3) / np.sqrt(3) * np.radians(2.0))[0]
        f.cam_from_world = turn @ f.cam_from_world
    pairs, _ = make_pairs(rec, tmp_path, PairsConfig(), "upstream")
    store, _ = flow.run(rec, pairs, tmp_path, flow.FlowConfig(), "turned", progress=False, threads=2)
    turned = store.pose_confidence(rec.cameras.frames)
    assert max(turned.values()) < 0.5


def test_frame_agreement_is_the_median_over_the_frames_pair_directions():
    from cvd.flow import frame_agreement

    pairs = [(0, 1), (0, 2), (1, 2)]
    agreement = [(0.9, 0.8), (0.7, None), (0.6, 0.5)]
    assert frame_agreement(pairs, agreement, 4) == [pytest.approx(0.8), pytest.approx(0.7), pytest.approx(0.5), None]


def test_flow_on_one_thread_matches_flow_on_several(room_run, tmp_path):
    """Pairs run in parallel; the stored flow and masks do not depend on how many at a time."""
    from cvd import flow
    from cvd.sfm import Reconstruction

    _, result = room_run
    work = result.out / "work"
    stored = flow.FlowStore(work / "flow")
    one, _ = flow.run(Reconstruction.load(work / "sfm"), stored.pairs, tmp_path, flow.FlowConfig(), "same upstream",
                      progress=False, threads=1)
    assert one.pairs == stored.pairs and one.valid_fraction == stored.valid_fraction
    for i, j in stored.pairs[::5]:
        a, b = one.load(i, j), stored.load(i, j)
        assert np.array_equal(a.flow_ij, b.flow_ij) and np.array_equal(a.mask_ji, b.mask_ji)


def test_an_interrupted_flow_stage_stops_at_once_and_reruns(room_run, tmp_path, monkeypatch):
    """Ctrl-C during the flow stage drops the queued pairs instead of computing them, and the
    unfinished stage is not taken as done on the next run."""
    from cvd import flow
    from cvd.sfm import Reconstruction

    _, result = room_run
    work = result.out / "work"
    rec, pairs = Reconstruction.load(work / "sfm"), flow.FlowStore(work / "flow").pairs
    computed, real_masks = [], flow.pair_masks

    def interrupting_masks(*args, **kwargs):
        computed.append(1)
        if len(computed) == 3:
            raise KeyboardInterrupt
        return real_masks(*args, **kwargs)

    monkeypatch.setattr(flow, "pair_masks", interrupting_masks)
    with pytest.raises(KeyboardInterrupt):
        flow.run(rec, pairs, tmp_path, flow.FlowConfig(), "upstream", progress=False, threads=2)
    assert len(computed) <= 5 < len(pairs)  # the pairs running at the time finish, no others
    monkeypatch.setattr(flow, "pair_masks", real_masks)
    store, _ = flow.run(rec, pairs, tmp_path, flow.FlowConfig(), "upstream", progress=False, threads=2)
    assert store.pairs == pairs


def test_photometric_check_drops_flow_spilled_over_depth_edges():
    """Frames 28 and 32 of orbit 752 at the pipeline's 384x216: at the objects' outlines DIS carries
    their flow onto the background, where it passes the forward-backward check but lands on other
    texture; the photometric check drops most of it and keeps the right vectors."""
    from cvd.flow import FlowConfig, flow_estimator, forward_backward_mask, photometric_mask

    grey_i, grey_j, _, truth, visible = rendered_pair_with_true_flow("orbit", 752, (28, 32))
    cfg = FlowConfig()
    f_ij, f_ji = flow_estimator(cfg)(grey_i, grey_j), flow_estimator(cfg)(grey_j, grey_i)
    both_ways = forward_backward_mask(f_ij, f_ji, cfg.fb_abs_px, cfg.fb_rel)
    kept = both_ways & photometric_mask(grey_i, grey_j, f_ij, both_ways, cfg.photometric_max, cfg.photometric_rel)
    err = np.linalg.norm(f_ij - truth, axis=-1)
    wrong, right = visible & (err > 2), visible & (err < 1)
    assert (both_ways & wrong).mean() > 0.05  # the check has work to do (0.109 of the frame)
    assert (kept & wrong).mean() < 0.4 * (both_ways & wrong).mean()  # 0.109 -> 0.025
    assert (kept & ~visible).mean() < 0.4 * (both_ways & ~visible).mean()  # occluded: 0.066 -> 0.006
    assert (kept & right).mean() > 0.95 * (both_ways & right).mean()  # 0.433 -> 0.422
    assert not (kept & ~both_ways).any()
    assert photometric_mask(grey_i, grey_i, np.zeros_like(f_ij), both_ways, 1.0, 0.0).all()  # a still frame passes


@pytest.mark.parametrize("gain", [0.75, 1.3])
def test_matching_the_exposure_keeps_dis_accurate_when_the_gain_changes(gain):
    """Frames 28 and 32 of orbit 752, the second one's gain changed as auto exposure does: DIS reads
    the brightness change as motion (median error 0.83 -> 1.26-1.35 px); scaled back to the first
    frame's mean grey level the flow is as accurate as without the change."""
    from cvd.flow import FlowConfig, flow_estimator, match_exposure

    grey_i, grey_j, _, truth, visible = rendered_pair_with_true_flow("orbit", 752, (28, 32))
    estimate = flow_estimator(FlowConfig())
    median_error = lambda b: float(np.median(np.linalg.norm(estimate(grey_i, b) - truth, axis=-1)[visible]))
    changed = np.clip(grey_j.astype(np.float32) * gain, 0, 255).astype(np.uint8)
    matched = match_exposure(grey_i, changed)
    assert matched.dtype == np.uint8 and matched.shape == grey_j.shape
    assert abs(float(matched.mean()) - float(grey_i.mean())) < 1.0
    unchanged, raw, fixed = median_error(grey_j), median_error(changed), median_error(matched)
    assert raw > 1.3 * unchanged  # the change costs accuracy
    assert fixed < 1.05 * unchanged
    assert np.array_equal(match_exposure(grey_i, grey_i), grey_i)


def test_deepflow_fills_in_where_dis_fails_on_a_near_striped_box():
    """Frames 50 and 51 of street 713 (the acceptance clip) at the pipeline's 384x216: a striped box
    passes under 2.5 m, DIS's flow on it fails the forward-backward check, DeepFlow's is right."""
    from cvd.flow import FlowConfig, flow_estimator, forward_backward_mask, repair_flow

    grey_i, grey_j, depth, truth, visible = rendered_pair_with_true_flow("street", 713, (50, 51))
    box = visible & (depth > 0) & (depth < 2.5)
    assert box.mean() > 0.05

    cfg = FlowConfig()
    f_ij, f_ji = flow_estimator(cfg)(grey_i, grey_j), flow_estimator(cfg)(grey_j, grey_i)
    deepflow = flow_estimator(FlowConfig(method="deepflow"))
    r_ij, r_ji, replaced_i, _ = repair_flow(grey_i, grey_j, f_ij, f_ji, cfg, deepflow)

    def right_and_wrong(f, r):
        kept, err = forward_backward_mask(f, r, cfg.fb_abs_px, cfg.fb_rel), np.linalg.norm(f - truth, axis=-1)
        return (kept & (err < 1))[box].mean(), (kept & visible & (err > 3)).mean()

    (right_before, wrong_before), (right_after, wrong_after) = right_and_wrong(f_ij, f_ji), right_and_wrong(r_ij, r_ji)
    assert right_before < 0.1 and right_after > 0.4  # most of the box's flow is recovered (0.0006 -> 0.49)
    assert wrong_after < wrong_before + 0.002  # without adding wrong vectors (0.0066 -> 0.0053 of the frame)
    assert replaced_i[box].mean() > 0.5 and replaced_i[~box].mean() < 0.05
    assert np.array_equal(r_ij[~replaced_i], f_ij[~replaced_i])  # DIS's vectors stay where not replaced


def test_stages_are_cached_and_rerun_on_change(room_run, tmp_path):
    gt, result = room_run
    record = result.out / "work" / "sfm" / "stage.json"
    before = record.stat().st_mtime_ns
    again = process(gt.frames_dir, result.out, stop_after="flow", resume=True, progress=False)
    assert record.stat().st_mtime_ns == before
    assert again.report["seconds"]["sfm"] < 1.0
    cfg = ProcessConfig()
    cfg.sfm.overlap = 6
    process(gt.frames_dir, result.out, cfg, stop_after="sfm", resume=True, progress=False)
    assert record.stat().st_mtime_ns != before


def test_a_stage_reuses_its_folder_for_the_same_config_and_reruns_on_a_change_of_any_field(room_run, tmp_path):
    import dataclasses

    from cvd import pairs
    from cvd.sfm import Reconstruction

    _, result = room_run
    rec = Reconstruction.load(result.out / "work" / "sfm")
    base = pairs.PairsConfig()
    others = {"max_gap": 2, "min_overlap": 0.8}
    assert set(others) == {f.name for f in dataclasses.fields(base)}
    kept, key = pairs.run(rec, tmp_path, base, "upstream")
    marker = tmp_path / "pairs" / "marker"
    marker.touch()
    assert pairs.run(rec, tmp_path, dataclasses.replace(base), "upstream") == (kept, key) and marker.exists()
    for name, value in others.items():
        marker.touch()
        changed, other_key = pairs.run(rec, tmp_path, dataclasses.replace(base, **{name: value}), "upstream")
        assert other_key != key and not marker.exists() and changed != kept, name


def test_the_prior_stage_key_covers_its_whole_config_and_the_weights_contents(room_run, tmp_path):
    """Every setting of the prior stage invalidates its cache; the weights count by their contents,
    so the shipped weights under another path reuse it."""
    import dataclasses
    import shutil

    import torch

    from cvd import prior
    from cvd.models.weights import DEFAULT_WEIGHTS
    from cvd.sfm import Reconstruction

    _, result = room_run
    rec = Reconstruction.load(result.out / "work" / "sfm")
    run = lambda cfg: prior.run(rec, tmp_path, cfg, "upstream", torch.device("cpu"), progress=False)[1]
    base = prior.PriorConfig()
    first = run(base)
    for field in dataclasses.fields(base):
        if isinstance(getattr(base, field.name), int):
            assert run(dataclasses.replace(base, **{field.name: getattr(base, field.name) + 1})) != first, field.name
    shutil.copy(DEFAULT_WEIGHTS, tmp_path / "same.safetensors")
    assert run(dataclasses.replace(base, weights=tmp_path / "same.safetensors")) == first


def test_interpolated_pose_of_an_unregistered_frame(room_clip):
    poses = list(room_clip.read_cameras().poses())
    truth = poses[7].copy()
    poses[7] = None
    filled, flags = fill_unregistered(poses, max_run=5)
    assert flags[7] and sum(flags) == 1
    rel = filled[7] @ np.linalg.inv(truth)
    angle = np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 0.3
    c_err = np.linalg.norm(-filled[7][:3, :3].T @ filled[7][:3, 3] + truth[:3, :3].T @ truth[:3, 3])
    assert c_err < 0.02
    poses[0] = None  # not interior: stays missing
    filled, flags = fill_unregistered(poses, max_run=5)
    assert filled[0] is None and not flags[0]


def test_a_frame_registered_off_the_path_is_an_outlier(room_clip, rng):
    poses = [p.copy() for p in room_clip.read_cameras().poses()]
    assert pose_outliers(poses, 10.0) == []
    step = np.median([np.linalg.norm(poses[k + 1][:3, 3] - poses[k][:3, 3]) for k in range(len(poses) - 1)])
    poses[9][:3, 3] += 40 * step * np.array([1.0, 0, 0])  # the mapper put frame 9 somewhere else
    assert pose_outliers(poses, 10.0) == [9]
    # a path that is erratic as a whole is left alone
    wild = [p.copy() for p in poses]
    for p in wild:
        p[:3, 3] += rng.normal(0, 30 * step, 3)
    assert pose_outliers(wild, 10.0) == []


def _moved(pose: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """cam_from_world of a camera whose centre is moved by ``shift`` (world units)."""
    out = pose.copy()
    out[:3, 3] -= pose[:3, :3] @ shift
    return out


def _cut(poses: list[np.ndarray], at: int, steps: float) -> list[np.ndarray]:
    """The path from frame ``at`` on moved sideways by ``steps`` median steps: pieces joined wrongly."""
    centres = [-p[:3, :3].T @ p[:3, 3] for p in poses]
    step = np.median([np.linalg.norm(b - a) for a, b in zip(centres[:-1], centres[1:])])
    return [p if k < at else _moved(p, np.array([0.0, steps * step, 0.0])) for k, p in enumerate(poses)]


def test_a_path_cut_into_pieces_breaks_where_it_jumps(room_clip):
    poses = room_clip.read_cameras().poses()
    index = list(range(len(poses)))
    assert path_breaks(poses, index, 6.0) == []
    assert path_breaks(_cut(poses, 8, 20), index, 6.0) == [8]
    twice = _cut(_cut(poses, 6, 15), 14, 20)
    assert path_breaks(twice, index, 6.0) == [6, 14]
    assert path_breaks(_cut(poses, 8, 3), index, 6.0) == []  # a hand-held speed-up, not a cut
    assert path_breaks(_cut(poses, 8, 20), index, 0.0) == []  # off
    assert off_the_longest_piece(twice, [6, 14]) == list(range(6)) + list(range(14, 20))
    assert off_the_longest_piece(poses, []) == []
    # frames sampled unevenly from a steady walk (the fox capture keeps every 2nd or 3rd frame):
    # steps are per source frame, so a gap of 8 source frames is no jump
    sampled = [0, 1, 2, 3, 11, 12, 13, 14, 15, 23, 24, 25]
    walk = [_moved(np.eye(4), np.array([0.01 * k, 0.0, 0.0])) for k in sampled]
    assert path_breaks(walk, sampled, 6.0) == []
    assert path_breaks(walk, list(range(len(walk))), 6.0) == [4, 9]
    with_gaps = list(poses)
    with_gaps[5] = with_gaps[6] = None  # unregistered frames are skipped, not read as a jump
    assert path_breaks(with_gaps, index, 6.0) == []


@pytest.mark.parametrize("other_mapper, cuts", [(True, (12,)), (False, (8, 16)), (False, (19,))])
def test_a_map_cut_into_pieces_is_made_again_with_the_other_mapper_or_refused(room_run, tmp_path, monkeypatch,
                                                                             other_mapper, cuts):
    """The global mapper's map of the room, cut as GLOMAP cuts weakly joined clips: the stage maps
    again with the incremental mapper and keeps that map; with no other mapper to try it keeps the
    longest piece if that holds half of the frames (``min_registered``), and otherwise stops with
    exit code 3 naming the frames."""
    from cvd import sfm

    gt, _ = room_run
    global_maps = set()
    real_map, real_poses = sfm._map, sfm.frame_poses

    def mapped(cfg, mapper, *args, **kwargs):
        recs = real_map(cfg, mapper, *args, **kwargs)
        if mapper == "global":
            global_maps.update(id(r) for r in recs.values())
        return recs

    def poses(rec, frames):
        found = real_poses(rec, frames)
        if id(rec) in global_maps:
            for at in cuts:
                found = _cut(found, at, 20)
        return found

    monkeypatch.setattr(sfm, "_map", mapped)
    monkeypatch.setattr(sfm, "frame_poses", poses)
    cfg = ProcessConfig()
    cfg.sfm.fallback_global = other_mapper
    if cuts == (8, 16):
        with pytest.raises(CvdError) as err:
            process(gt.frames_dir, tmp_path / "out", cfg, stop_after="sfm", progress=False)
        assert err.value.code == 3 and "000007 -> 000008, 000015 -> 000016" in str(err.value)
        assert "sfm.mapper" in err.value.hint
        return
    result = process(gt.frames_dir, tmp_path / "out", cfg, stop_after="sfm", progress=False)
    if cuts == (19,):
        summary = result.report["stages"]["sfm"]
        assert summary["path_breaks"] == ["000019"] and summary["cut_off"] == [f"{k:06d}" for k in range(19, 24)]
        assert [f.name for f in ResultFolder(result.out).read_cameras().frames] == [f"{k:06d}" for k in range(19)]
        from cvd.cli import summary_text
        assert "dropped the 5 frame(s) off it (000019 ... 000023)" in summary_text(result.report, result.out)
        return
    tried = result.report["stages"]["sfm"]["mappers_tried"]
    assert tried["SIMPLE_RADIAL/global"]["path_breaks"] == ["000012"]
    assert tried["SIMPLE_RADIAL/incremental"]["path_breaks"] == []
    assert result.report["stages"]["sfm"]["mapper"] == "incremental"
    _assert_accurate_poses(gt, result.out)


def test_rotation_only_clip_stops_with_exit_3(tmp_path):
    frames = render_rotation_only(tmp_path / "pan")
    p = subprocess.run([sys.executable, "-m", "cvd.cli", "process", str(frames), "--out", str(tmp_path / "out"),
                        "--stop-after", "sfm", "--quiet"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 3, p.stderr
    assert "cvd: error: structure from motion" in p.stderr and "rotation" in p.stderr
    assert not re.search(r"^I\d{4}", p.stderr, re.MULTILINE), "COLMAP's INFO log reached the terminal"
    assert (tmp_path / "out" / "work" / "sfm").is_dir()  # kept for inspection
    assert not (tmp_path / "out" / "report.json").exists()


def test_the_rotation_check_fits_a_spread_of_the_pairs(tmp_path, monkeypatch):
    import pycolmap

    from cvd import sfm

    frames = render_rotation_only(tmp_path / "pan")
    db = tmp_path / "database.db"
    pycolmap.Database.open(db).close()
    pycolmap.extract_features(db, frames, camera_mode=pycolmap.CameraMode.SINGLE, device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    fitted = []
    find_homography = cv2.findHomography
    monkeypatch.setattr(sfm.cv2, "findHomography", lambda a, b, *args: fitted.append(len(a)) or find_homography(a, b, *args))
    monkeypatch.setattr(sfm, "PARALLAX_CHECK_PAIRS", 10)
    with pytest.raises(CvdError) as e:
        sfm._check_parallax(db, sfm.SfmConfig(), tmp_path)
    assert e.value.code == 3 and "in 10 matched frame pairs" in str(e.value)
    assert len(fitted) == 10 and len(set(fitted)) > 1  # ten different pairs, out of the 66 of 12 frames


def test_textureless_clip_stops_with_exit_3(tmp_path):
    import cv2

    from cvd.synth.camera import intrinsics_from_fov, look_at
    from cvd.synth.render import Renderer

    tex = [mip_pyramid(make_texture("plain", np.random.default_rng(k), 64)) for k in (0, 1)]
    walls = [quad((-3, 3, -2), (6, 0, 0), (0, 0, 4)), quad((-3, -3, -2), (0, 6, 0), (0, 0, 4))]
    scene = Scene("plain", [SceneObject(w, k, 50.0) for k, w in enumerate(walls)], tex, np.array([0.3, 0.2, 1.0]))
    K = intrinsics_from_fov(200, 120, 60)
    folder = tmp_path / "plain"
    folder.mkdir()
    for k in range(10):
        v = Renderer(scene).render(K, look_at(np.array([0.2 * k - 1, 0, 0]), np.array([-2.0, 3.0, 0])), 200, 120)
        cv2.imwrite(str(folder / f"{k:03d}.png"), (v.rgb * 255).astype(np.uint8))
    with pytest.raises(CvdError) as info:
        process(folder, tmp_path / "out", stop_after="sfm", progress=False)
    assert info.value.code == 3


def test_importing_sfm_first_does_not_break_png_writing(tmp_path):
    code = ("import cvd.sfm, cv2, numpy as np; "
            f"assert cv2.imwrite({str(tmp_path / 'x.png')!r}, np.zeros((8, 8, 3), np.uint8))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "x.png").stat().st_size > 0


def test_process_bad_inputs(tmp_path, room_run):
    gt, result = room_run
    with pytest.raises(CvdError, match="input not found"):
        process(tmp_path / "nothing.mp4", tmp_path / "o", stop_after="flow")
    with pytest.raises(CvdError, match="unknown stage"):
        process(gt.frames_dir, tmp_path / "o", stop_after="mesh")
    with pytest.raises(CvdError, match="mask folder not found"):
        cfg = ProcessConfig()
        cfg.sfm.mask_dir = tmp_path / "no_masks"
        process(gt.frames_dir, tmp_path / "o2", cfg, stop_after="sfm", progress=False)
    with pytest.raises(CvdError, match="tracks_per_view"):
        cfg = ProcessConfig()
        cfg.sfm.tracks_per_view = -1
        process(gt.frames_dir, tmp_path / "o3", cfg, stop_after="sfm", progress=False)
    assert not (tmp_path / "o3" / "report.json").exists()
    with pytest.raises(CvdError, match="sfm.seed"):
        cfg = ProcessConfig()
        cfg.sfm.seed = -2
        process(gt.frames_dir, tmp_path / "o4", cfg, stop_after="sfm", progress=False)
    for wrong in ((5000.0, 5000.0, 3000.0, 2000.0), (250.0, 250.0, 160.0, 400.0), (2.0, 2.0, 160.0, 90.0)):
        cfg = ProcessConfig()  # another resolution's principal point; cy below the frame; 178 deg of view
        cfg.sfm.intrinsics = wrong
        with pytest.raises(CvdError, match="do not fit the 320x180 input frames") as err:
            process(gt.frames_dir, tmp_path / "o5", cfg, stop_after="sfm", progress=False)
        assert err.value.code == 2 and "pixels of the input" in err.value.hint


def test_real_short_clip_finishes_or_stops_cleanly(tmp_path):
    from tests.conftest import real_clip

    clip = real_clip("demo2.mp4")
    p = subprocess.run([sys.executable, "-m", "cvd.cli", "process", str(clip), "--out", str(tmp_path / "out"),
                        "--stop-after", "flow", "--quiet"], capture_output=True, text=True, timeout=600)
    assert p.returncode in (0, 3), p.stderr
    assert "Traceback" not in p.stderr
    if p.returncode == 0:
        assert (tmp_path / "out" / "cameras.json").is_file()
    else:
        # COLMAP's own warnings may come first; cvd's cause and hint are the last two lines
        cause, hint = p.stderr.strip().splitlines()[-2:]
        assert cause.startswith("cvd: error: structure from motion") and hint.startswith("hint: ")


def test_moving_objects_with_masks(tmp_path):
    gt = render_clip(SynthConfig(scene="room", frames=24, width=320, height=180, seed=102, moving_objects=2),
                     tmp_path / "gt", progress=False)
    cfg = ProcessConfig()
    cfg.sfm.mask_dir = gt.root / "masks"
    result = process(gt.frames_dir, tmp_path / "out", cfg, stop_after="flow", progress=False)
    assert result.report["config"]["sfm"]["mask_dir"] == gt.root / "masks"
    _assert_accurate_poses(gt, result.out)
    flows = flow_metrics(result.out / "work" / "flow", result.out, gt.root, moving_masks=True)
    assert flows[1]["moving_removed"] > 0.95  # the user's masks also drop moving pixels from the flow
