"""The root of the project's errors, so that the command line maps every error to its exit code in one place.

Exit codes: 2 bad input (a mission, an option, a URL, a log file), 3 a flight aborted by a failsafe, 1 anything
else. Each error class says its code; an instance may carry its own (a flight step that failed before take-off
is 1, in flight 3).
"""

from __future__ import annotations

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_FAILSAFE = 0, 1, 2, 3


class SlungloadError(Exception):
    """An error the project raises on purpose: its message is one line for the user."""

    exit_code: int = EXIT_ERROR


class BadInput(SlungloadError):
    """Input that a command refuses (one line naming the file, the key and why)."""

    exit_code = EXIT_BAD_INPUT
