"""A command as the state machine takes it: parsed from the key space by ``wire.requests``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .homing import VerifyTarget

CommandName = Literal["teach", "zero", "reset", "load", "cancel", "verify", "pivot", "tool", "fit"]
PutKind = Literal["executed", "falling_edge", "invalid", "not_put"]
"""What a sample on ``cmd/<name>`` did: ``not_put`` is any other sample kind (a DELETE)."""


@dataclass(frozen=True)
class Request:
    """A parsed command: its name and, for teach/zero/verify, the window overrides."""

    name: CommandName
    samples: int | None = None
    timeout_s: float | None = None
    verify: VerifyTarget | None = None
    clear_tool: bool = False
    """``tool`` only: remove the tool (a put of ``{"clear": true}``); false: read it."""
    at_c: tuple[float, float, float] | None = None
    """teach: the point's known position in F_c [m] (recorded for fit)."""
    drop: int | None = None
    """fit: the point left out (from 1)."""
    revision: int | None = None
    """load: the revision of the history to restore (None: the file)."""
