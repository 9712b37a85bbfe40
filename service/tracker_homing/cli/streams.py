"""The long-running client commands: ``watch`` (the live homed pose) and ``mavlink-bridge``.

Both stop within a fraction of a second of SIGINT/SIGTERM or at ``--duration``, in every
state (connecting included), and exit 0 then; 3 when Zenoh cannot be reached within
``--timeout`` (or ``--duration`` ends first); 2 for a usage error. ``watch`` first asks
the tracker's status, as ``status`` does: when no service owns the tracker it says so at
once and exits as ``status`` would (1 when services answer that they do not serve it, 3
when nobody answers).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import deque
from typing import Any

import orjson
import zenoh

from ..contract.exit_codes import CommandFailed, ExitCode
from ..contract.keys import TrackerKeys
from ..contract.payloads import HomedPose, quaternion_json, vector_json
from ..contract.reading import Unreadable, read_json
from ..io.client import (
    Interrupted,
    NoReply,
    TrackerClient,
    UnreadableReply,
    client_config,
    open_session,
)
from ..io.mavlink_udp import MavlinkReceiver, parse_tracker_map
from .commands import check_target, say, where
from .progress import homed_poses, jitter_text, spread_of

JSON = zenoh.Encoding.APPLICATION_JSON


def _ends(args: argparse.Namespace) -> float | None:
    return None if args.duration is None else time.monotonic() + args.duration


def _open(
    args: argparse.Namespace, stop: threading.Event, ends: float | None
) -> zenoh.Session | None:
    """The session (reconnecting after a restart of its peer), or None when stopped first."""
    check_target(args)
    timeout = args.timeout if ends is None else min(args.timeout, ends - time.monotonic())
    return open_reconnecting(args, stop, max(0.0, timeout))


def open_reconnecting(
    args: argparse.Namespace, stop: threading.Event, timeout_s: float
) -> zenoh.Session | None:
    """A client session of ``args`` that reconnects after a restart of its peer, opened within
    ``timeout_s``; None when ``stop`` came first."""
    config = client_config(
        args.connect,
        timeout_s,
        args.zenoh_config,
        reconnect=True,
        config_label=args.zenoh_config_source,
    )
    try:
        return open_session(config, timeout_s=timeout_s, stop=stop, where=where(args))
    except Interrupted:
        return None


def _wait(stop: threading.Event, ends: float | None, interval_s: float | None = None) -> bool:
    """Wait for ``interval_s`` (None: until the end); False once it is time to stop."""
    if ends is not None:
        remaining = ends - time.monotonic()
        interval_s = remaining if interval_s is None else min(interval_s, remaining)
    if interval_s is not None and interval_s <= 0.0:
        return False
    return not stop.wait(interval_s)


def format_pose(pose: HomedPose, rate_hz: float) -> str:
    """One ``watch`` line: rate, position [mm], ZYX [deg], flags [Homed Zeroed order Avg]."""
    p = pose.position
    gamma, beta, alpha = pose.zyx_deg
    flags = "".join(
        (
            "H" if pose.home_done else "-",
            "Z" if pose.zero_done else "-",
            str(pose.teach_point_order),
            "A" if pose.waiting_for_avg else "-",
        )
    )
    return (
        f"{pose.tracker} {pose.frame:5} {rate_hz:7.1f} Hz  "
        f"x {p.x * 1000:9.2f} y {p.y * 1000:9.2f} z {p.z * 1000:9.2f} mm  "
        f"zyx {gamma:8.2f} {beta:7.2f} {alpha:8.2f} deg  [{flags}] seq {pose.seq}"
    )


def read_pose(payload: bytes) -> HomedPose:
    """A homed-pose payload as its model (unknown fields ignored); UnreadableReply (exit 3)
    naming the first problem when it does not match the contract."""
    try:
        return read_json(HomedPose, payload, "a homed pose")
    except Unreadable as exc:
        raise UnreadableReply(str(exc)) from None


def _refusal(
    session: zenoh.Session, args: argparse.Namespace, stop: threading.Event, ends: float | None
) -> ExitCode | None:
    """None when a service owns the tracker (it answers its status); else the exit code of
    ``status`` for the same tracker, its sentence said on stderr (NoReply raised: exit 3)."""
    timeout = args.timeout if ends is None else min(args.timeout, ends - time.monotonic())
    client = TrackerClient(session, args.tracker, args.prefix, stop=stop)
    try:
        reply = client.status(timeout_s=max(0.05, timeout))
    except Interrupted:
        return ExitCode.OK
    except NoReply:
        if ends is not None and time.monotonic() >= ends:
            return ExitCode.OK  # --duration ended first
        raise
    if not reply.ok:
        say(reply.message)  # e.g. unknown_tracker: "this service does not serve tracker ..."
        return ExitCode.REFUSED
    return None


def run_watch(args: argparse.Namespace, stop: threading.Event) -> ExitCode:
    """Show the live homed pose, one line refreshed in place on a terminal (else one per 0.1 s),
    once the tracker's service has answered its status (else the exit code of ``status``);
    with ``--jitter N`` also the noise of the last N poses (RMS and peak about their mean)."""
    ends = _ends(args)
    session = _open(args, stop, ends)
    if session is None:
        return ExitCode.OK
    latest: list[bytes] = []
    arrivals: deque[float] = deque(maxlen=10_000)
    recent: deque[bytes] = deque(maxlen=args.jitter or 1)

    def on_pose(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        latest[:] = [payload]
        recent.append(payload)
        arrivals.append(time.monotonic())

    tty = sys.stdout.isatty()
    key = TrackerKeys(args.prefix, args.tracker).homed
    with session:
        session.declare_subscriber(key, on_pose)
        refused = _refusal(session, args, stop, ends)
        if refused is not None:
            return refused
        while _wait(stop, ends, 0.1):
            now = time.monotonic()
            rate = sum(1 for t in list(arrivals) if now - t <= 1.0)
            pose = read_pose(latest[0]) if latest else None
            line = f"waiting for {key} ..." if pose is None else format_pose(pose, float(rate))
            if args.jitter:
                line += "  " + jitter_text(spread_of(homed_poses(map(read_pose, list(recent)))))
            sys.stdout.write(f"\r\033[K{line}" if tty else line + "\n")
            sys.stdout.flush()
    if tty:
        sys.stdout.write("\n")
    return ExitCode.OK


def run_bridge(args: argparse.Namespace, stop: threading.Event) -> ExitCode:
    """MAVLink VISION_POSITION_ESTIMATE in, raw samples out on ``{prefix}/{id}/raw``.

    The UDP port is bound before the Zenoh session opens, so a bad endpoint or mapping
    fails at once (exit 2). ``seq`` counts per tracker from 1; ``stamp`` is the message's
    usec / 1e6 (receive time when usec is 0).
    """
    ends = _ends(args)
    publishers: dict[str, zenoh.Publisher] = {}
    seqs: dict[str, int] = {}
    rejected: dict[str, int] = {}
    session_box: list[zenoh.Session] = []

    def on_pose(tracker: str, position: Any, quat: Any, stamp: float) -> None:
        if not session_box:
            return
        pub = publishers.get(tracker)
        if pub is None:
            pub = publishers[tracker] = session_box[0].declare_publisher(
                TrackerKeys(args.prefix, tracker).raw, encoding=JSON
            )
        seq = seqs[tracker] = seqs.get(tracker, 0) + 1
        pub.put(
            orjson.dumps(
                {
                    "position": vector_json(position),
                    "orientation": quaternion_json(quat),
                    "stamp": stamp,
                    "seq": seq,
                }
            )
        )

    def on_reject(_tracker: str | None, reason: str) -> None:
        rejected[reason] = rejected.get(reason, 0) + 1

    check_target(args)
    try:
        receiver = MavlinkReceiver(
            args.mavlink_in,
            on_pose,
            on_reject,
            convention=args.convention,
            default_tracker=args.tracker,
            tracker_map=parse_tracker_map(args.mavlink_tracker),
        )
    except ValueError as exc:
        raise CommandFailed(str(exc), ExitCode.USAGE) from None
    try:
        session = _open(args, stop, ends)
        if session is None:
            return ExitCode.OK
        with session:
            session_box.append(session)
            host, port = receiver.address
            with receiver:
                say(
                    f"bridging {args.mavlink_in} (bound {host}:{port}, {args.convention} "
                    f"convention) to {args.prefix}/*/raw"
                )
                _wait(stop, ends)
            session_box.clear()
    finally:
        receiver.stop()
    if rejected:
        say(f"dropped datagrams by reason: {rejected}")
    return ExitCode.OK
