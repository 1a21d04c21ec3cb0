"""Stage 3: hierarchical frame pairs (Consistent Video Depth).

At gap 2^l a pair starts every max(1, 2^(l-1)) frames, so there are about
three pairs per frame instead of a quadratic number. A pair of registered
frames is kept only if enough sparse points are seen in both.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cache import Stage
from .errors import check_settings
from .result import read_json, write_json_atomic
from .sfm import Reconstruction


@dataclass
class PairsConfig:
    """Which frame pairs the flow and the fine-tuning use."""

    max_gap: int | None = None
    """Largest frame gap of a pair (None: up to the clip length)."""
    min_overlap: float = 0.2
    """A pair of registered frames sharing fewer sparse points than this share of the smaller frame's
    count is dropped."""

    def validate(self) -> None:
        """Raise CvdError for settings no clip can satisfy (before any stage runs)."""
        check_settings("pairs", [("max_gap", self.max_gap, self.max_gap is None or self.max_gap >= 1, "none or >= 1"),
                                 ("min_overlap", self.min_overlap, 0 <= self.min_overlap <= 1, "in [0, 1]")])


def hierarchical_pairs(n: int, max_gap: int | None = None) -> list[tuple[int, int]]:
    """All (i, j) pairs of the hierarchy for ``n`` frames, i < j."""
    pairs, level = [], 0
    while 2**level < n and (max_gap is None or 2**level <= max_gap):
        gap, step = 2**level, max(1, 2 ** (level - 1))
        pairs += [(i, i + gap) for i in range(0, n - gap, step)]
        level += 1
    return pairs


def overlap_ratio(points_i: np.ndarray, points_j: np.ndarray) -> float:
    """Shared point ids over the smaller set's size (0 when either is empty)."""
    if len(points_i) == 0 or len(points_j) == 0:
        return 0.0
    return len(np.intersect1d(points_i, points_j)) / min(len(np.unique(points_i)), len(np.unique(points_j)))


def run(rec: Reconstruction, work: Path, cfg: PairsConfig, upstream_key: str) -> tuple[list[tuple[int, int]], str]:
    """Run (or reuse) the pairs stage; returns the kept pairs (indices into rec.cameras.frames)."""
    return Stage(work, "pairs", cfg, upstream_key).run(lambda root: select_pairs(rec, cfg, root), load_pairs)


def load_pairs(root: Path) -> list[tuple[int, int]]:
    """The pairs the stage kept, from its folder."""
    return [tuple(p) for p in read_json(root / "pairs.json", "pairs")["pairs"]]


def select_pairs(rec: Reconstruction, cfg: PairsConfig, root: Path) -> dict:
    """Keep the hierarchy's pairs that share enough sparse points; writes ``root/pairs.json``, returns the summary."""
    frames = rec.cameras.frames
    seen = [rec.points_seen_by(k) for k in range(len(frames))]
    candidates = hierarchical_pairs(len(frames), cfg.max_gap)
    kept, ratios = [], []
    # poses from the flow lift their points pair by pair, so shared points say nothing about overlap there:
    # the flow stage's consistency checks alone decide (cvd/flow_poses.py)
    by_points = rec.summary.get("poses") != "flow"
    for i, j in candidates:
        if not by_points:
            r = float("nan")
        elif frames[i].registered and frames[j].registered:
            r = overlap_ratio(seen[i], seen[j])
            if r < cfg.min_overlap:
                continue
        else:  # interpolated poses: only the nearest neighbours constrain them
            if j - i > 1:
                continue
            r = float("nan")
        kept.append((i, j))
        ratios.append(r)
    write_json_atomic(root / "pairs.json", {"pairs": kept, "overlap": ratios})
    gaps = sorted({j - i for i, j in kept})
    return {"candidates": len(candidates), "pairs": len(kept), "per_frame": len(kept) / max(len(frames), 1), "gaps": gaps}
