"""Client sides of the CLI: one-shot commands, `watch`, and the MAVLink bridge."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections import deque
from types import FrameType
from typing import Any

import orjson
import zenoh

from ..contract.keys import COMMANDS, TrackerKeys, is_tracker_id
from ..io.mavlink_udp import MavlinkReceiver, parse_tracker_map
from ..io.settings import DEFAULT_ENDPOINT
from ..io.zenoh_config import client_config

EXIT_OK, EXIT_ERROR_REPLY, EXIT_NO_REPLY = 0, 1, 2
JSON = zenoh.Encoding.APPLICATION_JSON


def _print_json(doc: Any) -> None:
    sys.stdout.write(json.dumps(doc, indent=2) + "\n")
    sys.stdout.flush()


def _selector(args: argparse.Namespace) -> str:
    keys = TrackerKeys(args.prefix, args.tracker)
    if args.command in COMMANDS:
        key = keys.cmd(args.command)
        samples = getattr(args, "samples", None)
        return key if samples is None else f"{key}?samples={samples}"
    return keys.status if args.command == "status" else keys.calibration


def _decode(payload: bytes) -> Any:
    try:
        return orjson.loads(payload)
    except orjson.JSONDecodeError:
        return None


def pick_reply(replies: list[tuple[bool, Any]]) -> tuple[bool, Any] | None:
    """The reply that answers: an ok one, else an error from a service that owns the tracker.

    Every service process answers ``unknown_tracker`` for trackers it does not serve,
    so that error counts only when no other reply came.
    """
    for ok, doc in replies:
        if ok:
            return ok, doc
    owned = [
        r
        for r in replies
        if not (isinstance(r[1], dict) and r[1].get("error") == "unknown_tracker")
    ]
    chosen = owned or replies
    return chosen[0] if chosen else None


def query(session: zenoh.Session, selector: str, timeout_s: float) -> list[tuple[bool, Any]]:
    """All replies to ``selector`` as ``(ok, JSON)``; non-JSON replies are skipped."""
    replies: list[tuple[bool, Any]] = []
    for reply in session.get(
        selector, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE
    ):
        if reply.ok is not None:
            doc = _decode(reply.ok.payload.to_bytes())
            ok = True
        else:
            doc = _decode(reply.err.payload.to_bytes())
            ok = False
        if doc is not None:
            replies.append((ok, doc))
    return replies


def _open(args: argparse.Namespace, wait: bool = False) -> zenoh.Session | None:
    config = client_config(args.connect, args.timeout, args.zenoh_config, wait=wait)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        where = ", ".join(args.connect or [DEFAULT_ENDPOINT])
        print(f"tracker-homing: cannot reach Zenoh at {where}: {exc}", file=sys.stderr)
        return None


def run_client_command(args: argparse.Namespace) -> int:
    """teach|zero|reset|load|status|calibration: one query, one printed reply."""
    if not is_tracker_id(args.tracker):
        print(f"tracker-homing: invalid tracker id {args.tracker!r}", file=sys.stderr)
        return EXIT_ERROR_REPLY
    session = _open(args)
    if session is None:
        return EXIT_NO_REPLY
    with session:
        replies = query(session, _selector(args), args.timeout)
    chosen = pick_reply(replies)
    if chosen is None:
        print(
            f"tracker-homing: no reply for {args.tracker!r} within {args.timeout:g} s "
            "(is the service running and connected?)",
            file=sys.stderr,
        )
        return EXIT_NO_REPLY
    ok, doc = chosen
    _print_json(doc)
    if ok:
        return EXIT_OK
    message = doc.get("message") if isinstance(doc, dict) else None
    print(f"tracker-homing: {message or doc}", file=sys.stderr)
    return EXIT_ERROR_REPLY


def _format_pose(doc: dict[str, Any], rate_hz: float) -> str:
    p = doc["position"]
    gamma, beta, alpha = doc["zyx_deg"]
    flags = "".join(
        (
            "H" if doc["home_done"] else "-",
            "Z" if doc["zero_done"] else "-",
            str(doc["teach_point_order"]),
            "A" if doc["waiting_for_avg"] else "-",
        )
    )
    return (
        f"{doc['tracker']} {doc['frame']:5} {rate_hz:7.1f} Hz  "
        f"x {p['x'] * 1000:9.2f} y {p['y'] * 1000:9.2f} z {p['z'] * 1000:9.2f} mm  "
        f"zyx {gamma:8.2f} {beta:7.2f} {alpha:8.2f} deg  [{flags}] seq {doc['seq']}"
    )


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return stop


def run_watch(args: argparse.Namespace) -> int:
    """Shows the live homed pose, refreshing one line in place (flags: Homed Zeroed order Avg)."""
    stop = _stop_on_signals()
    session = _open(args, wait=True)
    if session is None:
        return EXIT_NO_REPLY
    latest: list[bytes] = []
    arrivals: deque[float] = deque(maxlen=10_000)

    def on_pose(sample: zenoh.Sample) -> None:
        latest[:] = [sample.payload.to_bytes()]
        arrivals.append(time.monotonic())

    tty = sys.stdout.isatty()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    with session:
        session.declare_subscriber(TrackerKeys(args.prefix, args.tracker).homed, on_pose)
        while not stop.wait(0.1):
            now = time.monotonic()
            rate = sum(1 for t in list(arrivals) if now - t <= 1.0)
            doc = _decode(latest[0]) if latest else None
            line = (
                _format_pose(doc, float(rate))
                if isinstance(doc, dict)
                else f"waiting for {args.prefix}/{args.tracker}/homed ..."
            )
            sys.stdout.write(f"\r\033[K{line}" if tty else line + "\n")
            sys.stdout.flush()
            if deadline is not None and now >= deadline:
                break
    if tty:
        sys.stdout.write("\n")
    return EXIT_OK


def run_bridge(args: argparse.Namespace) -> int:
    """MAVLink VISION_POSITION_ESTIMATE in, raw samples out on ``{prefix}/{id}/raw``.

    The UDP port is bound before the Zenoh session opens, so a bad endpoint or
    mapping fails at once (exit 2). ``seq`` counts per tracker from 1; ``stamp``
    is the message's usec / 1e6 (receive time when usec is 0).
    """
    stop = _stop_on_signals()
    publishers: dict[str, zenoh.Publisher] = {}
    seqs: dict[str, int] = {}
    rejected: dict[str, int] = {}
    session_box: list[zenoh.Session] = []

    def on_pose(tracker: str, position: Any, quat: Any, stamp: float) -> None:
        pub = publishers.get(tracker)
        if pub is None:
            pub = publishers[tracker] = session_box[0].declare_publisher(
                TrackerKeys(args.prefix, tracker).raw, encoding=JSON
            )
        w, x, y, z = quat
        seq = seqs[tracker] = seqs.get(tracker, 0) + 1
        pub.put(
            orjson.dumps(
                {
                    "position": dict(zip("xyz", position, strict=True)),
                    "orientation": {"x": x, "y": y, "z": z, "w": w},
                    "stamp": stamp,
                    "seq": seq,
                }
            )
        )

    def on_reject(_tracker: str | None, reason: str) -> None:
        rejected[reason] = rejected.get(reason, 0) + 1

    try:
        if not is_tracker_id(args.tracker):
            raise ValueError(f"invalid tracker id {args.tracker!r}")
        receiver = MavlinkReceiver(
            args.mavlink_in,
            on_pose,
            on_reject,
            convention=args.convention,
            default_tracker=args.tracker,
            tracker_map=parse_tracker_map(args.mavlink_tracker),
        )
    except ValueError as exc:
        print(f"tracker-homing mavlink-bridge: {exc}", file=sys.stderr)
        return 2
    try:
        session = _open(args, wait=True)
        if session is None:
            return EXIT_NO_REPLY
        with session:
            session_box.append(session)
            host, port = receiver.address
            with receiver:
                print(
                    f"tracker-homing: bridging {args.mavlink_in} (bound {host}:{port}, "
                    f"{args.convention} convention) to {args.prefix}/*/raw",
                    file=sys.stderr,
                    flush=True,
                )
                stop.wait()
    finally:
        receiver.stop()
    if rejected:
        print(f"tracker-homing: dropped datagrams by reason: {rejected}", file=sys.stderr)
    return EXIT_OK
