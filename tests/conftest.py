"""Shared fixtures: small rendered clips with exact ground truth."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from cvd.result import Cameras, ResultFolder
from cvd.synth import SynthConfig, render_clip

SHARED_REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def room_clip(tmp_path_factory) -> ResultFolder:
    """20 frames of a rendered room at 160x96."""
    return render_clip(SynthConfig(scene="room", frames=20, width=160, height=96, seed=11),
                       tmp_path_factory.mktemp("room") / "gt", progress=False)


def copy_result(src: ResultFolder, dst: Path, depth_fn=None, pose_fn=None) -> ResultFolder:
    """A copy of ``src`` whose depth maps / poses are transformed per frame."""
    out = ResultFolder(dst)
    shutil.copytree(src.frames_dir, out.frames_dir)
    cams = src.read_cameras()
    for k, f in enumerate(cams.frames):
        d = src.read_depth(f.name)
        out.write_depth(f.name, depth_fn(k, d) if depth_fn else d)
        if pose_fn:
            f.cam_from_world = pose_fn(k, f.cam_from_world)
    out.write_cameras(Cameras(cams.width, cams.height, cams.units, cams.frames))
    out.write_report({"status": "complete"})
    return out


def real_clip(name: str) -> Path:
    path = SHARED_REAL / name
    if not path.exists():
        pytest.skip(f"real clip {path} is absent (shared data folder not mounted)")
    return path


@pytest.fixture
def rng():
    return np.random.default_rng(0)
