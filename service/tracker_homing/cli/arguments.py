"""Argument parsing shared by every `tracker-homing` command: one-line usage errors (exit 2),
checked numbers, and the options of the commands that talk to a service."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from ..contract.exit_codes import ExitCode
from ..contract.keys import DEFAULT_PREFIX, DEFAULT_TRACKER
from ..io.zenoh_config import DEFAULT_ENDPOINT


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line naming the option, and exit 2."""

    def error(self, message: str) -> NoReturn:
        message = message.removeprefix("argument ")
        self.exit(ExitCode.USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def number(
    kind: type[float] | type[int] = float,
    *,
    gt: float | None = None,
    ge: float | None = None,
    le: float | None = None,
) -> Callable[[str], float]:
    """An argparse ``type``: a finite ``kind`` within the bounds, else a sentence."""
    noun = "a whole number" if kind is int else "a number"

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {noun} (got {text!r})") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be finite (got {text!r})")
        if gt is not None and not value > gt:
            raise argparse.ArgumentTypeError(f"must be > {gt:g} (got {text})")
        if ge is not None and not value >= ge:
            raise argparse.ArgumentTypeError(f"must be >= {ge:g} (got {text})")
        if le is not None and not value <= le:
            raise argparse.ArgumentTypeError(f"must be <= {le:g} (got {text})")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its own messages
    return parse


def add_tracker_options(parser: argparse.ArgumentParser) -> None:
    """``--tracker`` and ``--prefix``."""
    parser.add_argument(
        "--tracker", default=DEFAULT_TRACKER, metavar="ID", help=f"tracker id ({DEFAULT_TRACKER})"
    )
    parser.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix ({DEFAULT_PREFIX})")


def add_connection_options(parser: argparse.ArgumentParser, timeout_s: float, what: str) -> None:
    """``--connect``, ``--zenoh-config`` and ``--timeout`` (``what`` it bounds)."""
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of serve or a router (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--zenoh-config", type=Path, metavar="FILE", help="Zenoh JSON5 config (e.g. credentials)"
    )
    parser.add_argument(
        "--timeout",
        type=number(gt=0.0, le=86_400.0),
        default=timeout_s,
        metavar="S",
        help=f"{what} (default {timeout_s:g} s)",
    )


def add_duration_option(parser: argparse.ArgumentParser) -> None:
    """``--duration``: stop after this long, whatever the state."""
    parser.add_argument(
        "--duration",
        type=number(gt=0.0),
        metavar="S",
        help="stop after S seconds, connected or not (default: until SIGINT/SIGTERM)",
    )
