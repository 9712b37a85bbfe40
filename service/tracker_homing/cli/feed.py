"""``feed mocap`` and ``feed openvr``: real trackers in, raw samples out on ``{prefix}/{id}/raw``.

Each feeder publishes one raw sample per tracker and per frame (mocap) or poll (OpenVR) in
which the tracker is seen, Z up, in metres (the rule: :mod:`tracker_homing.core.feeds`), with
``stamp`` [UNIX s] and ``seq`` (per tracker from 1). A tracker not seen sends nothing, so the
service's tracking-lost rule applies. Both stop within a fraction of a second of
SIGINT/SIGTERM or at ``--duration`` and exit 0 then; 2 for a usage error or a missing extra;
3 when Zenoh or the tracking system cannot be reached within ``--timeout``.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager

import orjson
import zenoh

from ..contract.exit_codes import CommandFailed, ExitCode
from ..contract.keys import TrackerKeys, check_prefix
from ..core.feeds import UP_AXES, mocap_pose, parse_mapping, raw_sample
from ..io.mocap_source import MocapError, MocapSource, have_motioncapture
from ..io.openvr_source import (
    DevicePoller,
    OpenVRError,
    VRSystem,
    close_system,
    have_openvr,
    list_devices,
    open_system,
)
from .arguments import add_connection_options, add_duration_option, number
from .commands import say
from .streams import open_reconnecting

JSON = zenoh.Encoding.APPLICATION_JSON
MOCAP_SYSTEMS = ("vicon", "optitrack", "qualisys", "vrpn", "nokov", "mock")
POLL_S = 0.1
"""The longest a feeder waits between looks at the stop event [s]."""


def add_feed_arguments(feed: argparse.ArgumentParser, run: Callable[..., int]) -> None:
    """The ``feed mocap`` and ``feed openvr`` sub-commands, run by ``run``."""
    from ..contract.keys import DEFAULT_PREFIX
    from ..io.client import DEFAULT_TIMEOUT_S

    feeds = feed.add_subparsers(dest="feed", required=True, metavar="{mocap,openvr}")
    mocap = feeds.add_parser(
        "mocap",
        help="Vicon, OptiTrack, Qualisys, VRPN, NOKOV through libmotioncapture",
        description="Rigid bodies of a motion-capture system as raw samples (the [mocap] extra).",
    )
    mocap.add_argument("--system", required=True, choices=MOCAP_SYSTEMS)
    mocap.add_argument("--host", default="localhost", help="the system's server (localhost)")
    mocap.add_argument(
        "--body",
        action="append",
        default=[],
        required=True,
        metavar="NAME=ID",
        help="rigid body NAME feeds tracker ID (repeatable)",
    )
    mocap.add_argument(
        "--up", choices=UP_AXES, default="z", help="the system's up axis; samples go out Z up (z)"
    )
    mocap.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a libmotioncapture setting, e.g. interface_ip=… or the mock's rigid_bodies=…",
    )
    openvr = feeds.add_parser(
        "openvr",
        help="HTC Vive Trackers through SteamVR",
        description="Tracked devices of SteamVR as raw samples (the [openvr] extra).",
    )
    openvr.add_argument(
        "--device",
        action="append",
        default=[],
        metavar="SERIAL=ID",
        help="the device with serial SERIAL feeds tracker ID (repeatable)",
    )
    openvr.add_argument("--list", action="store_true", help="print the devices SteamVR sees")
    openvr.add_argument(
        "--rate",
        type=number(gt=0.0, le=1000.0),
        default=100.0,
        metavar="HZ",
        help="poses per second (100)",
    )
    openvr.add_argument(
        "--up", choices=UP_AXES, default="y", help="the universe's up axis; samples go out Z up (y)"
    )
    for sub in (mocap, openvr):
        sub.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix ({DEFAULT_PREFIX})")
        add_connection_options(sub, DEFAULT_TIMEOUT_S, "wait this long for Zenoh and the system")
        add_duration_option(sub)
        sub.set_defaults(run=run)


def _ends(args: argparse.Namespace) -> float | None:
    return None if args.duration is None else time.monotonic() + args.duration


def _left(ends: float | None, at_most: float) -> float:
    """``at_most`` [s], or less when ``ends`` comes first (0 once it has passed)."""
    return at_most if ends is None else max(0.0, min(at_most, ends - time.monotonic()))


def _over(stop: threading.Event, ends: float | None) -> bool:
    return stop.is_set() or (ends is not None and time.monotonic() >= ends)


def _mapping(entries: list[str], option: str) -> dict[str, str]:
    try:
        return parse_mapping(entries, option)
    except ValueError as exc:
        raise CommandFailed(str(exc), ExitCode.USAGE) from None


def _settings(entries: list[str]) -> dict[str, str]:
    settings: dict[str, str] = {}
    for entry in entries:
        key, sep, value = entry.partition("=")
        if not sep or not key:
            raise CommandFailed(f"--option: {entry!r} is not KEY=VALUE", ExitCode.USAGE)
        settings[key] = value
    return settings


def _session(
    args: argparse.Namespace, stop: threading.Event, ends: float | None
) -> zenoh.Session | None:
    """The Zenoh session (reconnecting after a restart of its peer); None when stopped first."""
    try:
        check_prefix(args.prefix)
    except ValueError as exc:
        raise CommandFailed(f"--prefix: {exc}", ExitCode.USAGE) from None
    return open_reconnecting(args, stop, _left(ends, args.timeout))


def _publishers(
    session: zenoh.Session, prefix: str, trackers: Mapping[str, str]
) -> dict[str, zenoh.Publisher]:
    return {
        name: session.declare_publisher(TrackerKeys(prefix, tracker).raw, encoding=JSON)
        for name, tracker in trackers.items()
    }


def _missing_extra(command: str, extra: str, package: str) -> CommandFailed:
    return CommandFailed(
        f"{command} needs the {package} package: pip install 'tracker-homing[{extra}]'",
        ExitCode.USAGE,
    )


def _summary(what: str, count: int, sent: Mapping[str, int], trackers: Mapping[str, str]) -> None:
    per_tracker = ", ".join(f"{trackers[name]} {sent[name]}" for name in trackers)
    say(f"{count} {what}; samples sent: {per_tracker}")


def run_feed(args: argparse.Namespace, stop: threading.Event) -> ExitCode:
    """Run ``feed mocap`` or ``feed openvr``."""
    if args.feed == "mocap":
        return run_feed_mocap(args, stop)
    return run_feed_openvr(args, stop)


def run_feed_mocap(args: argparse.Namespace, stop: threading.Event) -> ExitCode:
    """Rigid bodies of ``--system`` as raw samples, one per body and frame it is seen in."""
    if not have_motioncapture():
        raise _missing_extra("feed mocap", "mocap", "motioncapture")
    bodies = _mapping(args.body, "--body")
    config = {"hostname": args.host, **_settings(args.option)}
    ends = _ends(args)
    source = MocapSource(args.system, config, list(bodies))
    sent = dict.fromkeys(bodies, 0)
    frames = 0
    if stop.is_set():  # stopped while starting up: no child to start and end
        return ExitCode.OK
    try:
        with source:
            session = _session(args, stop, ends)
            if session is None:
                return ExitCode.OK
            with session:
                publishers = _publishers(session, args.prefix, bodies)
                connect_by = time.monotonic() + _left(ends, args.timeout)
                say(f"connecting to {args.system} at {args.host} ...")
                while not source.wait_connected(POLL_S):
                    if _over(stop, ends):
                        return ExitCode.OK
                    if time.monotonic() >= connect_by:
                        raise CommandFailed(
                            f"no connection to {args.system} at {args.host} within "
                            f"{args.timeout:g} s",
                            ExitCode.NO_REPLY,
                        )
                targets = ", ".join(f"{n} -> {t}" for n, t in bodies.items())
                say(
                    f"feeding {args.system} at {args.host} (up {args.up}, sent Z up): "
                    f"{targets} on {args.prefix}/ID/raw"
                )
                while not _over(stop, ends):
                    frame = source.next_frame(_left(ends, POLL_S))
                    if frame is None:
                        continue
                    frames += 1
                    for name, publisher in publishers.items():
                        seen = frame.bodies.get(name)
                        pose = None if seen is None else mocap_pose(*seen, args.up)
                        if pose is None:
                            continue
                        sent[name] += 1
                        doc = raw_sample(*pose, frame.received, sent[name])
                        publisher.put(orjson.dumps(doc))
    except MocapError as exc:
        raise CommandFailed(str(exc), exc.exit_code) from None
    _summary("frames", frames, sent, bodies)
    return ExitCode.OK


@contextlib.contextmanager
def steamvr() -> Iterator[VRSystem]:
    """SteamVR joined for the block (OpenVRError when it cannot be)."""
    system = open_system()
    try:
        yield system
    finally:
        close_system()


def run_feed_openvr(
    args: argparse.Namespace,
    stop: threading.Event,
    runtime: Callable[[], AbstractContextManager[VRSystem]] = steamvr,
) -> ExitCode:
    """Devices of SteamVR (``runtime``) as raw samples at ``--rate``, or ``--list`` them."""
    if not have_openvr():
        raise _missing_extra("feed openvr", "openvr", "openvr")
    if not args.list and not args.device:
        raise CommandFailed("--device: give at least one SERIAL=ID, or --list", ExitCode.USAGE)
    devices = {} if args.list else _mapping(args.device, "--device")
    try:
        with runtime() as system:
            if args.list:
                return _list(system)
            return _feed_openvr(args, stop, system, devices)
    except OpenVRError as exc:
        raise CommandFailed(str(exc), exc.exit_code) from None


def _list(system: VRSystem) -> ExitCode:
    found = list_devices(system)
    for device in found:
        sys.stdout.write(f"{device.index:2d} {device.kind:20} {device.serial}\n")
    sys.stdout.flush()
    if not found:
        say("SteamVR sees no device")
    return ExitCode.OK


def _feed_openvr(
    args: argparse.Namespace, stop: threading.Event, system: VRSystem, devices: dict[str, str]
) -> ExitCode:
    ends = _ends(args)
    poller = DevicePoller(system, devices, args.up)
    sent = dict.fromkeys(devices, 0)
    polls = 0
    session = _session(args, stop, ends)
    if session is None:
        return ExitCode.OK
    period = 1.0 / args.rate
    with session:
        publishers = _publishers(session, args.prefix, devices)
        targets = ", ".join(f"{s} -> {t}" for s, t in devices.items())
        say(f"feeding SteamVR at {args.rate:g} Hz (up {args.up}, sent Z up): {targets}")
        tick = time.monotonic()
        while not _over(stop, ends):
            stamp = time.time()
            polls += 1
            for serial, pose in poller.poll().items():
                if pose is None:
                    continue
                sent[serial] += 1
                publishers[serial].put(orjson.dumps(raw_sample(*pose, stamp, sent[serial])))
            tick = max(tick + period, time.monotonic() - period)
            stop.wait(_left(ends, max(0.0, tick - time.monotonic())))
    unknown = [s for s, i in poller.indices.items() if i is None]
    if unknown:
        say(f"never seen by SteamVR: {', '.join(unknown)} (see feed openvr --list)")
    _summary("polls", polls, sent, devices)
    return ExitCode.OK
