"""The fine-tuning's post-processing on small synthetic tensors with a known answer: upsampling,
the depth-edge extremes, the view fusion's agreement test."""

import pytest
import torch

from cvd.finetune.postprocess import EDGE_WINDOW, depth_edge_extremes, fuse_views, sharpen_depth_edges, upsample


def test_upsampling_is_bilinear_between_pixel_centres_and_keeps_a_tensor_of_that_size():
    x = torch.tensor([[[[0.0, 1.0]]]])
    torch.testing.assert_close(upsample(x, (1, 4)), torch.tensor([[[[0.0, 0.25, 0.75, 1.0]]]]))
    assert upsample(x, (1, 2)) is x


def test_sharpening_off_upsamples_the_depth_itself_and_keeps_a_flat_depth():
    depth = torch.tensor([[[1.0, 3.0]]])
    torch.testing.assert_close(sharpen_depth_edges(depth, (1, 4), 0.0), torch.tensor([[[1.0, 1.5, 2.5, 3.0]]]))
    flat = torch.full((2, 4, 6), 2.5)
    torch.testing.assert_close(sharpen_depth_edges(flat, (8, 12), 16.0), torch.full((2, 8, 12), 2.5))


def test_edge_extremes_are_the_window_minimum_and_maximum_beside_a_step():
    """A step from 1 m (columns 0-7) to 4 m (8-15): within half a window of it a pixel sees both
    sides, farther away only its own."""
    depth = torch.ones(1, 8, 16)
    depth[..., 8:] = 4.0
    near, far = depth_edge_extremes(depth, (8, 16))
    reach = EDGE_WINDOW // 2
    columns = torch.arange(16)
    both = (columns >= 8 - reach) & (columns < 8 + reach)
    torch.testing.assert_close(near[0, 0], torch.where(both | (columns < 8), 1.0, 4.0))
    torch.testing.assert_close(far[0, 0], torch.where(both | (columns >= 8), 4.0, 1.0))
    near_up, _ = depth_edge_extremes(depth, (16, 32))  # twice the size, interpolated in log depth:
    # output columns 19 and 20 lie a quarter and three quarters of the way from input column 9 (1 m) to 10 (4 m)
    assert near_up[0, 0, 19].item() == pytest.approx(4**0.25) and near_up[0, 0, 20].item() == pytest.approx(4**0.75)


def test_fusion_averages_the_views_that_agree_within_the_tolerance():
    """Three frames of one camera at constant depth 1, 1.1 and 5: the first two agree within 15 %
    and meet at 1.05, the third keeps its own depth."""
    depth = torch.stack([torch.full((6, 8), d) for d in (1.0, 1.1, 5.0)])
    K = torch.tensor([[8.0, 0, 4], [0, 8.0, 3], [0, 0, 1]]).expand(3, 3, 3)
    poses = torch.eye(4).expand(3, 4, 4)
    fused, views = fuse_views(depth, K, poses, 1, 0.15)
    torch.testing.assert_close(fused, torch.stack([torch.full((6, 8), d) for d in (1.05, 1.05, 5.0)]))
    assert views == pytest.approx(5 / 3, abs=1e-3)
    kept, views = fuse_views(depth, K, poses, 1, 0.05)  # 10 % apart: nothing agrees
    assert torch.equal(kept, depth) and views == 1
