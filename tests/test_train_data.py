"""cvd train-prior's data modes: stereo losses, and one real training step of each mode."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from cvd.errors import CvdError
from cvd.losses import relative_l1_loss, stereo_losses, warp_horizontal
from cvd.models.pydnet import PyDNet
from cvd.models.weights import read_weights
from cvd.train_prior import (InProcess, Prefetch, RgbdViews, StereoPairs, SyntheticViews, TrainPriorConfig, WeightAverage,
                             batch_loss,
                             render_sequences, train_prior, validate)
from tests.helpers import adam_losses, render_stereo_drive


def _texture(H: int, W: int, seed: int = 0) -> torch.Tensor:
    """(1, 3, H, W) smooth random texture, constant in the 8 columns at each side (so clamped warps are exact)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.nn.functional.interpolate(torch.rand(1, 3, H // 4, W // 4, generator=g), size=(H, W), mode="bicubic")
    window = torch.ones(W)
    window[:8], window[-8:] = 0, 0
    return (0.5 + (t - 0.5) * window).clamp(0, 1)


def test_stereo_losses_vanish_for_the_true_disparity_and_not_otherwise():
    H, W = 32, 64
    right = _texture(H, W)
    true = torch.full((1, 1, H, W), 3.0 / W)  # 3 pixels
    left = warp_horizontal(right, true)
    perfect = stereo_losses(true, true, left, right)
    assert all(v.item() < 1e-4 for v in perfect.values()), {k: v.item() for k, v in perfect.items()}
    wrong = stereo_losses(true * 2, true * 2, left, right)
    assert wrong["appearance"].item() > 0.01
    mismatched = stereo_losses(true, true * 2, left, right)
    assert mismatched["left_right"].item() > 1e-3
    bumpy = true + 0.02 * torch.rand(1, 1, H, W)
    assert stereo_losses(bumpy, bumpy, left, right)["smoothness"].item() > 0


def _steps_lower_loss(data: str, batch, steps: int = 8) -> tuple[float, float]:
    torch.manual_seed(0)
    model = PyDNet().to(memory_format=torch.channels_last)
    losses = adam_losses(model.parameters(), lambda: batch_loss(data, model, batch, "cpu"), steps)
    return losses[0], losses[-1]


def test_stereo_step_lowers_the_loss(tmp_path):
    root = render_stereo_drive(tmp_path / "kitti", pairs=3, width=192, height=128, seed=7)
    pairs = StereoPairs(root, seed=0, width=128, height=64)
    assert len(pairs.items) == 2  # one of three held out
    first, last = _steps_lower_loss("stereo", pairs.batch(2, augment=False))
    assert last < first


def test_rgbd_step_lowers_the_loss(room_clip):
    views = RgbdViews(room_clip.root, seed=0, width=128, height=64)
    images, depths = views.batch(2)
    assert images.shape == (2, 3, 64, 128) and depths.shape == (2, 64, 128) and (depths > 0).all()
    first, last = _steps_lower_loss("rgbd", (images, depths))
    assert last < first


def test_synthetic_step_lowers_the_loss():
    batch = SyntheticViews(seed=3, width=128, height=64, views_per_scene=4, pool=1).batch(2)
    first, last = _steps_lower_loss("synthetic", batch)
    assert last < first


def test_relative_l1_loss_is_scale_free_and_charges_over_estimates_linearly():
    gt = torch.tensor([[[1.0, 2.0, 4.0]]])
    mask = torch.ones_like(gt, dtype=torch.bool)
    assert relative_l1_loss(3 * gt, gt, mask).item() < 1e-6  # one scale per image is free
    far = gt * torch.tensor([1.0, 1.0, 10.0])  # the median ratio stays 1: |40 - 4| / 4 = 9 on one pixel of three
    assert abs(relative_l1_loss(far, gt, mask).item() - 3.0) < 1e-5
    mask[0, 0, 2] = False  # masked pixels count neither in the error nor in the scale
    assert relative_l1_loss(far, gt, mask).item() < 1e-6


def test_abs_rel_term_adds_to_the_synthetic_loss_and_is_checked(tmp_path):
    torch.manual_seed(0)
    model = PyDNet().to(memory_format=torch.channels_last)
    batch = SyntheticViews(seed=3, width=128, height=64, views_per_scene=4, pool=1).batch(2)
    plain = batch_loss("synthetic", model, batch, "cpu").item()
    assert batch_loss("synthetic", model, batch, "cpu", abs_rel_weight=0.5).item() > plain + 1e-3
    for changes in ({"abs_rel_weight": -1.0}, {"abs_rel_weight": 0.5, "data": "stereo", "data_dir": tmp_path}):
        with pytest.raises(CvdError):
            TrainPriorConfig(**changes).validate()


def test_train_prior_stereo_runs_resumes_and_writes_weights(tmp_path):
    root = render_stereo_drive(tmp_path / "kitti", pairs=3, width=128, height=64, seed=8)
    cfg = TrainPriorConfig(data="stereo", data_dir=root, out=tmp_path / "run", steps=2, batch_size=1, width=128,
                           height=64, val_every=1, checkpoint_every=1, threads=1)
    train_prior(cfg, progress=False)
    cfg.steps = 3
    final = train_prior(cfg, resume=True, progress=False)
    assert np.isfinite(final["stereo_loss"])
    assert (tmp_path / "run" / "weights.safetensors").is_file()


def test_scene_weights_choose_the_rendered_scene_kinds():
    streets = SyntheticViews(seed=5, width=128, height=64, views_per_scene=1, pool=2, scene_weights=(0, 0, 1))
    kinds = set()
    for _ in range(4):
        image, depth = streets.view()
        assert image.shape == (64, 128, 3) and (depth > 0).any()
        kinds |= {renderer.scene.kind for renderer, _ in streets._pool}
    assert kinds == {"street"}
    for weights in ((1.0, 0.0), (0.5, -0.1, 0.6), (0.0, 0.0, 0.0)):
        with pytest.raises(CvdError, match="scene-weights"):
            TrainPriorConfig(scene_weights=weights).validate()


def test_prefetch_hands_out_the_in_process_batches_and_states():
    streams = [SyntheticViews(seed=5, width=128, height=64, views_per_scene=2, pool=1) for _ in range(2)]
    ahead, here = Prefetch(streams[0], 2), InProcess(streams[1], 2)
    try:
        for _ in range(3):
            (x1, d1), (x2, d2) = ahead.batch(), here.batch()
            assert torch.equal(x1, x2) and torch.equal(d1, d2)
            assert ahead.state == here.state
    finally:
        ahead.close()


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def test_prefetch_worker_ends_when_its_parent_is_killed():
    script = ("import time\nfrom cvd.train_prior import Prefetch, SyntheticViews\n"
              "p = Prefetch(SyntheticViews(seed=5, width=128, height=64, views_per_scene=2, pool=1), 1, ahead=1)\n"
              "p.batch()\nprint(p._proc.pid, flush=True)\ntime.sleep(120)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    assert _running(worker)
    parent.kill()  # no chance to close the worker
    parent.wait()
    deadline = time.monotonic() + 60
    while _running(worker) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not _running(worker)


class _Oracle(torch.nn.Module):
    """Predicts the true depth of the validation images it is shown, times a factor per image."""

    def __init__(self, images, depths, factors):
        super().__init__()
        self.table = {float(x.sum()): d * f for x, d, f in zip(images, depths, factors)}

    def predict_depth(self, x):
        return torch.stack([self.table[float(im.sum())] for im in x])


def test_sequence_validation_needs_one_scale_per_sequence():
    seq = render_sequences(64, 64, frames=4, count=6)  # room, orbit, street, room, orbit, street
    assert seq[0].shape == (24, 3, 64, 64) and seq[2].tolist() == [k for k in range(6) for _ in range(4)]
    val = (seq[0][:2], seq[1][:2], *seq)
    steady = validate(_Oracle(seq[0], seq[1], [2.0] * 24), val, "cpu")  # one wrong scale: nothing to see
    assert steady["abs_rel"] < 1e-5 and steady["sequence_abs_rel"] < 1e-5 and steady["sequence_delta1"] == 1.0
    flicker = validate(_Oracle(seq[0], seq[1], [1.0] * 12 + [1.0, 1.6] * 2 + [1.0] * 8), val, "cpu")  # 2nd room only
    assert flicker["abs_rel"] < 1e-5 and flicker["sequence_abs_rel"] > 0.02
    by_kind = flicker["sequence_abs_rel_by_kind"]
    assert by_kind["orbit"] < 1e-5 and by_kind["street"] < 1e-5  # each kind is the mean over its sequences
    assert abs(by_kind["room"] - 3 * flicker["sequence_abs_rel"]) < 1e-6
    assert 0.05 < flicker["sequence_constant_abs_rel"] < 2


def test_synthetic_training_validates_on_sequences_and_keeps_the_best(tmp_path):
    cfg = TrainPriorConfig(out=tmp_path / "run", steps=2, batch_size=1, width=128, height=64, val_every=1,
                           val_views=2, checkpoint_every=1, threads=1, data_workers=0)
    final = train_prior(cfg, progress=False)
    assert 0 < final["sequence_abs_rel"] < 5 and (tmp_path / "run" / "best.safetensors").is_file()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    best = min(log, key=lambda h: h["sequence_abs_rel"])
    meta = read_weights(tmp_path / "run" / "best.safetensors")[1]
    assert meta["steps"] == best["step"] and meta["validation"]["sequence_abs_rel"] == best["sequence_abs_rel"]
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    ckpt["optimizer"]["param_groups"].append(dict(ckpt["optimizer"]["param_groups"][0]))  # an older layout
    torch.save(ckpt, tmp_path / "run" / "checkpoint.pt")
    cfg.steps = 3
    with pytest.raises(CvdError, match="does not match"):
        train_prior(cfg, resume=True, progress=False)


def test_weight_average_moves_by_one_minus_decay():
    torch.manual_seed(0)
    a, b = PyDNet(), PyDNet()
    average = WeightAverage(a, decay=0.75)
    average.update(b)
    for p, q, r in zip(average.model.parameters(), a.parameters(), b.parameters()):
        assert torch.allclose(p, 0.75 * q + 0.25 * r, atol=1e-6)


def test_training_with_ema_saves_and_resumes_the_average(tmp_path, room_clip):
    cfg = TrainPriorConfig(data="rgbd", data_dir=room_clip.root, out=tmp_path / "run", steps=2, batch_size=1,
                           width=128, height=64, val_every=1, val_views=2, checkpoint_every=1, threads=1,
                           data_workers=0, ema=0.5)
    train_prior(cfg, progress=False)
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    saved, meta = read_weights(tmp_path / "run" / "weights.safetensors")
    assert meta["ema"] == 0.5
    moved = [k for k in saved if not torch.equal(ckpt["ema"][k], ckpt["model"][k])]
    assert moved  # the average lags the trained weights ...
    assert all(torch.allclose(saved[k], ckpt["ema"][k], atol=1e-2, rtol=1e-2) for k in saved)  # ... and is what ships
    cfg.steps = 3
    train_prior(cfg, resume=True, progress=False)
    assert torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["step"] == 3
    with pytest.raises(CvdError):
        TrainPriorConfig(ema=1.0).validate()
