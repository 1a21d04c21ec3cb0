"""Pieces both training loops use (``cvd train-prior`` and the fine-tuning stage): the
learning-rate schedule and checkpoints that a killed run cannot leave half-written."""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch

FINAL_LR_SHARE = 0.05  # the cosine decays to this share of the peak


def warmup_cosine(step: int, steps: int, warmup: int, decay_start: int = 0, peak: float = 1.0) -> float:
    """Learning rate of step ``step`` of ``steps``: a linear warm-up to ``peak`` over the first
    ``warmup`` steps, then a cosine from ``peak`` at step ``decay_start`` down to ``FINAL_LR_SHARE``
    of it at the end (``decay_start`` 0: the cosine spans all steps and the warm-up covers its
    start). ``peak`` 1 gives the factor of a base rate."""
    if step < warmup:
        return peak * (step + 1) / warmup
    t = min((step - decay_start) / max(1, steps - decay_start), 1.0)
    return peak * (FINAL_LR_SHARE + (1 - FINAL_LR_SHARE) * 0.5 * (1 + math.cos(math.pi * t)))


def save_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` of ``state`` to ``path`` through a temporary file, so that a run stopped while
    writing keeps its previous checkpoint."""
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, device) -> dict:
    """A checkpoint written by :func:`save_checkpoint`, tensors on ``device``; plain tensors and
    containers only (``weights_only``)."""
    return torch.load(path, map_location=device, weights_only=True)
