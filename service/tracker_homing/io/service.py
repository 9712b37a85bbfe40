"""`tracker-homing serve`: one Zenoh session serving one or many trackers.

The command, status and calibration queryables are declared once on
``{prefix}/*/...`` so that a query for a tracker this process does not serve
gets an ``unknown_tracker`` error reply instead of silence. Queries with
wildcards are answered for every matching tracker (status, calibration) and
never run a command.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from types import FrameType
from typing import Any

import orjson
import zenoh

from ..contract.keys import COMMANDS, is_tracker_id, split_key
from ..core.homing import CommandResult, error
from ..core.samples import Sample
from .health import HealthFile
from .mavlink_udp import MavlinkReceiver, MavlinkSender, parse_tracker_map
from .settings import ServiceSettings
from .tracker_server import JSON, TrackerServer
from .zenoh_config import service_config

log = logging.getLogger("tracker_homing")
_FALSY_TRIGGERS = (False, 0)


def _is_concrete(key: str) -> bool:
    return not any(c in key for c in "*$")


def _reply_error(query: zenoh.Query, tracker: str | None, result: CommandResult) -> None:
    try:
        query.reply_err(orjson.dumps({"tracker": tracker, **result.payload()}), encoding=JSON)
    finally:
        query.drop()


def _guarded(handler: Callable[[zenoh.Query], None]) -> Callable[[zenoh.Query], None]:
    """A queryable callback that answers ``internal`` instead of raising (no silent query)."""

    def callback(query: zenoh.Query) -> None:
        try:
            handler(query)
        except Exception as exc:
            log.exception("query %s failed", query.selector, extra={"tracker": "-"})
            _reply_error(query, None, error("query", "internal", f"internal error: {exc}"))

    return callback


def query_parameters(text: str) -> dict[str, str]:
    """``key=value`` pairs of selector parameters, split on ``;`` (Zenoh) or ``&`` (URLs)."""
    pairs = (part.partition("=") for part in re.split(r"[;&]", text) if part)
    return {key: value for key, _, value in pairs}


def is_trigger(payload: bytes) -> bool:
    """A put payload triggers a command unless it is JSON ``false`` or ``0`` (a falling edge)."""
    try:
        value = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return True
    return not (type(value) in (bool, int, float) and value in _FALSY_TRIGGERS)


class HomingService:
    """The trackers of one process and their shared Zenoh entities."""

    def __init__(self, session: zenoh.Session, settings: ServiceSettings) -> None:
        self.settings = settings
        self.prefix = settings.prefix
        self._stop = threading.Event()
        self._unrouted: Counter[str] = Counter()
        self._tracker_map = parse_tracker_map(settings.mavlink_trackers)
        out_tracker = settings.mavlink_out_tracker or settings.trackers[0]
        for tracker in {out_tracker, *self._tracker_map.values()}:
            if tracker not in settings.trackers:
                raise ValueError(
                    f"MAVLink option names tracker {tracker!r}, which this service does not "
                    f"serve (it serves {', '.join(settings.trackers)})"
                )
        self._out_tracker = out_tracker
        self._mavlink_out = (
            MavlinkSender(
                settings.mavlink_out,
                frame=settings.mavlink_out_frame,
                max_rate_hz=settings.mavlink_out_rate,
            )
            if settings.mavlink_out
            else None
        )
        congestion = (
            zenoh.CongestionControl.BLOCK
            if settings.homed_congestion == "block"
            else zenoh.CongestionControl.DROP
        )
        params = settings.homing_params()
        self.trackers = {
            tracker: TrackerServer(
                session,
                self.prefix,
                tracker,
                params,
                settings.calibration_path,
                loss_timeout_s=settings.loss_timeout_s,
                max_payload_bytes=settings.max_payload_bytes,
                homed_congestion=congestion,
                mavlink_out=self._mavlink_out if tracker == out_tracker else None,
            )
            for tracker in settings.trackers
        }
        p = self.prefix
        self._queryables = [
            session.declare_queryable(f"{p}/*/cmd/*", _guarded(self._on_command_query)),
            session.declare_queryable(f"{p}/*/status", _guarded(self._on_status_query)),
            session.declare_queryable(f"{p}/*/calibration", _guarded(self._on_calibration_query)),
        ]
        self._command_puts = session.declare_subscriber(f"{p}/*/cmd/*", self._on_command_put)
        self._ticker = threading.Thread(target=self._tick_loop, name="tick", daemon=True)
        self._ticker.start()
        self._mavlink_in = self._start_mavlink_in()
        if self._mavlink_out is not None:
            log.info(
                "MAVLink out to %s: %s homed, frame %s, at most %g Hz",
                settings.mavlink_out,
                out_tracker,
                settings.mavlink_out_frame,
                settings.mavlink_out_rate,
                extra={"tracker": "-"},
            )
        self._health = (
            None
            if settings.health_file is None
            else HealthFile(settings.health_file, session, self.trackers)
        )
        log.info(
            "serving %s under %s/",
            ", ".join(self.trackers),
            self.prefix,
            extra={"tracker": "-"},
        )

    # --- routing ------------------------------------------------------------------------

    def _route(self, query: zenoh.Query) -> tuple[str, list[str]] | None:
        """``(tracker, rest)`` of a concrete query key, or None after replying an error."""
        key = str(query.key_expr)
        parts = split_key(self.prefix, key)
        assert parts is not None
        tracker, rest = parts
        command = rest[-1] if rest else "query"  # the command, or status / calibration
        if not is_tracker_id(tracker):
            _reply_error(
                query,
                None,
                error(
                    command,
                    "bad_request",
                    f"invalid tracker id {tracker[:80]!r}: use 1 to 64 of A-Z a-z 0-9 _ -",
                ),
            )
            return None
        if tracker not in self.trackers:
            served = ", ".join(self.trackers)
            _reply_error(
                query,
                tracker,
                error(
                    command,
                    "unknown_tracker",
                    f"this service does not serve tracker {tracker!r} (it serves {served})",
                ),
            )
            return None
        return tracker, rest

    def _on_command_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if not _is_concrete(key):
            _reply_error(
                query,
                None,
                error(
                    key.rsplit("/", 1)[-1],
                    "bad_request",
                    f"commands need a concrete key such as {self.prefix}/vive1/cmd/teach, "
                    f"not {key!r}; nothing was run",
                ),
            )
            return
        routed = self._route(query)
        if routed is None:
            return
        tracker, rest = routed
        name = rest[-1]
        if name not in COMMANDS:
            _reply_error(
                query,
                tracker,
                error(name, "bad_request", f"unknown command {name!r}; use {', '.join(COMMANDS)}"),
            )
            return
        self.trackers[tracker].command(name, query_parameters(str(query.parameters)), query)

    def _on_command_put(self, sample: zenoh.Sample) -> None:
        try:
            parts = split_key(self.prefix, str(sample.key_expr))
            if parts is None:
                return
            tracker, rest = parts
            server = self.trackers.get(tracker)
            name = rest[-1]
            if server is None or name not in COMMANDS:
                return
            if is_trigger(sample.payload.to_bytes()):
                server.command(name, {}, None)
        except Exception:
            log.exception("command put failed", extra={"tracker": "-"})

    def _matching(self, query: zenoh.Query, leaf: str) -> list[TrackerServer] | None:
        key = str(query.key_expr)
        if _is_concrete(key):
            routed = self._route(query)
            return None if routed is None else [self.trackers[routed[0]]]
        wanted = zenoh.KeyExpr(key)
        matches = [
            server
            for tracker, server in self.trackers.items()
            if wanted.intersects(zenoh.KeyExpr(f"{self.prefix}/{tracker}/{leaf}"))
        ]
        if not matches:
            query.drop()
        return matches

    def _reply_each(
        self, query: zenoh.Query, leaf: str, document: Callable[[TrackerServer], dict[str, Any]]
    ) -> None:
        servers = self._matching(query, leaf)
        if not servers:
            return
        try:
            for server in servers:
                query.reply(
                    f"{self.prefix}/{server.tracker}/{leaf}",
                    orjson.dumps(document(server)),
                    encoding=JSON,
                )
        finally:
            query.drop()

    def _on_status_query(self, query: zenoh.Query) -> None:
        self._reply_each(query, "status", self._status_with_service)

    def _on_calibration_query(self, query: zenoh.Query) -> None:
        self._reply_each(query, "calibration", TrackerServer.calibration)

    def _status_with_service(self, server: TrackerServer) -> dict[str, Any]:
        doc = server.status()
        if self._mavlink_in is not None:
            doc["mavlink_unrouted"] = dict(self._unrouted)
        if self._mavlink_out is not None and server.tracker == self._out_tracker:
            doc["mavlink_out"] = self._mavlink_out.stats()
        return doc

    # --- timers and MAVLink -------------------------------------------------------------

    def _tick_loop(self) -> None:
        interval = min(0.05, self.settings.loss_timeout_s / 5.0)
        while not self._stop.wait(interval):
            now = time.monotonic()
            for server in self.trackers.values():
                try:
                    server.tick(now)
                except Exception:
                    server.log.exception("tick failed")

    def _start_mavlink_in(self) -> MavlinkReceiver | None:
        endpoint = self.settings.mavlink_in
        if endpoint is None:
            return None

        def on_pose(
            tracker: str, position: tuple[float, float, float], quat: Any, stamp: float
        ) -> None:
            server = self.trackers.get(tracker)
            if server is None:
                self._unrouted["unknown_tracker"] += 1
            else:
                server.ingest(Sample(position, quat, stamp))

        def on_reject(tracker: str | None, reason: str) -> None:
            server = self.trackers.get(tracker) if tracker is not None else None
            if server is None:
                self._unrouted[reason] += 1
            else:
                server.count_reject(f"mavlink_{reason}")

        receiver = MavlinkReceiver(
            endpoint,
            on_pose,
            on_reject,
            convention=self.settings.mavlink_convention,
            default_tracker=self.settings.trackers[0],
            tracker_map=self._tracker_map,
        )
        receiver.start()
        host, port = receiver.address
        log.info(
            "MAVLink in on %s (bound %s:%d, %s convention)",
            endpoint,
            host,
            port,
            self.settings.mavlink_convention,
            extra={"tracker": "-"},
        )
        return receiver

    # --- shutdown -----------------------------------------------------------------------

    def close(self) -> None:
        """Stops timers and MAVLink, answers held queries with ``shutting_down``."""
        self._stop.set()
        if self._health is not None:
            self._health.close()
        if self._mavlink_in is not None:
            self._mavlink_in.stop()
        for server in self.trackers.values():
            server.close()
        for queryable in self._queryables:
            queryable.undeclare()
        self._command_puts.undeclare()
        self._ticker.join(timeout=1.0)
        if self._mavlink_out is not None:
            self._mavlink_out.close()
            log.info(
                "MAVLink out: %(sent)d sent, %(dropped)d dropped by the rate limit, "
                "%(errors)d errors",
                self._mavlink_out.stats(),
                extra={"tracker": "-"},
            )


class _TrackerField(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "tracker"):
            record.tracker = "-"
        return True


def configure_logging(level: int = logging.INFO) -> None:
    """Log lines on stderr, each with the tracker id (``-`` for the service itself)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(_TrackerField())
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s [%(tracker)s] %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


def run_service(settings: ServiceSettings) -> int:
    """Serves until SIGINT/SIGTERM; returns the exit code."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("%s received: stopping", signal.Signals(signum).name, extra={"tracker": "-"})
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    config = service_config(settings.mode, settings.listen, settings.connect, settings.zenoh_config)
    opened: list[zenoh.Session] = []
    failure: list[Exception] = []

    def open_session() -> None:
        try:
            opened.append(zenoh.open(config))
        except Exception as exc:
            failure.append(exc)
        finally:
            ready.set()

    # zenoh.open blocks in client mode until a router answers; keep signals responsive.
    ready = threading.Event()
    threading.Thread(target=open_session, name="open", daemon=True).start()
    while not ready.wait(0.1) and not stop.is_set():
        pass
    if failure:
        log.error("cannot open the Zenoh session: %s", failure[0], extra={"tracker": "-"})
        return 1
    if not opened:
        log.info("stopped before the Zenoh session opened", extra={"tracker": "-"})
        logging.shutdown()
        os._exit(0)  # the opening thread is blocked inside zenoh; do not wait for it
    with opened[0] as session:
        service = HomingService(session, settings)
        try:
            stop.wait()
        finally:
            service.close()
    log.info("stopped", extra={"tracker": "-"})
    return 0
