"""The Zenoh key space (contract §5) and tracker-id validation.

A tracker id becomes a key chunk and a file name, so only ``[A-Za-z0-9_-]{1,64}``
is accepted: no ``/``, ``.``, ``*``, ``$`` or ``..`` can ever reach either.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_PREFIX = "tracker"
DEFAULT_TRACKER = "vive1"
TRACKER_ID_PATTERN = r"[A-Za-z0-9_-]{1,64}"
_TRACKER_ID = re.compile(TRACKER_ID_PATTERN)
_PREFIX = re.compile(r"[A-Za-z0-9_-]{1,64}(/[A-Za-z0-9_-]{1,64}){0,7}")
COMMANDS = ("teach", "zero", "reset", "load", "cancel", "verify", "pivot", "tool", "fit")
EXPORT = "export"
"""``cmd/export``: a get that reads the taught frame; it changes nothing, so it is no command."""
HISTORY = "history"
"""``cmd/history``: a get that lists the saved calibrations; it changes nothing either."""
SIM_CONTROLS = ("goto", "base", "truth", "pivot")


def check_tracker_id(tracker_id: str) -> str:
    """The id itself when valid; ValueError with a sentence otherwise."""
    if not _TRACKER_ID.fullmatch(tracker_id):
        shown = tracker_id if len(tracker_id) <= 80 else tracker_id[:77] + "..."
        raise ValueError(
            f"invalid tracker id {shown!r}: use 1 to 64 of the characters A-Z a-z 0-9 _ -"
        )
    return tracker_id


def is_tracker_id(tracker_id: str) -> bool:
    """True when ``tracker_id`` matches ``[A-Za-z0-9_-]{1,64}``."""
    return _TRACKER_ID.fullmatch(tracker_id) is not None


def check_prefix(prefix: str) -> str:
    """The prefix itself when it is a plain key (chunks of ``[A-Za-z0-9_-]``)."""
    if not _PREFIX.fullmatch(prefix):
        raise ValueError(
            f"invalid key prefix {prefix!r}: use chunks of A-Z a-z 0-9 _ - joined by /"
        )
    return prefix


@dataclass(frozen=True)
class TrackerKeys:
    """Key expressions of one tracker."""

    prefix: str
    tracker: str

    @classmethod
    def every(cls, prefix: str) -> TrackerKeys:
        """Key expressions that match these keys of every tracker under ``prefix`` (``*``)."""
        return cls(prefix, "*")

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.tracker}"

    @property
    def raw(self) -> str:
        return f"{self.base}/raw"

    @property
    def homed(self) -> str:
        return f"{self.base}/homed"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def calibration(self) -> str:
        return f"{self.base}/calibration"

    @property
    def commands(self) -> str:
        """One :class:`~tracker_homing.contract.payloads.CommandEvent` per finished command."""
        return f"{self.base}/commands"

    @property
    def alive(self) -> str:
        return f"{self.base}/alive"

    def cmd(self, name: str) -> str:
        return f"{self.base}/cmd/{name}"

    def sim(self, control: str) -> str:
        """``{prefix}/{id}/sim/{control}``: the simulator's ``goto``, ``base``, ``truth`` or
        ``pivot``."""
        if control not in SIM_CONTROLS:
            raise ValueError(f"unknown simulator control {control!r}")
        return f"{self.base}/sim/{control}"


def split_key(prefix: str, key: str) -> tuple[str, list[str]] | None:
    """``(tracker_chunk, rest)`` of a key under ``prefix``, or None when it is not under it."""
    head = prefix + "/"
    if not key.startswith(head):
        return None
    chunks = key[len(head) :].split("/")
    return chunks[0], chunks[1:]
