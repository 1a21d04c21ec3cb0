"""cvd: consistent video depth from hand-held clips.

Python API (mirrors ``cvd process``)::

    import cvd
    result = cvd.process("clip.mp4", "runs/clip", cvd.load_preset("default"))
"""

__version__ = "0.1.0"
__all__ = ["process", "load_preset", "ProcessConfig", "Result"]


def __getattr__(name):
    """Import the pipeline lazily, so that ``cvd --help`` does not load torch."""
    if name in __all__:
        from . import pipeline
        return getattr(pipeline, name)
    raise AttributeError(f"module 'cvd' has no attribute {name!r}")
