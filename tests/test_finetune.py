"""Pieces of the fine-tuning stage: the prior's disparity fit, the far-field bound, the warm-start schedule."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cvd.device import autocast_dtype, native_bf16, task_threads
from cvd.errors import CvdError
from cvd.finetune import FinetuneConfig
from cvd.finetune.objective import network_depth
from cvd.finetune.postprocess import (EDGE_MIN_RATIO, depth_edge_extremes, fuse_views, fuse_views_in_chunks,
                                      pick_edge_depths, sharpen_depth_edges)
from cvd.finetune.targets import (far_field_bound, fit_inverse_depth, guided_fill, pose_flow_residual,
                                  triangulated_targets)
from cvd.finetune.trainer import (LossSpikeGuard, epoch_pair_ids, frames_backward, warm_start_lr,
                                  warm_start_step_count)
from cvd.geometry import depth_seen_from_other_view, relative_pose, rigid_flow
from cvd.models.pydnet import PyDNet
from cvd.pairs import hierarchical_pairs
from cvd.synth import SynthConfig, render_clip


def test_prior_fit_recovers_scale_and_shift_in_disparity():
    torch.manual_seed(0)
    prior = 0.5 + 4 * torch.rand(32, 48)
    depth = 1.0 / (2.0 / prior + 0.1)
    mask = torch.rand(32, 48) < 0.5
    fitted = fit_inverse_depth(prior, torch.where(mask, depth, torch.nan), mask)
    torch.testing.assert_close(fitted, depth, rtol=1e-4, atol=1e-5)  # also where the mask is off
    few = torch.zeros_like(mask)
    few[0, :10] = True
    assert torch.equal(fit_inverse_depth(prior, depth, few), prior)  # too few pixels: unchanged
    assert torch.equal(fit_inverse_depth(prior, 1.0 / (-1.0 / prior + 5), mask), prior)  # reversed order: unchanged


def test_guided_fill_gives_untrusted_pixels_the_depth_of_their_colour():
    """A dark region at 2 m meets a bright one at 8 m; a band of untrusted pixels straddles the
    edge. Each untrusted pixel takes its own side's depth, not a blend; a region with no trusted
    pixel of its colour keeps the fallback."""
    H, W = 40, 64
    image = torch.zeros(3, H, W)
    image[:, :, W // 2:] = 1.0
    depth = torch.where(torch.arange(W) < W // 2, 2.0, 8.0).expand(H, W).clone()
    mask = torch.ones(H, W, dtype=torch.bool)
    mask[:, W // 2 - 6:W // 2 + 6] = False
    fallback = torch.full((H, W), 5.0)
    filled = guided_fill(image, torch.where(mask, depth, torch.nan), mask, fallback, 32.0, 8.0)
    torch.testing.assert_close(filled, depth, rtol=0.01, atol=0)
    dark_only = mask & (torch.arange(W) < W // 2)
    filled = guided_fill(image, depth, dark_only, fallback, 32.0, 8.0)
    torch.testing.assert_close(filled[:, :W // 2], depth[:, :W // 2], rtol=0.01, atol=0)
    assert torch.equal(filled[:, W // 2:], fallback[:, W // 2:])


@pytest.mark.parametrize("bad", [{"fill_lambda": -1.0}, {"fill_sigma_color": 0.0}, {"refine_channels": -1},
                                 {"fuse_max_gap": -1}, {"fuse_tolerance": 0.0}, {"fuse_rounds": 0}, {"anchor_weight": -0.5},
                                 {"prior_weight": -1.0}, {"edge_steepness": -1.0}, {"edge_pick_gap": -1},
                                 {"edge_pick_margin": 1.0}])
def test_fill_refiner_fusion_and_weight_settings_are_checked(bad):
    with pytest.raises(CvdError, match="fill_|refine_channels|fuse_|_weight|edge_steepness|edge_pick"):
        FinetuneConfig(**bad).validate()


def test_epochs_train_on_the_pairs_at_least_the_minimum_gap_apart():
    pairs = hierarchical_pairs(20)  # gaps 1, 2, 4, 8, 16
    gaps = np.array([j - i for i, j in pairs])
    assert np.array_equal(epoch_pair_ids(pairs, 1), np.arange(len(pairs)))
    two = epoch_pair_ids(pairs, 2)
    assert np.array_equal(two, np.flatnonzero(gaps >= 2)) and len(two) == len(pairs) - 19
    assert np.array_equal(epoch_pair_ids(pairs, 5), np.flatnonzero(gaps >= 8))
    assert np.array_equal(epoch_pair_ids(pairs, 64), np.flatnonzero(gaps == 16))  # none that far: the longest
    assert np.array_equal(epoch_pair_ids([(0, 1), (3, 4)], 2), [0, 1])
    with pytest.raises(CvdError, match="epoch_min_gap"):
        FinetuneConfig(epoch_min_gap=0).validate()


def test_a_negative_camera_check_threshold_is_refused():
    with pytest.raises(CvdError, match="max_flow_residual_px"):
        FinetuneConfig(max_flow_residual_px=-1.0).validate()
    FinetuneConfig(max_flow_residual_px=0.0).validate()  # 0 turns the check off


def test_warm_start_lr_warms_up_then_decays_to_five_percent():
    steps, peak = 300, 3e-3
    lrs = [warm_start_lr(s, steps, peak) for s in range(steps)]
    assert lrs[0] == pytest.approx(peak / 30) and lrs[29] == pytest.approx(peak)
    assert all(a <= b for a, b in zip(lrs[:30], lrs[1:30]))  # warm-up rises
    assert all(a >= b for a, b in zip(lrs[30:], lrs[31:]))  # then falls
    assert lrs[-1] == pytest.approx(0.05 * peak, rel=1e-3)
    short = [warm_start_lr(s, 20, peak) for s in range(20)]  # a short warm start stays gentler
    assert max(short) == pytest.approx(peak * 20 / 150) and short[-1] < 0.1 * max(short)


def test_loss_spike_guard_rolls_back_to_the_best_window_at_a_third_of_the_rate():
    model = torch.nn.Linear(3, 1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    guard = LossSpikeGuard(model, opt, window=5, factor=1.5, max_restarts=1)

    def steps(losses, start):
        done = start
        for loss in losses:
            model(torch.ones(1, 3)).sum().backward()
            opt.step()
            done = guard.update(loss, done + 1)
        return done

    assert steps([1.0] * 5 + [0.8] * 5, 0) == 10  # improving windows: no rollback
    best = {k: v.clone() for k, v in model.state_dict().items()}
    assert steps([1.1] * 5, 10) == 15  # worse than the best, within 1.5x: go on
    assert torch.equal(opt.state_dict()["state"][0]["step"], torch.tensor(15.0))
    assert steps([1.3] * 5, 15) == 10  # above 1.5 x 0.8: back to the end of the best window
    assert guard.restarts == 1 and guard.lr_scale == pytest.approx(1 / 3)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, best[k])
    assert torch.equal(opt.state_dict()["state"][0]["step"], torch.tensor(10.0))
    with pytest.raises(CvdError, match="climbed again") as err:
        steps([1.3] * 5, 10)
    assert err.value.code == 3


@pytest.fixture(scope="module")
def street_gt(tmp_path_factory):
    """A rendered street (sky at 350 m) as far_field_bound reads a clip: ground-truth flow of
    every pair up to gap 8, and the ground-truth depth."""
    clip = render_clip(SynthConfig(scene="street", frames=12, width=160, height=96, seed=17),
                       tmp_path_factory.mktemp("street"))
    cams = clip.read_cameras()
    depth = torch.from_numpy(np.stack([clip.read_depth(f.name) for f in cams.frames]))
    K = torch.tensor(np.stack([f.K for f in cams.frames]), dtype=torch.float32)
    poses = torch.tensor(np.stack([f.cam_from_world for f in cams.frames]), dtype=torch.float32)
    pairs = [(i, j) for i in range(12) for j in range(i + 1, 12) if j - i in (1, 2, 4, 8)]
    flows, masks = [], []
    for i, j in pairs:
        for a, b in ((i, j), (j, i)):
            flow, _, visible = rigid_flow(depth[a][None], depth[b][None], K[a][None], K[b][None],
                                          relative_pose(poses[a][None], poses[b][None]))
            flows.append(flow[0])
            masks.append(visible[0])
    view = SimpleNamespace(pairs=pairs, poses=poses, K=K, flows=torch.stack(flows), masks=torch.stack(masks),
                           prior=torch.ones_like(depth), flow_scale=1.0)
    return view, depth


def test_edge_sharpening_makes_a_blurred_step_steep_and_leaves_a_ramp():
    """A near box edge blurred over 3 working pixels (1 m to 3 m): upsampled 3x, plain bilinear
    leaves a band of pixels between the surfaces; sharpened, the band is narrower and the plateaus
    stay. A ramp of depth over the same span stays what bilinear gives."""
    x = torch.arange(40, dtype=torch.float32)
    step = torch.exp(math.log(3.0) * ((x - 18) / 3).clamp(0, 1))[None, None].expand(1, 10, 40)
    size = (30, 120)
    plain = sharpen_depth_edges(step, size, 0.0)
    assert torch.allclose(plain, F.interpolate(step[:, None], size=size, mode="bilinear", align_corners=False)[:, 0])
    sharp = sharpen_depth_edges(step, size, 16.0)
    between = lambda d: ((d > 1.1) & (d < 2.7)).sum().item()
    assert between(sharp) < 0.5 * between(plain)
    assert torch.allclose(sharp[:, :, :45], plain[:, :, :45]) and torch.allclose(sharp[:, :, -45:], plain[:, :, -45:])
    ramp = torch.exp(0.05 * x)[None, None].expand(1, 10, 40)  # 1.22x over the 5-pixel window
    inner = (slice(None), slice(None), slice(9, -9))  # the window is cut at the border
    steep_ramp, plain_ramp = sharpen_depth_edges(ramp, size, 16.0), sharpen_depth_edges(ramp, size, 0.0)
    assert ((steep_ramp - plain_ramp).abs() / plain_ramp)[inner].max() < 2e-3


def test_edge_picking_puts_soft_depth_edges_where_the_frames_colours_say(tmp_path):
    """Rendered orbit frames with their true depth at a third of the resolution, upsampled
    bilinearly: at the objects' outlines many pixels float between the surfaces. Picking the near
    or far side by the neighbouring frames' colours puts many of them on the right surface and
    leaves every pixel off the edges as it was. On the true depth it changes little: the
    background seen through a narrow gap, hidden from the views on both sides, is where it
    errs (docs/notes/2026-12-21-edge-picking.md)."""
    clip = render_clip(SynthConfig(scene="orbit", frames=30, width=192, height=108, seed=23), tmp_path / "orbit",
                       progress=False)
    cams = clip.read_cameras()
    depth = torch.from_numpy(np.stack([clip.read_depth(f.name) for f in cams.frames]))
    images = torch.from_numpy(np.stack([clip.read_frame(f.name) for f in cams.frames])).permute(0, 3, 1, 2)
    K, poses = torch.from_numpy(cams.intrinsics()).float(), torch.from_numpy(cams.poses()).float()
    size = depth.shape[-2:]
    work = F.interpolate(depth[:, None], size=(36, 64), mode="area")[:, 0]
    soft = sharpen_depth_edges(work, size, 0.0)
    near, far = depth_edge_extremes(work, size)
    edge = far > EDGE_MIN_RATIO * near
    picked, share = pick_edge_depths(soft, near, far, images, K, poses, 4, 0.2)
    wrong = lambda d: (torch.maximum(d / depth, depth / d) > 1.25)[edge].float().mean().item()
    assert edge.float().mean() > 0.05 and wrong(soft) > 0.05
    assert wrong(picked) < 0.75 * wrong(soft)
    assert 0 < share <= edge.float().mean()
    assert torch.equal(picked[~edge], soft[~edge])
    assert pick_edge_depths(depth, near, far, images, K, poses, 4, 0.2)[1] < 0.01  # the true depth: mostly kept
    assert torch.equal(pick_edge_depths(soft, near, far, images, K, poses, 0, 0.2)[0], soft)  # no views: unchanged


def test_view_fusion_averages_out_noise_and_keeps_what_disagrees(street_gt):
    """The true depth moved into a neighbour's camera is that camera's true depth, so fusing it
    changes nothing; independent noise per frame shrinks; a frame's wrong blob stays its own
    (the neighbours disagree beyond the tolerance) and does not leak into the neighbours."""
    clip, depth = street_gt
    K, poses = clip.K, clip.poses
    z, valid = depth_seen_from_other_view(depth[3:4], depth[4:5], K[3:4], K[4:5], relative_pose(poses[3:4], poses[4:5]))
    assert valid.float().mean() > 0.8
    assert ((z - depth[3:4]).abs() / depth[3:4])[valid].median() < 1e-3
    fused, views = fuse_views(depth, K, poses, 4, 0.1)
    assert views > 3
    assert ((fused - depth).abs() / depth).median() < 1e-3
    torch.manual_seed(0)
    noisy = depth * (1 + 0.03 * torch.randn_like(depth))
    fused, _ = fuse_views(noisy, K, poses, 4, 0.1)
    error = lambda d: ((d - depth).abs() / depth).mean()
    assert error(fused) < 0.6 * error(noisy)
    again, _ = fuse_views(noisy, K, poses, 4, 0.1, rounds=3)  # later rounds average the averages further
    assert error(again) < 0.8 * error(fused)
    for chunk in (1, 3, len(depth)):  # frames moved a few at a time, for memory: the same result
        assert torch.equal(fuse_views(noisy, K, poses, 4, 0.1, rounds=3, chunk=chunk)[0], again)
    assert torch.equal(fuse_views(fused, K, poses, 4, 0.1)[0], fuse_views(noisy, K, poses, 4, 0.1, rounds=2)[0])
    wrong = depth.clone()
    wrong[5, 20:40, 60:100] *= 2
    fused, _ = fuse_views(wrong, K, poses, 4, 0.1)
    blob = (slice(20, 40), slice(60, 100))
    kept = (fused[5][blob] - wrong[5][blob]).abs() <= 1e-4 * wrong[5][blob]
    assert kept.float().mean() > 0.9  # the rest agrees by chance with a surface twice as far
    assert ((fused[[4, 6]] - depth[[4, 6]]).abs() / depth[[4, 6]]).max() < 0.11  # nothing beyond the tolerance
    same, views = fuse_views(noisy, K, poses, 0, 0.1)
    assert torch.equal(same, noisy) and views == 1


def test_view_fusion_in_chunks_of_frames_is_the_fusion_of_all_frames(street_gt):
    """Each chunk takes the frames its result depends on, so a long clip fuses like a short one."""
    clip, depth = street_gt
    torch.manual_seed(0)
    noisy = (depth * (1 + 0.03 * torch.randn_like(depth))).numpy()
    whole, views = fuse_views(torch.from_numpy(noisy), clip.K, clip.poses, 2, 0.1, rounds=2)
    assert len(noisy) > 3 + 2 * (2 * 2)  # frames beyond the reach of a chunk and its margins
    for chunk in (1, 3):
        out = np.zeros_like(noisy)
        mean_views = fuse_views_in_chunks(noisy, out, clip.K, clip.poses, 2, 0.1, 2, chunk)
        assert np.allclose(out, whole.numpy(), rtol=1e-6, atol=0) and mean_views > 1


def test_pose_flow_residual_is_zero_for_exact_flow_and_grows_with_wrong_poses(street_gt):
    clip, _ = street_gt
    assert pose_flow_residual(clip) < 0.02  # exact flow: 0
    turned = clip.poses.clone()
    g = torch.Generator().manual_seed(0)
    for k in range(len(turned)):
        axis = torch.randn(3, generator=g)
        angle = np.radians(0.5) * axis / axis.norm()
        turn = torch.linalg.matrix_exp(torch.tensor([[0.0, -angle[2], angle[1]], [angle[2], 0, -angle[0]],
                                                     [-angle[1], angle[0], 0]]))
        turned[k, :3] = turn @ turned[k, :3]
    assert pose_flow_residual(SimpleNamespace(**{**vars(clip), "poses": turned})) > 1.0  # 0.5 degree at 160x96: 1.6 px


def test_a_resumed_guard_keeps_counting_its_restarts():
    model = torch.nn.Linear(3, 1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    guard = LossSpikeGuard(model, opt, lr_scale=1 / 9, restarts=2, window=2, factor=1.5, max_restarts=2)
    assert guard.update(1.0, 1) == 1 and guard.update(1.0, 2) == 2  # the best window
    guard.update(2.0, 3)
    with pytest.raises(CvdError, match="after 2 restarts"):
        guard.update(2.0, 4)


def test_far_field_bound_is_a_lower_bound_that_reaches_the_sky(street_gt):
    clip, depth = street_gt
    bound = far_field_bound(clip, FinetuneConfig(far_sigma_px=0.2))
    seen = bound > 0
    assert seen.float().mean() > 0.8  # pixels in fewer than 3 pair directions get no bound
    assert ((bound <= 1.001 * depth) | ~seen).float().mean() > 0.999  # never nearer than the truth
    sky = seen & (depth > 300)
    assert sky.float().mean() > 0.05
    assert bound[sky].median() > 50  # far beyond what triangulation trusts (tens of metres)
    assert far_field_bound(clip, FinetuneConfig(far_sigma_px=0)) is None


def test_far_field_estimate_without_sigmas_finds_the_sky(street_gt):
    """far_sigmas = 0 takes the least-squares inverse depth itself: with exact flow it is the
    true depth, also at 350 m, where the default 2-sigma bound stays far nearer."""
    clip, depth = street_gt
    estimate = far_field_bound(clip, FinetuneConfig(far_sigmas=0.0))
    bound = far_field_bound(clip, FinetuneConfig())
    sky = (estimate > 0) & (depth > 300)
    assert sky.float().mean() > 0.05
    ratio = (estimate[sky].clamp_max(1e4) / depth[sky]).median()
    assert 0.9 < ratio < 1.1
    assert bound[sky].median() < 0.8 * estimate[sky].clamp_max(1e4).median()


def test_far_field_target_keeps_the_prior_as_far_as_its_scale_says(street_gt):
    """An expanding prior (depth^1.2) makes the disparity fit's shift positive, which caps the
    fitted prior's depth at 1 / shift; where the prior, scaled by its median ratio to the
    triangulated depth, is far (the sky), the target is at least that scaled prior."""
    clip, depth = street_gt
    prior = 5 * (depth / 5) ** 1.2
    view = SimpleNamespace(**{**vars(clip), "prior": prior, "images": torch.zeros(len(depth), 3, *depth.shape[-2:])})
    cfg = FinetuneConfig()
    target, trusted = triangulated_targets(view, cfg)
    sky = (depth > 300) & ~trusted
    assert sky.float().mean() > 0.05
    for k in range(len(depth)):
        ratio = (target[k][trusted[k]] / prior[k][trusted[k]]).median()
        assert (target[k][sky[k]] >= 0.999 * ratio * prior[k][sky[k]]).all()
        affine = fit_inverse_depth(prior[k], target[k], trusted[k])
        assert (affine[sky[k]] < 0.9 * ratio * prior[k][sky[k]]).float().mean() > 0.9  # the cap the rule lifts


def test_confident_flow_fit_becomes_the_target_where_triangulation_gives_none(street_gt):
    """With exact flow, the pixels that no single pair triangulates (too little parallax) but
    whose least-squares fit over all pairs is sure to within fit_max_std take the fit as their
    trusted target: the true depth, where the constant prior's fill is far off."""
    clip, depth = street_gt
    view = SimpleNamespace(**{**vars(clip), "images": torch.zeros(len(depth), 3, *depth.shape[-2:])})
    target, trusted = triangulated_targets(view, FinetuneConfig(fit_max_std=0))
    sure_target, sure_trusted = triangulated_targets(view, FinetuneConfig(fit_max_std=0.2))
    assert torch.equal(sure_target[trusted], target[trusted]) and sure_trusted[trusted].all()
    added = sure_trusted & ~trusted
    assert added.float().mean() > 0.003  # mostly 30-100 m
    error = lambda d: ((d[added] - depth[added]).abs() / depth[added]).median()
    assert error(sure_target) < 0.01 < 0.1 < error(target)


@pytest.mark.parametrize("bad", [{"far_sigma_px": -0.1}, {"far_sigmas": -1.0}, {"far_max_ratio": 1.5},
                                 {"fit_max_std": -0.1}])
def test_far_field_settings_are_checked(bad):
    with pytest.raises(CvdError, match="far_|fit_"):
        FinetuneConfig(**bad).validate()


def test_the_warm_start_takes_at_most_its_steps_per_frame():

    cfg = FinetuneConfig(warm_start_steps_per_frame=40)  # 1500 steps, at most 40 per frame
    assert [warm_start_step_count(cfg, n) for n in (12, 16, 37, 38, 300)] == [480, 640, 1480, 1500, 1500]
    assert warm_start_step_count(FinetuneConfig(), 12) == 1500  # off by default
    assert warm_start_step_count(FinetuneConfig(warm_start_steps=0, warm_start_steps_per_frame=40), 12) == 0
    with pytest.raises(CvdError, match="warm_start_steps_per_frame"):
        FinetuneConfig(warm_start_steps_per_frame=-1).validate()


def test_precision_setting_picks_the_autocast_dtype():
    cpu = torch.device("cpu")
    assert autocast_dtype("fp32", cpu) is None
    assert autocast_dtype("bf16", cpu) is torch.bfloat16
    assert autocast_dtype("auto", cpu) is (torch.bfloat16 if native_bf16(cpu) else None)
    with pytest.raises(CvdError, match="precision"):
        autocast_dtype("fp16", cpu)
    with pytest.raises(CvdError, match="finetune.precision"):
        FinetuneConfig(precision="half").validate()


def test_the_instruction_set_names_the_vector_level_and_bf16_support(monkeypatch):
    """Reports put the instruction set next to every time: AVX2-only laptops and AMX servers
    differ several-fold, and "auto" precision trains in bfloat16 exactly where it says BF16 or AMX."""
    from cvd.device import cpu_instruction_set, machine_summary

    isa = cpu_instruction_set()
    assert isa.split(" + ")[0] in {"AVX2", "AVX-512", "DEFAULT", "VSX", "ZVECTOR", "SVE256"}
    assert (" + " in isa) == native_bf16(torch.device("cpu"))
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert cpu_instruction_set() == "AVX-512 + AMX"
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert cpu_instruction_set() == "AVX-512"
    summary = machine_summary(None)
    assert summary["device"] == "cpu" and summary["cpu"] and summary["threads"] >= 1


def test_bf16_training_pass_gives_float32_depth_near_the_float32_pass_with_gradients():
    torch.manual_seed(0)
    model = PyDNet()
    images = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        exact = network_depth(model, images, 2.0)
    mixed = network_depth(model, images, 2.0, torch.bfloat16)
    assert exact.dtype == mixed.dtype == torch.float32 and mixed.shape == (2, 64, 96)
    error = ((mixed.detach() - exact).abs() / exact)
    assert float(error.max()) < 0.02 and float(error.mean()) > 0  # bfloat16 keeps 8 bits of mantissa
    mixed.mean().backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_frames_in_threads_give_the_loss_and_gradient_of_one_pass_over_all_frames():
    """The warm start runs its frames' passes side by side in threads on a CPU; the optimiser must
    see the same step as from one batched pass."""
    torch.manual_seed(0)
    model = PyDNet()
    model.add_refiner(8)
    params = [p for p in model.parameters() if p.requires_grad]
    images, target = torch.rand(3, 3, 64, 128), torch.rand(3, 64, 128) + 1

    def frame_loss(idx):
        return (torch.log(network_depth(model, images[idx], 1.0)) - torch.log(target[idx])).abs().mean()

    idx = torch.tensor([2, 0])
    batched = frames_backward(frame_loss, idx, params, None)
    expected = [p.grad.clone() for p in params]
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with task_threads(torch.device("cpu"), 2) as pool:
            assert pool is not None and torch.get_num_threads() == 1
            split = frames_backward(frame_loss, idx, params, pool)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    assert torch.allclose(split, batched, rtol=1e-5)
    for p, g in zip(params, expected):
        assert torch.allclose(p.grad, g, rtol=1e-3, atol=1e-7)
        assert p.grad.stride() == p.stride()  # fused Adam reads gradient and weight in one memory order
    assert sum(float(g.abs().sum()) for g in expected) > 0


def test_task_threads_are_for_several_tasks_on_a_cpu_only_and_open_anew_each_time():
    threads = torch.get_num_threads()
    for device, tasks in ((torch.device("cuda"), 2), (torch.device("cpu"), 1)):
        with task_threads(device, tasks) as pool:
            assert pool is None and torch.get_num_threads() == threads
    torch.set_num_threads(2)
    try:
        for _ in range(2):  # a clip in windows runs one warm start after another in one process
            with task_threads(torch.device("cpu"), 2) as pool:
                assert pool.submit(torch.get_num_threads).result() == 1
    finally:
        torch.set_num_threads(threads)
