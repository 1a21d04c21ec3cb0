"""Synthetic hand-held clips with exact depth and camera poses."""

from .clip import SynthConfig, render_clip
from .scenes import SCENES, build_scene

__all__ = ["SCENES", "SynthConfig", "build_scene", "render_clip"]
