"""cvd: consistent video depth from hand-held clips."""

__version__ = "0.1.0"
