"""Overlapping windows of keyframes, for clips with more keyframes than one fine-tuning holds.

Each window is fine-tuned in turn, starting from the previous window's weights, on the pairs that
lie inside it. The SfM map is global, so every window's depth is in the same units (one scale for
the clip); over the keyframes two windows share, the written depth fades linearly from one window's
to the next's. See docs/pipeline.md ("Windows of keyframes").
"""

from __future__ import annotations

import numpy as np


def frame_windows(count: int, size: int, overlap: int) -> list[range]:
    """Windows of ``size`` consecutive frame indices covering ``range(count)``, spread evenly so that
    consecutive ones share at least ``overlap`` frames; one window when ``size`` is 0 or not below
    ``count``. Needs ``0 <= overlap < size``."""
    if size <= 0 or count <= size:
        return [range(count)]
    n = int(np.ceil((count - overlap) / (size - overlap)))
    starts = np.round(np.linspace(0, count - size, n)).astype(int)
    return [range(int(s), int(s) + size) for s in starts]


def blend_weights(windows: list[range], count: int) -> np.ndarray:
    """(len(windows), count) weight of each window's depth in each frame's: 1 where one window holds the
    frame, a linear ramp from one window to the next over the frames they share; each column sums to 1.
    ``windows`` as from :func:`frame_windows` (increasing, each overlapping only its neighbours)."""
    weights = np.zeros((len(windows), count))
    for k, frames in enumerate(windows):
        ramp = np.ones(len(frames))
        if k > 0:
            shared = windows[k - 1].stop - frames.start
            ramp[:shared] = np.arange(1, shared + 1) / (shared + 1)
        if k + 1 < len(windows):
            shared = frames.stop - windows[k + 1].start
            ramp[len(frames) - shared:] = np.minimum(ramp[len(frames) - shared:], np.arange(shared, 0, -1) / (shared + 1))
        weights[k, frames.start:frames.stop] = ramp
    return weights / weights.sum(0, keepdims=True)


def window_owners(windows: list[range], count: int) -> np.ndarray:
    """(count,) index of the window with the largest weight in each frame (the earlier one on a tie):
    the network that predicts depth for what lies near that frame."""
    return np.argmax(blend_weights(windows, count), axis=0)
