"""Progress bars that draw on a terminal and write one plain line at most every 30 s elsewhere.

A bar redraws itself with carriage returns, which a log file (``cvd batch``'s per-clip logs, a job
scheduler's output) keeps as megabytes of one endless line; off a terminal each redraw is one line.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

LOG_INTERVAL_S = 30.0  # seconds between the lines of a bar written to a file


class _Lines:
    """A stream for tqdm that writes each redraw of a bar as one line, without carriage returns."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.replace("\r", "").strip()
        if text:
            self.stream.write(text + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(iterable=None, enabled: bool = True, file=None, **kwargs) -> tqdm:
    """``tqdm(iterable, **kwargs)`` on ``file`` (default: stderr), off unless ``enabled``: a live bar on a
    terminal, elsewhere a line at the start, at most one every :data:`LOG_INTERVAL_S` and one at the end."""
    file = file or sys.stderr
    if not (hasattr(file, "isatty") and file.isatty()):
        # a fixed miniters keeps tqdm's monitor thread from forcing redraws in between
        kwargs.update(file=_Lines(file), mininterval=LOG_INTERVAL_S, miniters=1, ascii=True)
    else:
        kwargs["file"] = file
    return tqdm(iterable, disable=not enabled, **kwargs)
