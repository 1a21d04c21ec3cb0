"""Windows of keyframes: their layout, the fade between them, and the views of the map and flow they train on."""

import numpy as np
import pytest

import cvd.flow as flow
from cvd.errors import CvdError
from cvd.finetune import FinetuneConfig
from cvd.finetune.windows import blend_weights, frame_windows, window_owners
from cvd.flow import FlowStore
from cvd.result import Cameras, FrameCamera, write_json_atomic
from cvd.sfm import Reconstruction


def test_a_clip_that_fits_is_one_window():
    assert frame_windows(300, 300, 32) == [range(300)]
    assert frame_windows(1000, 0, 32) == [range(1000)]


@pytest.mark.parametrize("count,size,overlap", [(301, 300, 32), (1000, 300, 32), (16, 8, 2), (97, 20, 9)])
def test_windows_cover_the_clip_and_share_at_least_the_overlap(count, size, overlap):
    windows = frame_windows(count, size, overlap)
    assert len(windows) > 1
    assert windows[0].start == 0 and windows[-1].stop == count
    assert all(len(w) == size for w in windows)
    shared = [a.stop - b.start for a, b in zip(windows, windows[1:])]
    assert min(shared) >= overlap
    assert max(shared) - min(shared) <= 1  # spread evenly
    # no window is needless: one fewer could not keep the overlap
    assert (len(windows) - 1) * (size - overlap) + size < count + (size - overlap)


def test_blend_weights_fade_linearly_and_sum_to_one():
    windows = [range(0, 8), range(5, 13)]
    w = blend_weights(windows, 13)
    np.testing.assert_allclose(w.sum(0), 1.0)
    np.testing.assert_allclose(w[0, :5], 1.0)
    np.testing.assert_allclose(w[0, 5:8], [0.75, 0.5, 0.25])
    np.testing.assert_allclose(w[1, 5:8], [0.25, 0.5, 0.75])
    np.testing.assert_allclose(w[1, 8:], 1.0)
    assert window_owners(windows, 13).tolist() == [0] * 7 + [1] * 6  # the tie at frame 6 goes to the earlier window


def test_window_settings_are_checked():
    FinetuneConfig(window_frames=0, window_overlap=500).validate()  # one window: the overlap does not matter
    for frames, overlap in ((-1, 0), (64, 32), (64, -1)):
        with pytest.raises(CvdError, match="window_frames"):
            FinetuneConfig(window_frames=frames, window_overlap=overlap).validate()


def _camera(k):
    pose = np.eye(4)
    pose[0, 3] = -0.1 * k
    return FrameCamera(f"{k:06d}", k, k / 30, np.eye(3), pose)


def test_a_window_of_the_map_and_the_flow_is_indexed_from_its_first_frame(tmp_path, monkeypatch):
    cams = Cameras(64, 48, "sfm", [_camera(k) for k in range(6)])
    obs_frame, obs_point = np.array([0, 2, 3, 3, 5]), np.array([0, 1, 1, 2, 0])
    rec = Reconstruction(tmp_path, cams, np.zeros((3, 3)), obs_frame, obs_point, {})
    part = rec.window(range(2, 5))
    assert part.cameras.names == ["000002", "000003", "000004"]
    assert part.obs_frame.tolist() == [0, 1, 1] and part.obs_point.tolist() == [1, 1, 2]
    assert part.points_seen_by(1).tolist() == [1, 2]

    pairs = [(0, 1), (1, 3), (2, 3), (2, 4), (3, 5)]
    write_json_atomic(tmp_path / "index.json", {"pairs": pairs, "valid_fraction": [[k / 10, k / 10] for k in range(5)],
                                               "epipolar_agreement": [[1.0, 0.9]] * 5})
    view = FlowStore(tmp_path).window(range(2, 5))
    assert view.pairs == [(0, 1), (0, 2)]
    assert view.valid_fraction == {(0, 1): (0.2, 0.2), (0, 2): (0.3, 0.3)}
    assert view.window(range(1, 3)).pairs == []  # stored frames 3-4 hold no pair
    loaded = []
    monkeypatch.setattr(flow, "_load_pair", lambda root, i, j: loaded.append((i, j)))
    view.load(0, 2)
    view.window(range(0, 2)).load(0, 1)
    assert loaded == [(2, 4), (2, 3)]  # the stored clip's frames
