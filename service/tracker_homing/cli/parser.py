"""The argument parser of `tracker-homing`: every sub-command and what runs it."""

from __future__ import annotations

import argparse
import threading
from collections.abc import Callable
from typing import Any

from .. import __version__
from ..wire.mavlink_codec import CONVENTIONS
from .arguments import (
    Parser,
    add_connection_options,
    add_duration_option,
    add_tracker_options,
    number,
)

Run = Callable[[argparse.Namespace, threading.Event], int]

QUICK = {
    "status": "print the status (a summary on a terminal, JSON with --json or in a pipe)",
    "calibration": "print the calibration in force (JSON)",
    "reset": "forget homing and zeroing (in memory; the file stays)",
    "load": "load the calibration file again (--revision N: restore a saved revision)",
    "fit": "fit the frame to the points taught with teach --at (--drop N: without point N)",
    "history": "list the saved calibrations, oldest first, with the change of frame (JSON)",
    "cancel": "end a teach, zero or verify that is averaging (ok when none is)",
}
AVERAGING = {
    "teach": "teach the next point P1, P2 or P3, or with --at a point of known position "
    "(held until its window is averaged)",
    "zero": "zero the pose at the current position and orientation",
    "verify": "compare a window with a taught point (--point) or a known one (--expected)",
}


def _client(args: argparse.Namespace, stop: threading.Event) -> int:
    from .commands import run_client_command

    return run_client_command(args, stop)


def _watch(args: argparse.Namespace, stop: threading.Event) -> int:
    from .streams import run_watch

    return run_watch(args, stop)


def _console(args: argparse.Namespace, stop: threading.Event) -> int:
    from ..console.cli import run_console

    return run_console(args, stop)


def _health(args: argparse.Namespace, _stop: threading.Event) -> int:
    from .health import run_health

    return run_health(args)


def _bridge(args: argparse.Namespace, stop: threading.Event) -> int:
    from .streams import run_bridge

    return run_bridge(args, stop)


def _feed(args: argparse.Namespace, stop: threading.Event) -> int:
    from .feed import run_feed

    return run_feed(args, stop)


def _serve(args: argparse.Namespace, stop: threading.Event) -> int:
    from .serve import run_serve

    return run_serve(args, stop)


def _record(args: argparse.Namespace, stop: threading.Event) -> int:
    from .record import run_record

    return run_record(args, stop)


def _replay(args: argparse.Namespace, stop: threading.Event) -> int:
    from .record import run_replay

    return run_replay(args, stop)


def _sim(args: argparse.Namespace, stop: threading.Event) -> int:
    from .sim import run_sim

    return run_sim(args, stop)


def _add_client(
    commands: argparse._SubParsersAction[Any],
    name: str,
    text: str,
    timeout_s: float,
) -> argparse.ArgumentParser:
    sub: argparse.ArgumentParser = commands.add_parser(name, help=text, description=text)
    add_tracker_options(sub)
    add_connection_options(sub, timeout_s, "give up after S seconds")
    sub.set_defaults(run=_client, client_command=name)
    return sub


def _add_averaging_options(sub: argparse.ArgumentParser) -> None:
    sub.add_argument(
        "--samples",
        type=number(int, ge=1, le=100_000),
        metavar="N",
        help="samples to average (default: the service's avg_samples)",
    )


def _add_fit_options(name: str, sub: argparse.ArgumentParser) -> None:
    """``fit --drop N`` and ``load --revision N``."""
    if name == "fit":
        sub.add_argument(
            "--drop", type=number(int, ge=1, le=32), metavar="N", help="fit without point N"
        )
    elif name == "load":
        sub.add_argument(
            "--revision",
            type=number(int, ge=1),
            metavar="N",
            help="restore revision N of the history (see history); saved as a new revision",
        )


def _add_export(commands: argparse._SubParsersAction[Any], timeout_s: float) -> None:
    from ..wire.export import EXPORT_FORMATS

    export = _add_client(
        commands,
        "export",
        "print the taught frame (F_c in F_b) for a robot controller, URDF or tf2",
        timeout_s,
    )
    export.add_argument(
        "--format",
        required=True,
        choices=EXPORT_FORMATS,
        help="matrix: 4x4 [m]; xyz-quat: x y z qx qy qz qw [m]; kuka: X Y Z A B C [mm, deg]; "
        "abb: wobjdata [mm, q1..q4]; fanuc: X Y Z W P R [mm, deg]; urdf: <origin xyz rpy>; "
        "tf2: static_transform_publisher arguments; json",
    )
    export.add_argument(
        "--inverse", action="store_true", help="F_b in F_c instead (the inverse transform)"
    )
    export.add_argument("--json", action="store_true", help="the whole reply as JSON")


def _add_tool(commands: argparse._SubParsersAction[Any]) -> None:
    from ..contract.params import MAX_PIVOT_WINDOW
    from ..io.client import DEFAULT_AVERAGING_TIMEOUT_S, DEFAULT_TIMEOUT_S

    pivot = _add_client(
        commands,
        "pivot",
        "calibrate the tool tip: rest it in a divot and turn the tracker about it (held until "
        "the window is collected)",
        DEFAULT_AVERAGING_TIMEOUT_S,
    )
    pivot.add_argument(
        "--samples",
        type=number(int, ge=10, le=MAX_PIVOT_WINDOW),
        metavar="N",
        help="samples to collect (default: the service's pivot_samples)",
    )
    tool = _add_client(
        commands, "tool", "print the tool tip in force, or remove it (--clear)", DEFAULT_TIMEOUT_S
    )
    tool.add_argument(
        "--clear", action="store_true", help="remove the tool: positions are the tracker's again"
    )


def _add_sim(commands: argparse._SubParsersAction[Any]) -> None:
    from ..io.client import DEFAULT_TIMEOUT_S
    from .sim import add_sim_arguments

    sim = commands.add_parser(
        "sim",
        help="run simulated trackers, or move one (sim goto) or their base (sim base)",
        description="Without a sub-command: simulate trackers that share one hidden base "
        "frame, publishing raw samples until SIGINT/SIGTERM.",
    )
    add_sim_arguments(sim)
    sim.set_defaults(run=_sim)
    controls = sim.add_subparsers(dest="sim_control", metavar="{goto,base,pivot}")
    goto = _add_client(
        controls, "goto", "move a simulated tracker to a pose in F_c", DEFAULT_TIMEOUT_S
    )
    for axis in "XYZ":  # three positionals: argparse cannot name a tuple metavar in errors
        goto.add_argument(axis.lower(), type=number(), metavar=axis, help=f"{axis}_c [m]")
    goto.add_argument(
        "--rpy-deg",
        type=number(),
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("ROLL", "PITCH", "YAW"),
        help="orientation in F_c: R = Rz(yaw) Ry(pitch) Rx(roll) (default 0 0 0)",
    )
    base = _add_client(
        controls,
        "base",
        "move the hidden base frame F_b of a sim (all its trackers), from where it began",
        DEFAULT_TIMEOUT_S,
    )
    base.add_argument(
        "--translate-mm",
        type=number(),
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "Z"),
        help="shift of F_b after the rotation [mm] (default 0 0 0)",
    )
    base.add_argument(
        "--rotate-deg",
        type=number(),
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("ROLL", "PITCH", "YAW"),
        help="rotation of F_b about its origin, R = Rz(yaw) Ry(pitch) Rx(roll) (default 0 0 0)",
    )
    wobble = _add_client(
        controls,
        "pivot",
        "turn a simulated tracker about its tool tip (where it is), as for a pivot calibration",
        DEFAULT_TIMEOUT_S,
    )
    wobble.set_defaults(client_command="sim pivot")
    wobble.add_argument(
        "--tilt-deg",
        type=number(gt=0.0, le=90.0),
        default=30.0,
        metavar="DEG",
        help="tilt from the orientation it has now (default 30)",
    )
    wobble.add_argument(
        "--period-s",
        type=number(gt=0.0, le=3600.0),
        default=2.0,
        metavar="S",
        help="one round of the tilt's direction (default 2)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    from ..console.cli import add_console_arguments
    from ..io.client import DEFAULT_AVERAGING_TIMEOUT_S, DEFAULT_TIMEOUT_S
    from .feed import add_feed_arguments
    from .health import add_health_arguments
    from .record import add_record_arguments, add_replay_arguments
    from .serve import add_serve_arguments

    parser = Parser(
        prog="tracker-homing",
        description="Pose of a 6-DoF tracker in a frame taught with three points, over Zenoh. "
        "Exit codes: 0 ok, 1 refused by the service, 2 usage or configuration error, "
        "3 no reply, cannot reach Zenoh, or more than one service answered.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    serve = commands.add_parser(
        "serve",
        help="run the service",
        description="Serve trackers over Zenoh until SIGINT/SIGTERM. Options override "
        "TRACKER_HOMING_* environment variables, which override --config.",
    )
    add_serve_arguments(serve)
    serve.set_defaults(run=_serve)
    for name, text in AVERAGING.items():
        sub = _add_client(commands, name, text, DEFAULT_AVERAGING_TIMEOUT_S)
        _add_averaging_options(sub)
        if name == "teach":
            sub.add_argument(
                "--at",
                type=number(),
                nargs=3,
                metavar=("X", "Y", "Z"),
                help="the point's known position in F_c [m]: recorded for fit (3 to 32 points)",
            )
        if name == "verify":
            target = sub.add_mutually_exclusive_group(required=True)
            target.add_argument(
                "--point", type=number(int, ge=1, le=3), metavar="N", help="taught point 1, 2, 3"
            )
            target.add_argument(
                "--expected",
                type=number(),
                nargs=3,
                metavar=("X", "Y", "Z"),
                help="a known point in F_c [m]",
            )
    for name, text in QUICK.items():
        sub = _add_client(commands, name, text, DEFAULT_TIMEOUT_S)
        _add_fit_options(name, sub)
        if name == "status":
            sub.add_argument("--json", action="store_true", help="JSON even on a terminal")
    _add_export(commands, DEFAULT_TIMEOUT_S)
    _add_tool(commands)
    watch = commands.add_parser("watch", help="show the live homed pose")
    add_tracker_options(watch)
    add_connection_options(watch, DEFAULT_TIMEOUT_S, "wait this long for Zenoh at the start")
    add_duration_option(watch)
    watch.add_argument(
        "--jitter",
        type=number(int, ge=2, le=10_000),
        nargs="?",
        const=100,
        metavar="N",
        help="also show the noise of the last N poses [mm, deg]: check it before teaching (100)",
    )
    watch.set_defaults(run=_watch)
    _add_sim(commands)
    record = commands.add_parser(
        "record",
        help="record raw, homed, status and commands into an MCAP file",
        description="Record every stream of the trackers (raw, homed, status, commands with "
        "their replies) into an MCAP file that Foxglove opens, until SIGINT/SIGTERM.",
    )
    add_record_arguments(record, DEFAULT_TIMEOUT_S)
    record.set_defaults(run=_record)
    replay = commands.add_parser(
        "replay",
        help="publish a recording's raw samples again, with their timing",
        description="Publish the raw samples of an MCAP recording with their recorded timing "
        "(never its homed poses), so a recorded homing runs again against any service.",
    )
    add_replay_arguments(replay, DEFAULT_TIMEOUT_S)
    replay.set_defaults(run=_replay)
    bridge = commands.add_parser("mavlink-bridge", help="MAVLink in, raw samples out on Zenoh")
    add_tracker_options(bridge)
    add_connection_options(bridge, DEFAULT_TIMEOUT_S, "wait this long for Zenoh at the start")
    add_duration_option(bridge)
    bridge.add_argument("--mavlink-in", required=True, metavar="udpin:HOST:PORT")
    bridge.add_argument("--convention", choices=CONVENTIONS, default=CONVENTIONS[0])
    bridge.add_argument("--mavlink-tracker", action="append", default=[], metavar="SYSID:COMPID=ID")
    bridge.set_defaults(run=_bridge)
    feed = commands.add_parser(
        "feed", help="real trackers in: motion capture (mocap) or SteamVR (openvr)"
    )
    add_feed_arguments(feed, _feed)
    console = commands.add_parser(
        "console", help="the operator console (a web page)", description="The operator console."
    )
    add_console_arguments(console)
    console.set_defaults(run=_console)
    health = commands.add_parser("health", help="check the service's health file")
    add_health_arguments(health)
    health.set_defaults(run=_health)
    return parser
