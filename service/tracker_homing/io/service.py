"""`tracker-homing serve`: one Zenoh session serving one or many trackers.

The command, status and calibration queryables are declared once on
``{prefix}/*/...`` so that a query for a tracker this process does not serve
gets an ``unknown_tracker`` error reply instead of silence. Queries with
wildcards are answered for every matching tracker (status, calibration) and
never run a command. One service serves a given ``{prefix}/{id}``: at start it
refuses to serve a tracker whose ``alive`` token another service holds, and when
two start at once the later one (by start time, then Zenoh id) gives way.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import orjson
import zenoh

from .. import __version__
from ..contract.exit_codes import ExitCode
from ..contract.keys import EXPORT, TrackerKeys, is_tracker_id, split_key
from ..contract.payloads import CommandFailure, ServiceInfo
from ..core.export import parse_export
from ..core.homing import failure
from ..core.requests import command_name, parse_get, parse_put, query_parameters
from ..core.samples import Sample
from ..core.tracker import ReferenceConfig, TrackerCore
from .calibration_store import CalibrationError, calibration_path, check_writable
from .health import HealthFile
from .mavlink_udp import MavlinkReceiver, MavlinkSender, parse_tracker_map
from .reference_feed import ReferenceFeed
from .settings import ServiceSettings
from .signals import stop_on_signals
from .tracker_server import JSON, CommandOrigin, TrackerServer, ZenohReply, answering, reply
from .zenoh_config import service_config, zenoh_error_text

if TYPE_CHECKING:
    from .ros2_node import Ros2Node

log = logging.getLogger("tracker_homing")
_PEER_QUERY_S = 1.0  # how long start-up waits for another service's token or status
_DROP_WAIT_US = 50  # a DROP put waits at most this long for a congested link
_OVERSIZE_COUNTED = 64  # payloads up to this many times max_payload_bytes are counted


class ServiceError(Exception):
    """The service cannot start: a sentence for the operator (exit 2)."""


def _is_concrete(key: str) -> bool:
    return not any(c in key for c in "*$")


class HomingService:
    """The trackers of one process and their shared Zenoh entities."""

    def __init__(self, settings: ServiceSettings, info: ServiceInfo) -> None:
        self.settings = settings
        self.prefix = settings.prefix
        self.info = info
        self._stop = threading.Event()
        self._unrouted: Counter[str] = Counter()
        self._tracker_map = parse_tracker_map(settings.mavlink_trackers)
        out_tracker = settings.mavlink_out_tracker or settings.trackers[0]
        for tracker in {out_tracker, *self._tracker_map.values()}:
            if tracker not in settings.trackers:
                raise ServiceError(
                    f"MAVLink option names tracker {tracker!r}, which this service does not "
                    f"serve (it serves {', '.join(settings.trackers)})"
                )
        self._out_tracker = out_tracker
        self._mavlink_out: MavlinkSender | None = None
        self._mavlink_in: MavlinkReceiver | None = None
        self._queryables: list[zenoh.Queryable[None]] = []
        self._command_puts: zenoh.Subscriber[None] | None = None
        self._ticker: threading.Thread | None = None
        self._health: HealthFile | None = None
        self._ros2: Ros2Node | None = None
        self.trackers: dict[str, TrackerServer] = {}

    # --- life ---------------------------------------------------------------------------

    def start(self, session: zenoh.Session) -> None:
        """Opens MAVLink, loads every calibration and declares the Zenoh entities."""
        settings = self.settings
        if settings.mavlink_out:
            self._mavlink_out = MavlinkSender(
                settings.mavlink_out,
                frame=settings.mavlink_out_frame,
                max_rate_hz=settings.mavlink_out_rate,
            )
        congestion = (
            zenoh.CongestionControl.BLOCK
            if settings.homed_congestion == "block"
            else zenoh.CongestionControl.DROP
        )
        params = settings.homing_params()
        ref = settings.reference_tracker
        feed = None if ref is None else ReferenceFeed(params.avg_samples, settings.loss_timeout_s)
        if settings.ros2:
            from .ros2_node import Ros2Node

            self._ros2 = Ros2Node(session, settings)
        ros2 = self._ros2
        for tracker in settings.trackers:
            path = calibration_path(settings.calibration_path, tracker, self.prefix)
            core = TrackerCore(
                self.prefix,
                tracker,
                params,
                loss_timeout_s=settings.loss_timeout_s,
                calibration_path=str(path),
                service=self.info,
                version=__version__,
                reference=None
                if feed is None or ref is None or tracker == ref
                else ReferenceConfig(ref, settings.reference_mode, feed.read),
            )
            server = TrackerServer(
                core,
                path,
                max_payload_bytes=settings.max_payload_bytes,
                homed_congestion=congestion,
                mavlink_out=self._mavlink_out if tracker == self._out_tracker else None,
                reference_feed=feed if tracker == ref else None,
                pose_listener=ros2,
                on_calibration_changed=None if ros2 is None else ros2.on_calibration_changed,
            )
            self.trackers[tracker] = server
            server.start(session)
        every = TrackerKeys.every(self.prefix)
        self._queryables = [
            session.declare_queryable(every.cmd("*"), answering(self._on_command_query)),
            session.declare_queryable(
                every.status, answering(self._on_status_query, command="status")
            ),
            session.declare_queryable(
                every.calibration, answering(self._on_calibration_query, command="calibration")
            ),
        ]
        self._command_puts = session.declare_subscriber(every.cmd("*"), self._on_command_put)
        if ros2 is not None:
            ros2.serve(self.trackers)
        self._ticker = threading.Thread(target=self._tick_loop, name="tick", daemon=True)
        self._ticker.start()
        self._mavlink_in = self._start_mavlink_in()
        if self._mavlink_out is not None:
            log.info(
                "MAVLink out to %s: %s homed, frame %s, at most %g Hz",
                settings.mavlink_out,
                self._out_tracker,
                settings.mavlink_out_frame,
                settings.mavlink_out_rate,
                extra={"tracker": "-"},
            )
        if settings.health_file is not None:
            self._health = HealthFile(settings.health_file, session, self.trackers)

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
        if self._command_puts is not None:
            self._command_puts.undeclare()
        if self._ros2 is not None:
            self._ros2.close()
        if self._ticker is not None:
            self._ticker.join(timeout=1.0)
        if self._mavlink_out is not None:
            self._mavlink_out.close()
            log.info(
                "MAVLink out: %(sent)d sent, %(dropped)d dropped by the rate limit, "
                "%(errors)d errors",
                self._mavlink_out.stats(),
                extra={"tracker": "-"},
            )

    # --- routing ------------------------------------------------------------------------

    def _route(self, query: zenoh.Query) -> tuple[TrackerServer, list[str]] | None:
        """``(server, rest)`` of a concrete query key, or None after replying an error."""
        parts = split_key(self.prefix, str(query.key_expr))
        assert parts is not None
        tracker, rest = parts
        command = rest[-1] if rest else "query"  # the command, or status / calibration
        if not is_tracker_id(tracker):
            reply(
                query,
                None,
                failure(
                    command,
                    "bad_request",
                    f"invalid tracker id {tracker[:80]!r}: use 1 to 64 of A-Z a-z 0-9 _ -",
                ),
            )
            return None
        server = self.trackers.get(tracker)
        if server is None:
            served = ", ".join(self.trackers)
            reply(
                query,
                tracker,
                failure(
                    command,
                    "unknown_tracker",
                    f"this service does not serve tracker {tracker!r} (it serves {served})",
                ),
            )
            return None
        return server, rest

    def _on_command_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if not _is_concrete(key):
            reply(
                query,
                None,
                failure(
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
        server, rest = routed
        if rest[-1] == EXPORT:
            export = parse_export(
                query_parameters(str(query.parameters)),
                self.settings.ros2_base_frame.replace("{id}", server.tracker),
                self.settings.ros2_frame.replace("{id}", server.tracker),
            )
            result = export if isinstance(export, CommandFailure) else server.export(export)
            reply(query, server.tracker, result)
            return
        name = command_name(rest[-1])
        if name is None:
            reply(
                query,
                server.tracker,
                failure(
                    rest[-1][:80],
                    "bad_request",
                    f"unknown command {rest[-1][:80]!r}; use teach, zero, reset, load, cancel, "
                    "verify or export",
                ),
            )
            return
        payload = query.payload
        body = None if payload is None else payload.to_bytes()[: self.settings.max_payload_bytes]
        parameters = str(query.parameters)
        request = parse_get(name, query_parameters(parameters), body)
        server.command(request, ZenohReply(query), CommandOrigin("query", parameters, body))

    def _on_command_put(self, sample: zenoh.Sample) -> None:
        try:
            parts = split_key(self.prefix, str(sample.key_expr))
            if parts is None:
                return
            tracker, rest = parts
            server = self.trackers.get(tracker)
            name = command_name(rest[-1]) if rest else None
            if server is None or name is None:
                return
            payload = sample.payload
            if len(payload) > self.settings.max_payload_bytes:
                server.count_put("invalid")
                return
            body = payload.to_bytes()
            parsed = parse_put(name, body)
            if isinstance(parsed, str):
                server.count_put(parsed)
                return
            server.count_put("executed")
            server.command(parsed, None, CommandOrigin("put", "", body))
        except Exception:
            log.exception("command put failed", extra={"tracker": "-"})

    def _matching(self, query: zenoh.Query, leaf: str) -> list[TrackerServer] | None:
        key = str(query.key_expr)
        if _is_concrete(key):
            routed = self._route(query)
            return None if routed is None else [routed[0]]
        wanted = zenoh.KeyExpr(key)
        matches = [
            server
            for server in self.trackers.values()
            if wanted.intersects(zenoh.KeyExpr(f"{server.keys.base}/{leaf}"))
        ]
        if not matches:
            query.drop()
        return matches

    def _reply_each(
        self, query: zenoh.Query, leaf: str, document: Callable[[TrackerServer], bytes]
    ) -> None:
        servers = self._matching(query, leaf)
        if not servers:
            return
        try:
            for server in servers:
                query.reply(f"{server.keys.base}/{leaf}", document(server), encoding=JSON)
        finally:
            query.drop()

    def _on_status_query(self, query: zenoh.Query) -> None:
        unrouted = None if self._mavlink_in is None else dict(self._unrouted)
        self._reply_each(query, "status", lambda server: server.status(unrouted))

    def _on_calibration_query(self, query: zenoh.Query) -> None:
        self._reply_each(query, "calibration", TrackerServer.calibration)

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
                server.reject(f"mavlink_{reason}")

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


# --- one service per tracker ----------------------------------------------------------


def _describe(info: dict[str, Any] | None) -> str:
    if not isinstance(info, dict):
        return "a service that did not say who it is"
    return f"Zenoh id {info.get('zid')} on host {info.get('host')} (pid {info.get('pid')})"


def _other_services(
    session: zenoh.Session, keys: TrackerKeys, mine: str | None
) -> list[dict[str, Any] | None]:
    """The ``service`` records of other services answering ``status`` for ``keys``."""
    found: list[dict[str, Any] | None] = []
    for answer in session.get(
        keys.status, timeout=_PEER_QUERY_S, consolidation=zenoh.ConsolidationMode.NONE
    ):
        if answer.ok is None:
            continue
        try:
            info = orjson.loads(answer.ok.payload.to_bytes()).get("service")
        except (orjson.JSONDecodeError, AttributeError):
            info = None
        if not isinstance(info, dict) or info.get("zid") != mine:
            found.append(info)
    return found


def refuse_if_served(session: zenoh.Session, prefix: str, trackers: list[str]) -> None:
    """Raises :class:`ServiceError` when another service holds an ``alive`` token of ours."""
    for tracker in trackers:
        keys = TrackerKeys(prefix, tracker)
        tokens = [r for r in session.liveliness().get(keys.alive, timeout=_PEER_QUERY_S) if r.ok]
        if tokens:
            others = _other_services(session, keys, None)
            who = _describe(others[0]) if others else "a service that does not answer status"
            raise ServiceError(
                f"{keys.base} is already served by {who}; stop it first, or serve another "
                "tracker id or --prefix"
            )


def give_way_if_second(session: zenoh.Session, service: HomingService) -> None:
    """After declaring: when another service started at the same moment for one of our
    trackers, the later one (by start time, then Zenoh id) raises :class:`ServiceError`."""
    me = service.info
    for tracker in service.trackers:
        keys = TrackerKeys(service.prefix, tracker)
        for other in _other_services(session, keys, me.zid):
            if not isinstance(other, dict):
                continue
            try:
                theirs = (datetime.fromisoformat(str(other["started_at"])), str(other["zid"]))
            except (KeyError, ValueError):
                continue
            if theirs < (me.started_at, me.zid):
                raise ServiceError(f"{keys.base} is already served by {_describe(other)}")


# --- process --------------------------------------------------------------------------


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


def check_calibration_folders(settings: ServiceSettings) -> None:
    """Raises :class:`ServiceError` unless every tracker's calibration folder is writable."""
    folders = {
        calibration_path(settings.calibration_path, t, settings.prefix).parent
        for t in settings.trackers
    }
    for folder in sorted(folders):
        try:
            check_writable(Path(folder))
        except CalibrationError as exc:
            raise ServiceError(
                f"{exc.message}; fix the folder's permissions or choose another --calibration-path"
            ) from None


def check_ros2_packages(settings: ServiceSettings) -> None:
    """Raises :class:`ServiceError` when ros2 is on and its optional packages are missing."""
    if not settings.ros2:
        return
    missing = [name for name in ("rosbags", "xxhash") if importlib.util.find_spec(name) is None]
    if missing:
        raise ServiceError(
            f"ros2 needs the Python packages {' and '.join(missing)}: "
            "pip install 'tracker-homing[ros2]'"
        )


def _session_config(settings: ServiceSettings) -> zenoh.Config:
    config = service_config(settings.mode, settings.listen, settings.connect, settings.zenoh_config)
    # A payload of up to 64 times the limit reaches the service and is counted as too_large
    # without being copied; a larger one (a hostile 256 MB put) is dropped by Zenoh before it
    # is reassembled in memory. A DROP put gives up on a congested link (a subscriber that
    # stopped reading) within 50 µs.
    config.insert_json5(
        "transport/link/rx/max_message_size", str(_OVERSIZE_COUNTED * settings.max_payload_bytes)
    )
    config.insert_json5(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(_DROP_WAIT_US)
    )
    return config


def run_service(settings: ServiceSettings, stop: threading.Event) -> int:
    """Serves until ``stop`` is set (SIGINT/SIGTERM); returns the exit code (2: cannot start)."""
    stop_on_signals(
        stop, lambda name: log.info("%s received: stopping", name, extra={"tracker": "-"})
    )
    try:
        check_calibration_folders(settings)
        check_ros2_packages(settings)
    except ServiceError as exc:
        log.error("cannot serve: %s", exc, extra={"tracker": "-"})
        return ExitCode.USAGE
    config = _session_config(settings)
    opened: list[zenoh.Session] = []
    failures: list[Exception] = []

    def open_session() -> None:
        try:
            opened.append(zenoh.open(config))
        except Exception as exc:
            failures.append(exc)
        finally:
            ready.set()

    # zenoh.open blocks in client mode until a router answers; keep signals responsive.
    ready = threading.Event()
    threading.Thread(target=open_session, name="open", daemon=True).start()
    while not ready.wait(0.1) and not stop.is_set():
        pass
    if failures:
        log.error(
            "cannot open the Zenoh session: %s",
            zenoh_error_text(failures[0]),
            extra={"tracker": "-"},
        )
        return ExitCode.USAGE
    if not opened:
        log.info("stopped before the Zenoh session opened", extra={"tracker": "-"})
        logging.shutdown()
        os._exit(ExitCode.OK)  # the opening thread is blocked inside zenoh; do not wait for it
    with opened[0] as session:
        info = ServiceInfo(
            zid=str(session.info.zid()),
            host=socket.gethostname(),
            pid=os.getpid(),
            started_at=datetime.now(timezone.utc),
        )
        service = HomingService(settings, info)
        try:
            refuse_if_served(session, settings.prefix, settings.trackers)
            service.start(session)
            give_way_if_second(session, service)
        except (ServiceError, ValueError, OSError) as exc:
            log.error("cannot serve: %s", exc, extra={"tracker": "-"})
            service.close()
            return ExitCode.USAGE
        log.info(
            "serving %s under %s/ (Zenoh id %s)",
            ", ".join(service.trackers),
            settings.prefix,
            info.zid,
            extra={"tracker": "-"},
        )
        try:
            stop.wait()
        finally:
            service.close()
    log.info("stopped", extra={"tracker": "-"})
    return ExitCode.OK
