import numpy as np
import pytest

from cvd.errors import CvdError
from cvd.metrics import depth_bands, evaluate, pooled_depths, pose_metrics, umeyama
from cvd.result import copy_frames
from cvd.synth.camera import rotation
from tests.conftest import copy_result


def test_ground_truth_against_itself(room_clip):
    m = evaluate(room_clip.root, room_clip.root)
    assert m["frames"] == 20
    assert m["depth"]["sequence"]["abs_rel"] == pytest.approx(0, abs=1e-7)
    assert m["depth"]["sequence"]["delta1"] == 1.0
    assert m["consistency"]["mean"] < 1e-3
    assert m["consistency"]["pixels"] > 100_000
    assert m["poses"]["registered_fraction"] == 1.0
    assert m["poses"]["ate"] == pytest.approx(0, abs=1e-9)
    assert m["poses"]["rotation_error_deg_median"] == pytest.approx(0, abs=1e-4)


def test_global_scale_is_removed(room_clip, tmp_path):
    pred = copy_result(room_clip, tmp_path / "scaled", depth_fn=lambda k, d: d * 3.7)
    m = evaluate(pred.root, room_clip.root)
    assert m["depth"]["scale"] == pytest.approx(1 / 3.7, rel=1e-6)
    assert m["depth"]["sequence"]["abs_rel"] < 1e-6
    assert m["consistency"]["mean"] < 1e-3


def test_depth_given_in_place_of_the_result_s_own(room_clip):
    gt = np.stack([room_clip.read_depth(f.name) for f in room_clip.read_cameras().frames])
    wrong = gt.copy()
    wrong[3] *= 1.5
    m = evaluate(room_clip.root, room_clip.root, depth=wrong)
    assert m["depth"]["abs_rel_by_frame"][3] > 0.3 and m["consistency"]["mean"] > 0.01
    with pytest.raises(CvdError, match="shape"):
        evaluate(room_clip.root, room_clip.root, depth=gt[:5])


def test_per_frame_scale_is_flicker(room_clip, tmp_path):
    scales = np.random.default_rng(3).uniform(0.8, 1.2, 20)
    pred = copy_result(room_clip, tmp_path / "flicker", depth_fn=lambda k, d: d * scales[k])
    m = evaluate(pred.root, room_clip.root)
    assert m["depth"]["per_frame"]["abs_rel"] < 1e-6
    assert m["depth"]["sequence"]["abs_rel"] > 0.05
    assert m["consistency"]["mean"] > 0.05


def test_error_by_depth_finds_the_band_that_is_wrong(room_clip, tmp_path):
    """Halving the depth beyond 2 m shows there alone: those bands' AbsRel 0.5, all their
    pixels outside 1.25x, median ratio 0.5; the nearer bands stay exact."""
    gts = [room_clip.read_depth(f.name) for f in room_clip.read_cameras().frames]
    preds = [np.where(g >= 2, g / 2, g) for g in gts]
    bands = depth_bands(*pooled_depths(preds, gts, 1.0), first=1.0)
    assert {1.0, 2.0} <= {b["lo"] for b in bands}  # empty bands are left out (no pixel nearer than 1 m)
    assert sum(b["share"] for b in bands) == pytest.approx(1)
    for b in bands:
        if b["lo"] >= 2:
            assert b["abs_rel"] == pytest.approx(0.5, rel=1e-4) and b["median_ratio"] == pytest.approx(0.5, rel=1e-4)
            assert b["outside"] == pytest.approx(b["share"])
        else:
            assert b["abs_rel"] < 1e-6 and b["outside"] == 0 and b["median_ratio"] == pytest.approx(1)
    far = sum(b["share"] for b in bands if b["lo"] >= 2)
    assert sum(b["abs_rel_part"] for b in bands) == pytest.approx(0.5 * far, rel=1e-4)
    m = evaluate(copy_result(room_clip, tmp_path / "far", depth_fn=lambda k, d: np.where(d >= 2, d / 2, d)).root,
                 room_clip.root)
    assert sum(b["abs_rel_part"] for b in m["depth"]["by_depth"]) == pytest.approx(m["depth"]["sequence"]["abs_rel"], rel=1e-4)


def _random_sim3(rng):
    return float(rng.uniform(0.2, 5)), rotation(rng.normal(size=3)), rng.normal(size=3)


def test_umeyama_recovers_similarity(rng):
    src = rng.normal(size=(30, 3))
    s, R, t = _random_sim3(rng)
    s2, R2, t2 = umeyama(src, s * src @ R.T + t)
    assert s2 == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9)


def test_pose_metrics_invariant_to_similarity_and_sensitive_to_noise(room_clip, rng):
    gt = room_clip.read_cameras().poses()
    s, R, t = _random_sim3(rng)
    # world' = s R world + t  =>  cam_from_world' = [R_c R^T | s t_c - R_c R^T t]
    moved = gt.copy()
    for k in range(len(gt)):
        Rc, tc = gt[k, :3, :3], gt[k, :3, 3]
        moved[k, :3, :3] = Rc @ R.T
        moved[k, :3, 3] = s * tc - Rc @ R.T @ t
    m = pose_metrics(moved, gt)
    assert m["ate_percent"] < 1e-6
    assert m["rotation_error_deg_mean"] < 1e-4
    noisy = gt.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.05, (len(gt), 3))
    noisy[:, :3, :3] = np.stack([rotation(rng.normal(0, 0.01, 3)) @ r for r in gt[:, :3, :3]])
    m = pose_metrics(noisy, gt)
    assert m["ate_percent"] > 1.0
    assert m["rotation_error_deg_mean"] > 0.3


def test_copied_frames_are_renumbered_and_match_their_source(room_clip, tmp_path):
    part = copy_frames(room_clip, tmp_path / "part", 12, 20)
    cams, src = part.read_cameras(), room_clip.read_cameras()
    assert part.is_complete() and [f.source_index for f in cams.frames] == list(range(8))
    assert np.array_equal(part.read_depth(cams.frames[0].name), room_clip.read_depth(src.frames[12].name))
    assert np.allclose(cams.frames[-1].cam_from_world, src.frames[19].cam_from_world)
    whole = copy_frames(room_clip, tmp_path / "whole", 0, len(src.frames))
    assert evaluate(whole.root, room_clip.root)["depth"]["sequence"]["abs_rel"] < 1e-6
