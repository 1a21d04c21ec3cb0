"""Device and thread selection shared by every torch stage."""

from __future__ import annotations

import torch

from .errors import CvdError

DEVICES = ("auto", "cpu", "cuda")


def select_device(name: str = "auto", threads: int = 0) -> torch.device:
    """``auto`` uses CUDA when present; ``threads`` > 0 caps CPU threads. Denormal floats are
    flushed to zero: a saturated sigmoid otherwise slows CPU training several-fold."""
    if threads > 0:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    if name not in DEVICES:
        raise CvdError(f"unknown device {name!r}", hint=f"choose one of {', '.join(DEVICES)}")
    if name == "cuda" and not torch.cuda.is_available():
        raise CvdError("--device cuda was asked for but no CUDA device is available", hint="use --device auto or cpu")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)
