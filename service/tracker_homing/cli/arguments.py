"""Argument parsing shared by every `tracker-homing` command: one-line usage errors (exit 2),
checked numbers, and the options of the commands that talk to a service."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import NoReturn

from ..contract.exit_codes import ExitCode
from ..contract.keys import DEFAULT_PREFIX, DEFAULT_TRACKER
from ..io.settings import endpoints_of_variable, env_name
from ..io.zenoh_config import DEFAULT_ENDPOINT, ZenohConfigError, check_endpoint

CONNECT_VARIABLE = env_name("connect")
"""``TRACKER_HOMING_CONNECT``: the endpoint(s) of every client command without --connect."""
ZENOH_CONFIG_VARIABLE = env_name("zenoh_config")
"""``TRACKER_HOMING_ZENOH_CONFIG``: the Zenoh config file without --zenoh-config."""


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


def add_source_defaults(parser: argparse.ArgumentParser) -> None:
    """Where ``--connect`` and ``--zenoh-config`` came from, for messages: the flags, unless
    :func:`connection_from_environment` took them from the environment."""
    parser.set_defaults(connect_source="--connect", zenoh_config_source="--zenoh-config")


def add_connection_options(parser: argparse.ArgumentParser, timeout_s: float, what: str) -> None:
    """``--connect``, ``--zenoh-config`` and ``--timeout`` (``what`` it bounds)."""
    add_source_defaults(parser)
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint of serve or a router (repeatable; default "
        f"{CONNECT_VARIABLE}, else {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help=f"Zenoh JSON5 config (e.g. credentials; default {ZENOH_CONFIG_VARIABLE})",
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


def connection_from_environment(
    args: argparse.Namespace, environ: Mapping[str, str]
) -> argparse.Namespace:
    """``--connect`` and ``--zenoh-config`` of a command that was given neither flag, from
    ``TRACKER_HOMING_CONNECT`` (one endpoint, or a JSON list as ``serve`` reads it) and
    ``TRACKER_HOMING_ZENOH_CONFIG``; a flag wins over its variable.

    Sets ``args.connect_source`` and ``args.zenoh_config_source`` (defaults of
    :func:`add_source_defaults`) to the variable it used, for messages. ZenohConfigError
    naming the variable for a value that is not endpoints.
    """
    text = environ.get(CONNECT_VARIABLE)
    if args.connect is None and text is not None:
        args.connect = _endpoints(text)
        args.connect_source = CONNECT_VARIABLE
    path = environ.get(ZENOH_CONFIG_VARIABLE)
    if args.zenoh_config is None and path is not None:
        if not path.strip():
            raise ZenohConfigError(f"{ZENOH_CONFIG_VARIABLE}: is empty; name a file or unset it")
        args.zenoh_config = Path(path)
        args.zenoh_config_source = ZENOH_CONFIG_VARIABLE
    return args


def _endpoints(text: str) -> list[str]:
    example = f'e.g. {DEFAULT_ENDPOINT} or ["{DEFAULT_ENDPOINT}"]'
    try:
        value = endpoints_of_variable(text)
    except ValueError:
        raise ZenohConfigError(
            f"{CONNECT_VARIABLE}: not a JSON list of endpoints ({example})"
        ) from None
    if not isinstance(value, list) or not all(isinstance(item, str) for item in value):
        raise ZenohConfigError(
            f"{CONNECT_VARIABLE}: must be one endpoint or a JSON list of them ({example})"
        )
    for endpoint in value:
        try:
            check_endpoint(endpoint)
        except ZenohConfigError as exc:
            raise ZenohConfigError(f"{CONNECT_VARIABLE}: {exc}") from None
    return value
