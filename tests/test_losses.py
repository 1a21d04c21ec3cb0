"""The CVD geometric losses and flow triangulation, on hand-computed and rendered scenes."""

import math

import numpy as np
import torch

from cvd.geometry import inverse_depth_normal_terms, relative_pose, rigid_flow, triangulate_flow
from cvd.losses import geometric_pair_losses, robust
from cvd.models.base import disparity_to_depth
from cvd.models.pydnet import PyDNet


def _tiny_pair(flow_x: float):
    """4x4 frames, fx = fy = 2, constant depth 2 in i and 4 in j, camera j moved by x = -0.5."""
    K = torch.tensor([[[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]]])
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = 0.5  # j_from_i: points move +0.5 in x, so pixels move fx * 0.5 / 2 = 0.5 px
    depth_i, depth_j = torch.full((1, 4, 4), 2.0), torch.full((1, 4, 4), 4.0)
    flow = torch.zeros(1, 4, 4, 2)
    flow[..., 0] = flow_x
    return depth_i, depth_j, flow, torch.ones(1, 4, 4, dtype=torch.bool), K, T


def test_losses_match_hand_computed_values():
    depth_i, depth_j, flow, mask, K, T = _tiny_pair(0.8)
    spatial, disparity, valid = geometric_pair_losses(depth_i, depth_j, flow, mask, K, K, T)
    # reprojection lands 0.5 px right, the flow says 0.8: 0.3 px everywhere
    assert torch.allclose(spatial, torch.tensor([0.3]), atol=1e-5)
    # fx * |1/z - 1/D_j| = 2 * |1/2 - 1/4|
    assert torch.allclose(disparity, torch.tensor([0.5]), atol=1e-5)
    # flow-displaced points beyond the last column are left out: x + 0.8 <= 3 keeps columns 0..2
    assert valid[0].sum() == 12 and not valid[0, :, 3].any()
    s_rob, d_rob, _ = geometric_pair_losses(depth_i, depth_j, flow, mask, K, K, T, robust_scale=2.0)
    assert math.isclose(s_rob.item(), 2 * math.log1p(0.3 / 2), rel_tol=1e-5)
    assert math.isclose(d_rob.item(), 2 * math.log1p(0.5 / 2), rel_tol=1e-5)
    assert torch.equal(robust(torch.tensor([5.0]), 0.0), torch.tensor([5.0]))


def test_masked_pixels_are_ignored():
    depth_i, depth_j, flow, mask, K, T = _tiny_pair(0.8)
    flow[0, 0, 0] = torch.tensor([-0.4, 0.0])  # an outlier at one pixel ...
    mask[0, 0, 0] = False  # ... masked by the flow checks
    spatial, _, _ = geometric_pair_losses(depth_i, depth_j, flow, mask, K, K, T)
    assert torch.allclose(spatial, torch.tensor([0.3]), atol=1e-5)


def _gt_pair(clip, i: int, j: int):
    cams = clip.read_cameras()
    fi, fj = cams.frames[i], cams.frames[j]
    d_i = torch.from_numpy(clip.read_depth(fi.name))[None]
    d_j = torch.from_numpy(clip.read_depth(fj.name))[None]
    K_i = torch.tensor(fi.K, dtype=torch.float32)[None]
    K_j = torch.tensor(fj.K, dtype=torch.float32)[None]
    T = relative_pose(torch.tensor(fi.cam_from_world, dtype=torch.float32)[None],
                      torch.tensor(fj.cam_from_world, dtype=torch.float32)[None])
    return d_i, d_j, K_i, K_j, T


def test_losses_vanish_for_ground_truth(room_clip):
    d_i, d_j, K_i, K_j, T = _gt_pair(room_clip, 3, 7)
    flow, _, visible = rigid_flow(d_i, d_j, K_i, K_j, T)
    assert visible.float().mean() > 0.5
    spatial, disparity, valid = geometric_pair_losses(d_i, d_j, flow, visible, K_i, K_j, T)
    assert valid.sum() > 0.5 * visible.sum()
    assert spatial.item() < 1e-3 and disparity.item() < 1e-2
    # a wrong depth scale in frame i breaks both terms
    spatial2, disparity2, _ = geometric_pair_losses(1.3 * d_i, d_j, flow, visible, K_i, K_j, T)
    assert spatial2.item() > 0.1 and disparity2.item() > 0.1


def test_triangulation_recovers_ground_truth_depth(room_clip):
    d_i, d_j, K_i, K_j, T = _gt_pair(room_clip, 2, 10)
    flow, _, visible = rigid_flow(d_i, d_j, K_i, K_j, T)
    depth, parallax = triangulate_flow(flow, K_i, K_j, T)
    ok = visible & (parallax > 0.5)
    assert ok.float().mean() > 0.3
    rel = ((depth - d_i).abs() / d_i)[ok]
    assert rel.median() < 1e-3 and rel.max() < 0.05


def test_inverse_depth_terms_match_hand_computed_values():
    _, _, flow, _, K, T = _tiny_pair(0.5)
    _, ab, bb = inverse_depth_normal_terms(flow, K, K, T)
    # a 0.5 px shift for a 0.5 baseline at fx = 2: inverse depth 0.5; bb = (fx * tx)^2 = 1
    assert torch.allclose(ab / bb, torch.full_like(ab, 0.5), atol=1e-5)
    assert torch.allclose(bb, torch.ones_like(bb), atol=1e-5)
    _, ab0, _ = inverse_depth_normal_terms(torch.zeros_like(flow), K, K, T)  # no flow: a point at infinity
    assert ab0.abs().max() < 1e-6


def test_inverse_depth_terms_recover_ground_truth_also_at_low_parallax(room_clip):
    d_i, d_j, K_i, K_j, T = _gt_pair(room_clip, 2, 3)  # neighbours: little parallax
    flow, _, visible = rigid_flow(d_i, d_j, K_i, K_j, T)
    aa, ab, bb = inverse_depth_normal_terms(flow, K_i, K_j, T)
    _, parallax = triangulate_flow(flow, K_i, K_j, T)
    ok = visible & (bb > 1e-3)
    assert ok.float().mean() > 0.5 and (ok & (parallax < 0.5)).sum() > 100
    rel = ((ab / bb - 1 / d_i).abs() * d_i)[ok]
    assert rel.median() < 1e-3 and rel.max() < 0.05
    assert (aa - ab**2 / bb)[ok].median() < 1e-4  # exact flow: no residual (squared pixels)


def test_gradients_reach_the_network(room_clip):
    torch.manual_seed(0)
    net = PyDNet()
    img = torch.from_numpy(np.stack([room_clip.read_frame(f.name) for f in room_clip.read_cameras().frames[3:8:4]]))
    img = img.permute(0, 3, 1, 2).float() / 255
    depth = disparity_to_depth(net.predict_disparity(img))[:, 0]
    d_i, d_j, K_i, K_j, T = _gt_pair(room_clip, 3, 7)
    flow, _, visible = rigid_flow(d_i, d_j, K_i, K_j, T)
    spatial, disparity, _ = geometric_pair_losses(depth[:1], depth[1:], flow, visible, K_i, K_j, T)
    (spatial + 0.1 * disparity).sum().backward()
    first = net.encoder[0][0][0].weight.grad
    last = net.decoders[0][-1][0].weight.grad
    assert first is not None and first.abs().sum() > 0 and last.abs().sum() > 0
