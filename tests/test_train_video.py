"""Self-supervised training on monocular video (``cvd train-prior --data video``)."""

import json
import shutil

import numpy as np
import pytest
import torch

from cvd.errors import CvdError
from cvd.geometry import relative_pose
from cvd.losses import monocular_video_losses
from cvd.metrics import depth_metrics
from cvd.models.base import depth_to_disparity
from cvd.models.posenet import PoseNet
from cvd.models.pydnet import PyDNet
from cvd.models.weights import DEFAULT_WEIGHTS, read_weights, save_weights
from cvd.prior import load_prior, predict_depth
from cvd.result import copy_frames
from cvd.synth import SynthConfig, render_clip
from cvd.train_prior import TrainPriorConfig, VideoTriplets, batch_loss, train_prior
from tests.helpers import adam_losses, write_video


def _triplet(clip, t):
    """Frames (1, 3, H, W) x 3, true depth (H, W), K and poses of frames t-1, t, t+1 of a rendered clip."""
    cams = clip.read_cameras().frames
    img = lambda k: torch.from_numpy(clip.read_frame(cams[k].name)).permute(2, 0, 1)[None].float() / 255
    poses = [torch.from_numpy(cams[k].cam_from_world)[None].float() for k in (t - 1, t, t + 1)]
    K = torch.from_numpy(cams[t].K)[None].float()
    return [img(t - 1), img(t), img(t + 1)], torch.from_numpy(clip.read_depth(cams[t].name)), K, poses


def test_video_loss_is_lowest_for_the_true_depth_and_motion(room_clip):
    (prev, target, nxt), depth, K, (p0, p1, p2) = _triplet(room_clip, 5)
    motion = [relative_pose(p1, p0), relative_pose(p1, p2)]

    def loss(d, m=motion):
        disp = depth_to_disparity(d)[None, None]
        return monocular_video_losses([disp], target, [prev, nxt], K, m)

    true = loss(depth)
    assert true["photometric"].item() < 0.05 and true["auto_mask"].item() > 0.5
    assert loss(depth * 1.5)["photometric"].item() > 1.5 * true["photometric"].item()
    still = [torch.eye(4)[None], torch.eye(4)[None]]
    assert loss(depth, still)["photometric"].item() > 1.5 * true["photometric"].item()
    smooth = loss(torch.full_like(depth, depth.mean()))["smoothness"].item()
    assert smooth < 1e-6 < true["smoothness"].item()


def test_triplets_from_result_folders_videos_and_image_folders(room_clip, tmp_path):
    shutil.copytree(room_clip.root, tmp_path / "data" / "rendered")
    frames = [room_clip.read_frame(f.name)[..., ::-1] for f in room_clip.read_cameras().frames]
    write_video(tmp_path / "data" / "phone.mp4", frames, fps=10)
    sfm = VideoTriplets(tmp_path / "data", 0, 128, 64, poses_from="sfm")
    assert len(sfm.clips) == 1 and len(sfm.items) == 16  # 18 centres, 2 held out
    frames_, K, poses = sfm.batch(2)
    assert frames_.shape == (2, 3, 3, 64, 128) and K.shape == (2, 3, 3) and poses.shape == (2, 3, 4, 4)
    assert not torch.allclose(poses[:, 0], poses[:, 1])
    both = VideoTriplets(tmp_path / "data", 0, 128, 64, split="val")
    assert len(both.clips) == 2 and len(both.items) == 4
    with pytest.raises(CvdError, match="no clip"):
        VideoTriplets(tmp_path / "data" / "missing", 0, 128, 64)


@pytest.mark.parametrize("poses_from", ["network", "sfm"])
def test_video_steps_lower_the_loss(room_clip, poses_from):
    torch.manual_seed(0)
    batch = VideoTriplets(room_clip.root, 0, 128, 64, poses_from=poses_from).batch(2, augment=False)
    model, pose_net = PyDNet(), PoseNet() if poses_from == "network" else None
    params = list(model.parameters()) + (list(pose_net.parameters()) if pose_net else [])

    def loss():
        torch.manual_seed(1)  # the same auto-mask noise each step
        return batch_loss("video", model, batch, "cpu", pose_net)

    losses = adam_losses(params, loss, 8)
    assert losses[-1] < 0.95 * losses[0]


def test_train_prior_on_video_resumes_and_writes_weights(room_clip, tmp_path):
    cfg = TrainPriorConfig(data="video", data_dir=room_clip.root, out=tmp_path / "run", steps=2, batch_size=2,
                           width=128, height=64, val_every=1, checkpoint_every=1, threads=1)
    train_prior(cfg, progress=False)
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert "pose_net" in ck and ck["step"] == 2
    cfg.steps = 3
    final = train_prior(cfg, resume=True, progress=False)
    assert np.isfinite(final["video_loss"])
    assert (tmp_path / "run" / "weights.safetensors").is_file()


def test_frame_gap_spaces_the_triplets(room_clip):
    wide = VideoTriplets(room_clip.root, 0, 128, 64, poses_from="sfm", gap=3)
    assert len(wide.items) == 12  # 14 centres (3 .. 16), 2 held out
    frames, _, poses = wide.batch(1, augment=False)
    c, t = wide.items[0]
    clip = wide.clips[c]
    expected = [torch.from_numpy(clip["frames"][k]).permute(2, 0, 1).float() / 255 for k in (t - 3, t, t + 3)]
    assert torch.allclose(frames[0], torch.stack(expected))
    assert torch.allclose(poses[0], torch.from_numpy(clip["poses"][[t - 3, t, t + 3]]))


def test_keep_prior_term_is_zero_at_the_start_and_pulls_back_later(room_clip):
    torch.manual_seed(0)
    batch = VideoTriplets(room_clip.root, 0, 128, 64, poses_from="sfm").batch(2, augment=False)
    model = PyDNet().eval()
    anchor = PyDNet().eval().requires_grad_(False)
    anchor.load_state_dict(model.state_dict())

    def loss(weight):
        torch.manual_seed(1)
        return batch_loss("video", model, batch, "cpu", anchor=anchor, keep_weight=weight).item()

    assert loss(10.0) == pytest.approx(loss(0.0), abs=1e-5)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    assert loss(10.0) > loss(0.0) + 1e-4


@pytest.mark.parametrize("changes", [{"keep_prior": 0.1}, {"keep_prior": -1.0, "init": "w.safetensors"},
                                     {"frame_gap": 0}, {"pose_warmup": -1}])
def test_video_options_are_checked(tmp_path, changes):
    cfg = TrainPriorConfig(data="video", data_dir=tmp_path, out=tmp_path / "run", **changes)
    with pytest.raises(CvdError):
        cfg.validate()


def test_pose_warmup_keeps_the_depth_network_frozen(room_clip, tmp_path):
    torch.manual_seed(0)
    save_weights(PyDNet(), tmp_path / "start.safetensors", {"architecture": "PyDNet"})
    start, _ = read_weights(tmp_path / "start.safetensors")

    def trained(warmup):
        out = tmp_path / f"warmup{warmup}"
        train_prior(TrainPriorConfig(data="video", data_dir=room_clip.root, out=out, steps=2, batch_size=2, width=128,
                                     height=64, val_every=2, threads=1, data_workers=0, pose_warmup=warmup,
                                     init=tmp_path / "start.safetensors"), progress=False)
        return read_weights(out / "weights.safetensors")[0]

    assert all(torch.equal(start[k], w) for k, w in trained(2).items())
    assert not all(torch.equal(start[k], w) for k, w in trained(0).items())


def test_adapting_to_a_clip_improves_depth_on_its_later_frames(tmp_path):
    """The shipped prior, self-supervised with the clip's poses on its first 20 frames, predicts
    the 10 frames after them better (one scale per sequence, as ``cvd eval``).

    How much depends on the clip: with the third default prior, 40 steps gained 15 % on room
    seed 12, 7 % on seed 13 and 0.5 % on seed 11 (the second default: 25 % and 13 % on 12 and 11).
    """
    clip = render_clip(SynthConfig(scene="room", frames=30, width=192, height=128, seed=12), tmp_path / "gt",
                       progress=False)
    copy_frames(clip, tmp_path / "data" / "first", 0, 20)
    later = copy_frames(clip, tmp_path / "later", 20, 30)
    names = later.read_cameras().names
    truth = [later.read_depth(n) for n in names]

    def abs_rel(weights):
        model, _ = load_prior(weights)
        return depth_metrics(predict_depth(model, [later.read_frame(n) for n in names]), truth)["sequence"]["abs_rel"]

    cfg = TrainPriorConfig(data="video", data_dir=tmp_path / "data", out=tmp_path / "run", steps=40, batch_size=4,
                           lr=2e-4, width=192, height=128, val_every=20, poses_from="sfm", frame_gap=2,
                           keep_prior=0.1, init=DEFAULT_WEIGHTS, data_workers=0)
    log = train_prior(cfg, progress=False)
    history = [json.loads(line)["video_loss"] for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert history[-1] < 0.9 * history[0] and log["video_loss"] == history[-1]
    before, after = abs_rel(DEFAULT_WEIGHTS), abs_rel(tmp_path / "run" / "weights.safetensors")
    assert after < 0.95 * before, (before, after)
