from collections import Counter

import numpy as np

from cvd.pairs import hierarchical_pairs, overlap_ratio


def _gaps(pairs):
    return dict(sorted(Counter(j - i for i, j in pairs).items()))


def test_hierarchy_starts_a_pair_at_gap_2l_every_2l_minus_1_frames():
    pairs = hierarchical_pairs(60)
    assert _gaps(pairs) == {1: 59, 2: 58, 4: 28, 8: 13, 16: 6, 32: 2}
    assert all(0 <= i < j < 60 for i, j in pairs)
    assert (0, 32) in pairs and (16, 48) in pairs and (8, 40) not in pairs
    assert _gaps(hierarchical_pairs(60, max_gap=8)) == {1: 59, 2: 58, 4: 28, 8: 13}


def test_overlap_ratio_is_shared_points_over_the_smaller_set():
    assert overlap_ratio(np.array([1, 2, 3, 4]), np.array([3, 4, 5])) == 2 / 3
    assert overlap_ratio(np.array([], int), np.array([1])) == 0.0
