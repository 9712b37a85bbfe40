"""Exit codes of every `tracker-homing` command, ``serve`` included (contract §5), and the
failure that ends a command with one line and a code."""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """What a `tracker-homing` command's exit status means (the same for every command)."""

    OK = 0
    """Done: an ok reply, or a long-running command stopped by SIGINT/SIGTERM or --duration."""
    REFUSED = 1
    """The service refused: an error reply (or a verify outside its tolerance)."""
    USAGE = 2
    """A usage or configuration error: bad option, value, file, endpoint or id."""
    NO_REPLY = 3
    """No reply in time, Zenoh cannot be reached, or more than one service answered."""


class CommandFailed(Exception):
    """A failure reported to the user as one line, ending the command with ``exit_code``."""

    exit_code: ExitCode = ExitCode.NO_REPLY

    def __init__(self, message: str, exit_code: ExitCode | None = None) -> None:
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code
