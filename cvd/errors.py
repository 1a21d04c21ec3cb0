"""User-facing errors: one exit code, one line of cause, one hint."""

from __future__ import annotations

# Exit codes shared by every command.
EXIT_USAGE = 2  # bad input: missing file, wrong layout, bad option
EXIT_RECONSTRUCTION = 3  # structure from motion could not explain the clip


class CvdError(Exception):
    """An error the user can act on; the CLI prints it without a traceback."""

    def __init__(self, message: str, hint: str | None = None, code: int = EXIT_USAGE):
        super().__init__(message)
        self.message = message
        self.hint = hint
        self.code = code
