"""The `tracker-homing` command line: serve, client commands, watch, sim, mavlink-bridge.

Client commands print the reply JSON on stdout and exit 0 on an ok reply, 1 on
an error reply (its message on stderr) and 2 when no reply came.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from .. import __version__
from ..contract.keys import COMMANDS
from ..io.settings import DEFAULT_ENDPOINT, load_settings

EXIT_OK, EXIT_ERROR_REPLY, EXIT_NO_REPLY = 0, 1, 2
CLIENT_COMMANDS = (*COMMANDS, "status", "calibration")

# serve options that map one to one onto ServiceSettings fields
_SERVE_OPTIONS: list[tuple[str, dict[str, Any]]] = [
    ("--prefix", {"help": "key prefix (default tracker)"}),
    ("--mode", {"choices": ("peer", "client", "router"), "help": "Zenoh mode (default peer)"}),
    ("--zenoh-config", {"type": Path, "metavar": "FILE", "help": "Zenoh JSON5 config file"}),
    (
        "--calibration-path",
        {"metavar": "TEMPLATE", "help": "default calibration/{prefix}/{id}.json"},
    ),
    ("--avg-samples", {"type": int, "metavar": "N", "help": "samples per teach/zero (100)"}),
    ("--min-point-distance-m", {"type": float, "metavar": "M", "help": "default 0.02"}),
    ("--min-axis-angle-deg", {"type": float, "metavar": "DEG", "help": "default 5"}),
    ("--max-spread-mm", {"type": float, "metavar": "MM", "help": "default 5"}),
    ("--max-spread-deg", {"type": float, "metavar": "DEG", "help": "default 2"}),
    ("--avg-timeout-s", {"type": float, "metavar": "S", "help": "default 10"}),
    ("--loss-timeout-s", {"type": float, "metavar": "S", "help": "tracking lost after (0.5)"}),
    ("--max-payload-bytes", {"type": int, "metavar": "N", "help": "default 65536"}),
    ("--homed-congestion", {"choices": ("drop", "block"), "help": "homed publisher (drop)"}),
    ("--mavlink-in", {"metavar": "udpin:HOST:PORT", "help": "VISION_POSITION_ESTIMATE in"}),
    ("--mavlink-convention", {"choices": ("rexygen", "standard"), "help": "default rexygen"}),
    ("--mavlink-out", {"metavar": "udpout:HOST:PORT", "help": "homed pose to an autopilot"}),
    ("--mavlink-out-frame", {"choices": ("enu-to-ned", "none"), "help": "default enu-to-ned"}),
    ("--mavlink-out-rate", {"type": float, "metavar": "HZ", "help": "default 30"}),
    ("--mavlink-out-tracker", {"metavar": "ID", "help": "default: the first --tracker"}),
    ("--health-file", {"type": Path, "metavar": "FILE", "help": "rewritten every second"}),
    ("--ros2-domain", {"type": int, "metavar": "ID", "help": "default ROS_DOMAIN_ID or 0"}),
    ("--ros2-frame", {"metavar": "FRAME", "help": "ROS frame id once homed (cell)"}),
    ("--ros2-base-frame", {"metavar": "FRAME", "help": "ROS frame id while raw (tracker_base)"}),
]
_SERVE_LISTS = [
    ("--tracker", "trackers", "ID", "tracker id (repeatable; default vive1)"),
    ("--listen", "listen", "ENDPOINT", f"listen endpoint (repeatable; default {DEFAULT_ENDPOINT})"),
    ("--connect", "connect", "ENDPOINT", "endpoint to connect to (repeatable)"),
    ("--mavlink-tracker", "mavlink_trackers", "SYSID:COMPID=ID", "MAVLink sender to tracker"),
]


def _add_serve(commands: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = commands.add_parser(
        "serve",
        help="run the service",
        description="Serve trackers over Zenoh until SIGINT/SIGTERM. Options override "
        "TRACKER_HOMING_* environment variables, which override --config.",
    )
    serve.add_argument("--config", type=Path, metavar="FILE.toml", help="settings file (TOML)")
    for flag, dest, metavar, text in _SERVE_LISTS:
        serve.add_argument(flag, dest=dest, action="append", metavar=metavar, help=text)
    for flag, options in _SERVE_OPTIONS:
        serve.add_argument(flag, **options)
    serve.add_argument(
        "--zero-after-home",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="zero the orientation at P1 after homing (default off)",
    )
    serve.add_argument(
        "--ros2",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also serve the trackers as the ROS 2 node /tracker_homing (default off)",
    )


def _add_client_options(parser: argparse.ArgumentParser, timeout: float) -> None:
    parser.add_argument("--tracker", default="vive1", help="tracker id (default vive1)")
    parser.add_argument("--prefix", default="tracker", help="key prefix (default tracker)")
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--zenoh-config", type=Path, metavar="FILE", help="Zenoh JSON5 config (e.g. credentials)"
    )
    parser.add_argument(
        "--timeout", type=float, default=timeout, metavar="S", help=f"default {timeout:g} s"
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    from ..sim.cli import add_sim_arguments
    from .health import add_health_arguments

    parser = argparse.ArgumentParser(
        prog="tracker-homing",
        description="Pose of a 6-DoF tracker in a frame taught with three points, over Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_serve(commands)
    for name in CLIENT_COMMANDS:
        sub = commands.add_parser(name, help=f"{name} (prints the reply JSON)")
        _add_client_options(sub, timeout=15.0 if name in ("teach", "zero") else 5.0)
        if name in ("teach", "zero"):
            sub.add_argument("--samples", type=int, metavar="N", help="samples to average")
    watch = commands.add_parser("watch", help="show the live homed pose")
    _add_client_options(watch, timeout=5.0)
    watch.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    add_sim_arguments(commands.add_parser("sim", help="run a simulated tracker"))
    add_health_arguments(commands.add_parser("health", help="check the service's health file"))
    bridge = commands.add_parser("mavlink-bridge", help="MAVLink in, raw samples out on Zenoh")
    _add_client_options(bridge, timeout=5.0)
    bridge.add_argument("--mavlink-in", required=True, metavar="udpin:HOST:PORT")
    bridge.add_argument("--convention", choices=("rexygen", "standard"), default="rexygen")
    bridge.add_argument("--mavlink-tracker", action="append", default=[], metavar="SYSID:COMPID=ID")
    return parser


def _serve(args: argparse.Namespace) -> int:
    from ..io.service import configure_logging, run_service

    configure_logging(logging.DEBUG if args.verbose else logging.INFO)
    fields = {dest for _flag, dest, _m, _h in _SERVE_LISTS}
    fields |= {flag[2:].replace("-", "_") for flag, _ in _SERVE_OPTIONS}
    fields |= {"zero_after_home", "ros2"}
    overrides = {f: getattr(args, f) for f in fields if getattr(args, f) is not None}
    try:
        settings = load_settings(args.config, **overrides)
    except (ValidationError, ValueError, FileNotFoundError) as exc:
        print(f"tracker-homing serve: invalid settings: {exc}", file=sys.stderr)
        return 2
    try:
        return run_service(settings)
    except (ValueError, OSError) as exc:
        logging.getLogger("tracker_homing").error("cannot serve: %s", exc)
        return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `tracker-homing` console script."""
    args = build_parser().parse_args(argv)
    if args.command == "serve":
        return _serve(args)
    if args.command == "sim":
        from ..sim.cli import run_sim

        return run_sim(args)
    if args.command == "health":
        from .health import run_health

        return run_health(args)
    from .client import run_bridge, run_client_command, run_watch

    if args.command == "watch":
        return run_watch(args)
    if args.command == "mavlink-bridge":
        return run_bridge(args)
    return run_client_command(args)


if __name__ == "__main__":
    sys.exit(main())
