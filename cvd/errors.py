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


def check_settings(section: str, checks: list[tuple[str, object, bool, str]]) -> None:
    """Raise one CvdError naming each setting of ``section`` whose check fails; ``checks``:
    (name, value, ok, requirement), e.g. ("overlap", 0, False, ">= 1")."""
    bad = [f"{section}.{name} must be {need}, got {value!r}" for name, value, ok, need in checks if not ok]
    if bad:
        raise CvdError("; ".join(bad), hint="docs/presets.md lists every setting with its default")
