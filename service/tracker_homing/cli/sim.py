"""`tracker-homing sim`: simulated trackers as a process, driven over Zenoh.

One process simulates one or several trackers (``--tracker`` repeated) that share one hidden
base frame F_b. It publishes each tracker's raw samples at the chosen rate until
SIGINT/SIGTERM (or ``--duration``) and serves, for every tracker ``{id}`` it simulates:

- ``{prefix}/{id}/sim/goto``: move that tracker to a pose in F_c;
- ``{prefix}/{id}/sim/base``: move the shared F_b (every tracker of this process);
- ``{prefix}/{id}/sim/truth``: the hidden ``r_bc``/``p_bc`` now in force;
- ``{prefix}/{id}/sim/pivot``: turn that tracker about where it is (its tool's tip, with
  ``--tip-offset-mm``) until the next ``goto``: a wobble for a pivot calibration.

With ``--mavlink-out`` the samples go out as MAVLink ``VISION_POSITION_ESTIMATE`` instead
of Zenoh raw (unless ``--zenoh-raw``).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Sequence

import zenoh

from ..contract.exit_codes import CommandFailed, ExitCode
from ..contract.keys import DEFAULT_PREFIX, DEFAULT_TRACKER, check_tracker_id
from ..io.client import Interrupted, open_session
from ..io.signals import stop_on_signals
from ..io.zenoh_config import DEFAULT_ENDPOINT, MODES, WAIT_FOREVER, build_config
from ..sim.control import declare_sim_queryables
from ..sim.simulator import (
    MavlinkSink,
    SampleSink,
    SimulatedCell,
)
from ..wire.mavlink_codec import CONVENTIONS, DEFAULT_COMPID, DEFAULT_SYSID
from .arguments import (
    CONNECT_VARIABLE,
    ZENOH_CONFIG_VARIABLE,
    add_duration_option,
    add_source_defaults,
    number,
)

log = logging.getLogger("tracker_homing.sim")


def add_sim_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``tracker-homing sim`` options to ``parser``."""
    parser.add_argument(
        "--tracker",
        dest="trackers",
        action="append",
        metavar="ID",
        help=f"tracker id (repeatable: one base frame for all; default {DEFAULT_TRACKER})",
    )
    parser.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix ({DEFAULT_PREFIX})")
    parser.add_argument(
        "--mode", choices=MODES, default=None, help="Zenoh mode (default peer, or the file's)"
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default {CONNECT_VARIABLE}, else "
        f"{DEFAULT_ENDPOINT} unless --listen or --zenoh-config is given)",
    )
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on (repeatable)"
    )
    parser.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help=f"Zenoh JSON5 config (options win; default {ZENOH_CONFIG_VARIABLE})",
    )
    add_source_defaults(parser)
    parser.add_argument(
        "--rate",
        type=number(gt=0.0, le=10_000.0),
        default=250.0,
        metavar="HZ",
        help="samples per second per tracker (default 250)",
    )
    parser.add_argument(
        "--noise-mm",
        type=number(ge=0.0, le=1000.0),
        default=0.3,
        metavar="MM",
        help="position sigma per axis (default 0.3)",
    )
    parser.add_argument(
        "--noise-deg",
        type=number(ge=0.0, le=180.0),
        default=0.05,
        metavar="DEG",
        help="orientation sigma per axis (default 0.05)",
    )
    parser.add_argument(
        "--seed", type=number(int), default=0, help="seed of the hidden frame and noise (0)"
    )
    parser.add_argument(
        "--rotmat", action="store_true", help="send 'rotmat' instead of 'orientation'"
    )
    parser.add_argument(
        "--position",
        type=number(),
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "Z"),
        help="initial position of every tracker in F_c [m] (default 0 0 0)",
    )
    parser.add_argument(
        "--position-of",
        nargs=4,
        action="append",
        default=[],
        metavar=("ID", "X", "Y", "Z"),
        help="initial position of tracker ID in F_c [m] (repeatable)",
    )
    parser.add_argument(
        "--tip-offset-mm",
        type=number(ge=-2000.0, le=2000.0),
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="every tracker carries a tool with its tip here, in the tracker frame [mm]: the "
        "commanded pose (--position, sim goto, sim pivot) is the tip's (default: no tool)",
    )
    add_duration_option(parser)
    mavlink = parser.add_argument_group("MAVLink output (instead of Zenoh raw; one --tracker)")
    mavlink.add_argument(
        "--mavlink-out",
        default=None,
        metavar="udpout:HOST:PORT",
        help="send the samples as MAVLink VISION_POSITION_ESTIMATE to HOST:PORT",
    )
    mavlink.add_argument(
        "--convention",
        choices=CONVENTIONS,
        default="rexygen",
        help="rexygen: mm + rotation matrix in covariance[0..8]; standard: m + roll/pitch/yaw "
        "(default rexygen)",
    )
    mavlink.add_argument(
        "--mavlink-version", type=int, choices=(1, 2), default=2, help="framing (default 2)"
    )
    mavlink.add_argument(
        "--mavlink-sysid",
        type=number(int, ge=0, le=255),
        default=DEFAULT_SYSID,
        help=f"default {DEFAULT_SYSID}",
    )
    mavlink.add_argument(
        "--mavlink-compid",
        type=number(int, ge=0, le=255),
        default=DEFAULT_COMPID,
        help=f"default {DEFAULT_COMPID}",
    )
    mavlink.add_argument(
        "--zenoh-raw",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also publish raw samples on Zenoh (default: on, off with --mavlink-out)",
    )
    return parser


def trackers_of(namespace: argparse.Namespace) -> list[str]:
    """The simulated tracker ids (checked, distinct); CommandFailed (exit 2) otherwise."""
    trackers: list[str] = list(namespace.trackers or [DEFAULT_TRACKER])
    try:
        for tracker in trackers:
            check_tracker_id(tracker)
    except ValueError as exc:
        raise CommandFailed(f"--tracker: {exc}", ExitCode.USAGE) from None
    if len(set(trackers)) != len(trackers):
        raise CommandFailed("--tracker: a tracker id is given twice", ExitCode.USAGE)
    return trackers


def initial_positions(
    namespace: argparse.Namespace, trackers: Sequence[str]
) -> dict[str, tuple[float, float, float]]:
    """Each tracker's first position in F_c [m]: ``--position-of``, else ``--position``."""
    to_number = number()
    x, y, z = (float(v) for v in namespace.position)
    positions = dict.fromkeys(trackers, (x, y, z))
    for tracker, *coordinates in namespace.position_of:
        if tracker not in positions:
            raise CommandFailed(
                f"--position-of {tracker}: not a simulated tracker (add --tracker {tracker})",
                ExitCode.USAGE,
            )
        try:
            px, py, pz = (float(to_number(c)) for c in coordinates)
        except argparse.ArgumentTypeError as exc:
            raise CommandFailed(f"--position-of {tracker}: {exc}", ExitCode.USAGE) from None
        positions[tracker] = (px, py, pz)
    return positions


def tip_offset_m(namespace: argparse.Namespace) -> tuple[float, float, float] | None:
    """``--tip-offset-mm`` in metres, or None without it."""
    if namespace.tip_offset_mm is None:
        return None
    x, y, z = (float(v) / 1000.0 for v in namespace.tip_offset_mm)
    return (x, y, z)


def publishes_zenoh_raw(namespace: argparse.Namespace) -> bool:
    """Whether ``tracker-homing sim`` publishes on ``{prefix}/{id}/raw``: ``--zenoh-raw``,
    else only when there is no ``--mavlink-out``."""
    explicit: bool | None = getattr(namespace, "zenoh_raw", None)
    if explicit is not None:
        return explicit
    return getattr(namespace, "mavlink_out", None) is None


def sim_zenoh_config(namespace: argparse.Namespace) -> zenoh.Config:
    """The simulator's policy: the file (if any), then the options; by default a peer that
    connects to tcp/127.0.0.1:7447, waits for its router in client mode and reconnects."""
    listen: list[str] = list(namespace.listen or [])
    connect: list[str] = list(namespace.connect or [])
    if not connect and not listen and not namespace.zenoh_config:
        connect = [DEFAULT_ENDPOINT]
    return build_config(
        namespace.mode,
        listen,
        connect,
        namespace.zenoh_config,
        connect_timeout_s=WAIT_FOREVER,
        reconnect=True,
        multicast_scouting=False,
        config_label=namespace.zenoh_config_source,
    )


def build_extra_sinks(namespace: argparse.Namespace) -> list[SampleSink]:
    """Sinks besides Zenoh raw, from the CLI options: a :class:`MavlinkSink` for ``--mavlink-out``.

    ValueError for a bad endpoint, convention or id.
    """
    endpoint: str | None = getattr(namespace, "mavlink_out", None)
    if endpoint is None:
        return []
    return [
        MavlinkSink(
            endpoint,
            namespace.convention,
            namespace.mavlink_version,
            sysid=namespace.mavlink_sysid,
            compid=namespace.mavlink_compid,
        )
    ]


def run_sim(namespace: argparse.Namespace, stop_event: threading.Event | None = None) -> int:
    """Run ``tracker-homing sim`` until SIGINT/SIGTERM, ``--duration`` or ``stop_event``.

    Returns the exit code; CommandFailed (or ZenohConfigError) for a usage error. Signal
    handlers are installed only when called from the main thread.
    """
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(message)s")
    stop = stop_on_signals(stop_event)
    ends = None if namespace.duration is None else time.monotonic() + namespace.duration
    trackers = trackers_of(namespace)
    positions = initial_positions(namespace, trackers)
    if namespace.mavlink_out is not None and len(trackers) > 1:
        raise CommandFailed("--mavlink-out takes exactly one --tracker", ExitCode.USAGE)
    cfg = sim_zenoh_config(namespace)
    try:
        extra = build_extra_sinks(namespace)
    except (ValueError, OSError) as exc:
        raise CommandFailed(f"--mavlink-out: {exc}", ExitCode.USAGE) from None
    try:
        where = ", ".join(namespace.connect or namespace.listen or [DEFAULT_ENDPOINT])
        timeout = None if ends is None else max(0.0, ends - time.monotonic())
        session = open_session(cfg, timeout_s=timeout, stop=stop, where=where, grace_s=0.0)
    except Interrupted:
        for sink in extra:
            sink.close()
        return ExitCode.OK
    with session:
        zenoh_raw = publishes_zenoh_raw(namespace)
        cell = SimulatedCell(
            session if zenoh_raw else None,
            trackers,
            prefix=namespace.prefix,
            rate_hz=namespace.rate,
            noise_mm=namespace.noise_mm,
            noise_deg=namespace.noise_deg,
            seed=namespace.seed,
            rotmat=namespace.rotmat,
            extra_sinks={trackers[0]: extra},
            tip_offset_m=tip_offset_m(namespace),
        )
        for tracker, sim in cell.trackers.items():
            sim.move_to(positions[tracker])
        queryables = declare_sim_queryables(session, cell)
        with cell:
            for sim in cell.trackers.values():
                targets = ([sim.key] if zenoh_raw else []) + [
                    f"MAVLink {sink.endpoint} ({sink.convention}, v{sink.mavlink_version})"
                    for sink in (extra if sim.tracker_id == trackers[0] else [])
                    if isinstance(sink, MavlinkSink)
                ]
                log.info(
                    "sim: tracker %s publishing %s at %g Hz (noise %g mm, %g deg, seed %d); "
                    "control on %s/%s/sim/{goto,base,truth,pivot}",
                    sim.tracker_id,
                    " and ".join(targets) or "nowhere",
                    sim.rate_hz,
                    sim.noise_mm,
                    sim.noise_deg,
                    namespace.seed,
                    sim.prefix,
                    sim.tracker_id,
                )
            stop.wait(None if ends is None else max(0.0, ends - time.monotonic()))
        for queryable in queryables:
            queryable.undeclare()
        sent = sum(sim.samples_sent for sim in cell.trackers.values())
        log.info("sim: stopped after %d samples", sent)
    return ExitCode.OK
