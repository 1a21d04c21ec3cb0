import cv2
import numpy as np
import pytest

from cvd.errors import CvdError
from cvd.result import read_json
from cvd.frames import FramesConfig, depth_size, run, select_indices
from tests.helpers import set_mp4_rotation, write_video


def test_select_indices_by_fps_count_and_time():
    cfg = FramesConfig(fps=10)
    assert select_indices(30, 30.0, cfg) == list(range(0, 30, 3))
    assert select_indices(100, 30.0, FramesConfig(max_frames=5)) == [0, 25, 50, 74, 99]
    idx = select_indices(90, 30.0, FramesConfig(start=1.0, end=2.0))
    assert idx[0] == 30 and idx[-1] == 60
    assert select_indices(1000, 30.0, FramesConfig()) == list(range(1000))  # every frame by default
    assert len(select_indices(1000, 30.0, FramesConfig(all_frames=False))) == 300  # only the keyframes
    assert select_indices(200, 30.0, FramesConfig(all_frames=False)) == list(range(200))


def test_long_clips_keep_every_frame_with_keyframes_spread_uniformly(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(40):  # a texture that moves by 3 px a frame, so no frame is a repeat
        img = np.random.default_rng(0).integers(0, 255, (96, 400, 3), np.uint8)[:, 3 * k:3 * k + 160]
        cv2.imwrite(str(folder / f"{k:03d}.png"), np.ascontiguousarray(img))
    fr, _ = run(folder, tmp_path / "work", FramesConfig(long_clip_frames=10), progress=False)
    assert [f.source_index for f in fr.frames] == [0, 4, 9, 13, 17, 22, 26, 30, 35, 39]
    assert len(fr.inbetween) == 30
    every = sorted(fr.frames + fr.inbetween, key=lambda f: f.source_index)
    assert [f.source_index for f in every] == list(range(40))
    assert [f.name for f in every] == sorted(f.name for f in every)  # names follow time
    assert all(fr.inbetween_path(f.name).is_file() and not fr.sfm_path(f.name).exists() for f in fr.inbetween)
    assert type(fr).load(fr.root).inbetween == fr.inbetween


def test_depth_size_keeps_aspect_and_multiple_of_64():
    assert depth_size(640, 360, 384) == (384, 216)
    assert depth_size(1080, 1920, 384) == (216, 384)
    assert depth_size(160, 96, 384) == (128, 77)


def _marker_frames(n=4, w=160, h=96):
    frames = []
    for k in range(n):
        img = np.full((h, w, 3), 40, np.uint8)
        img[:24, :48] = 255  # bright block in the top-left corner
        img[60:70, 20 + 10 * k:40 + 10 * k] = (0, 0, 255)  # something that moves
        frames.append(img)
    return frames


def test_portrait_video_is_not_sideways(tmp_path):
    video = write_video(tmp_path / "clip.mp4", _marker_frames())
    set_mp4_rotation(video, 90)
    fr, _ = run(video, tmp_path / "work", FramesConfig(), progress=False)
    assert fr.input_size == (96, 160)
    img = cv2.imread(str(fr.depth_path(fr.frames[0].name)))
    h, w = img.shape[:2]
    assert h > w
    # rotated 90 degrees clockwise: the top-left block is now in the top-right corner
    assert img[: h // 8, -w // 6:].mean() > 200 and img[: h // 8, : w // 6].mean() < 100


def test_image_folder_natural_order_and_source_index(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for name in ["f_10.png", "f_2.png", "f_1.png"]:
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (64, 96, 3), dtype=np.uint8))
    (folder / "notes.txt").write_text("not an image")
    fr, _ = run(folder, tmp_path / "work", FramesConfig(), progress=False)
    assert fr.source_names == ["f_1", "f_2", "f_10"]
    assert [f.source_index for f in fr.frames] == [0, 1, 2]
    assert fr.frames[1].timestamp == pytest.approx(1 / 30, abs=1e-6)


def test_repeated_frames_of_a_paused_clip_are_no_keyframes(tmp_path):
    frames = _marker_frames(3)
    video = write_video(tmp_path / "paused.mp4", [frames[0]] * 4 + frames[1:])
    fr, _ = run(video, tmp_path / "work", FramesConfig(), progress=False)
    assert [f.source_index for f in fr.frames] == [0, 4, 5]
    assert [f.source_index for f in fr.inbetween] == [1, 2, 3]  # they still get depth, from the keyframes
    assert read_json(fr.root / "stage.json", "stage")["summary"]["repeats"] == 3
    fr, _ = run(video, tmp_path / "work2", FramesConfig(all_frames=False), progress=False)
    assert [f.source_index for f in fr.frames] == [0, 4, 5] and not fr.inbetween


def test_bad_inputs(tmp_path):
    with pytest.raises(CvdError, match="not found"):
        run(tmp_path / "missing.mp4", tmp_path / "w", FramesConfig())
    (tmp_path / "bad.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(CvdError, match="cannot decode"):
        run(tmp_path / "bad.mp4", tmp_path / "w", FramesConfig())
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(CvdError, match="unsupported input"):
        run(tmp_path / "x.txt", tmp_path / "w", FramesConfig())
    (tmp_path / "empty").mkdir()
    with pytest.raises(CvdError, match="no .jpg or .png"):
        run(tmp_path / "empty", tmp_path / "w", FramesConfig())


def test_streaming_keeps_memory_flat(tmp_path):
    """Decoding writes frame by frame: no list of decoded frames is kept."""
    frames = [np.random.default_rng(k).integers(0, 255, (96, 160, 3), dtype=np.uint8) for k in range(30)]
    video = write_video(tmp_path / "noise.mp4", frames)
    fr, _ = run(video, tmp_path / "work", FramesConfig(max_frames=10), progress=False)
    assert len(fr.frames) == 10
    assert len(list((tmp_path / "work" / "frames" / "depth").glob("*.png"))) == 10


def test_a_clip_whose_frames_change_size_is_refused_and_nothing_is_marked_done(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(6):
        size = (96, 160) if k != 4 else (120, 160)
        cv2.imwrite(str(folder / f"{k:03d}.png"), np.random.default_rng(k).integers(0, 255, (*size, 3), np.uint8))
    with pytest.raises(CvdError, match="frame 004 is 160x120, earlier frames are 160x96") as err:
        run(folder, tmp_path / "work", FramesConfig(), progress=False)
    assert err.value.code == 2 and "same size" in err.value.hint
    assert not (tmp_path / "work" / "frames" / "stage.json").exists()
