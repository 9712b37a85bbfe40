"""`tracker-homing serve`: one Zenoh session serving one or many trackers.

The command, status and calibration queryables are declared once on
``{prefix}/*/...`` so that a query for a tracker this process does not serve
gets an ``unknown_tracker`` error reply instead of silence. Queries with
wildcards are answered for every matching tracker (status, calibration) and
never run a command. One service serves a given ``{prefix}/{id}``: at start it
refuses to serve a tracker whose ``alive`` token another service holds, and when
two start at once the later one (by start time, then Zenoh id) gives way. Behind a router a
second session with the service's identity must see the service's own token and status, so
that an access control denying these checks stops the service instead of blinding it.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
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
from ..contract.exit_codes import CommandFailed, ExitCode
from ..contract.keys import EXPORT, HISTORY, TrackerKeys, is_tracker_id, split_key
from ..contract.payloads import CommandFailure, ServiceInfo
from ..core.homing import failure
from ..core.samples import Sample
from ..core.tracker import ReferenceConfig, TrackerCore
from ..wire.export import parse_export
from ..wire.requests import command_name, parse_get, parse_put, query_parameters
from .calibration_store import (
    CalibrationError,
    calibration_path,
    check_writable,
    file_to_write,
    load_calibration,
)
from .health import HealthFile
from .mavlink_udp import (
    MavlinkReceiver,
    MavlinkSender,
    check_udpin,
    check_udpout,
    parse_tracker_map,
)
from .reference_feed import ReferenceFeed
from .sample_kernel import KERNEL, KERNEL_ORIGIN
from .sessions import JSON, NotOpened, ZenohReply, answering, open_interruptibly, reply
from .settings import ServiceSettings
from .signals import stop_on_signals
from .tracker_server import CommandOrigin, TrackerServer
from .zenoh_config import service_config, set_service_runtime, zenoh_error_text

if TYPE_CHECKING:
    from .ros2_node import Ros2Node

log = logging.getLogger("tracker_homing")
_PEER_QUERY_S = 1.0  # how long start-up waits for another service's token or status
_SELF_CHECK_S = 3.0  # how long the uniqueness check waits to see the service's own entities
_SELF_CHECK_POLL_S = 0.05
_DROP_WAIT_US = 50  # a DROP put waits at most this long for a congested link
_BLOCK_CLOSE_US = 1_000_000  # a BLOCK put gives a link that takes nothing this long, then closes it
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
        self._tracker_map = mavlink_tracker_map(settings)
        self._out_tracker = settings.mavlink_out_tracker or settings.trackers[0]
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
        log.info("sample kernel: %s (%s)", KERNEL, KERNEL_ORIGIN, extra={"tracker": "-"})
        if not Path(settings.calibration_path).is_absolute():
            log.info(
                "calibration path %s is relative to the working folder %s "
                "(a start from another folder uses other files)",
                settings.calibration_path,
                Path.cwd(),
            )
        for tracker in settings.trackers:
            path = calibration_path(settings.calibration_path, tracker, self.prefix).absolute()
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
                kernel=KERNEL,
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
        if rest[-1] == HISTORY:
            reply(query, server.tracker, server.history())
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
                    "verify, pivot, tool, fit, export or history",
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
            if sample.kind != zenoh.SampleKind.PUT:  # only puts and gets are commands
                server.count_put("not_put")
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
            log.exception("command put failed")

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


def give_way_if_second(
    session: zenoh.Session, service: HomingService, probe: zenoh.Config | None = None
) -> None:
    """After declaring: when another service started at the same moment for one of our
    trackers, the later one (by start time, then Zenoh id) raises :class:`ServiceError`.

    With ``probe`` (the config of a second session with the service's own identity, see
    :func:`probe_config`) the other services are looked for from that session, and each
    tracker's own ``alive`` token and ``status`` reply must be seen from it too: a router's
    access control that denies the service these queries makes them come back empty, exactly
    like a cell with no other service (Zenoh does not tell a denied query from an unanswered
    one), so without this positive control a second service would start unseen.
    """
    if probe is None:
        for tracker in service.trackers:
            keys = TrackerKeys(service.prefix, tracker)
            _give_way(keys, service.info, _other_services(session, keys, service.info.zid))
        return
    try:
        checker = zenoh.open(probe)
    except zenoh.ZError as exc:
        raise ServiceError(
            "cannot open a second Zenoh session to check that no other service serves these "
            f"trackers: {zenoh_error_text(exc)}"
        ) from None
    with checker:
        for tracker in service.trackers:
            keys = TrackerKeys(service.prefix, tracker)
            _see_own_token(checker, keys)
            _give_way(keys, service.info, _see_own_status(checker, keys, service.info.zid))


def _give_way(keys: TrackerKeys, me: ServiceInfo, others: list[dict[str, Any] | None]) -> None:
    for other in others:
        if not isinstance(other, dict):
            continue
        try:
            theirs = (datetime.fromisoformat(str(other["started_at"])), str(other["zid"]))
        except (KeyError, ValueError):
            continue
        if theirs < (me.started_at, me.zid):
            raise ServiceError(f"{keys.base} is already served by {_describe(other)}")


def _denied(keys: TrackerKeys, what: str, grant: str) -> ServiceError:
    return ServiceError(
        f"{keys.base}: the check that no other service serves it is denied: a session with "
        f"this service's credentials does not see {what} (a router's access control must "
        f"allow the service role {grant}; see the secure router config)"
    )


def _see_own_token(checker: zenoh.Session, keys: TrackerKeys) -> None:
    """Waits until ``checker`` sees an ``alive`` token of ``keys`` (ours is declared)."""
    deadline = time.monotonic() + _SELF_CHECK_S
    while not any(
        r.ok is not None for r in checker.liveliness().get(keys.alive, timeout=_PEER_QUERY_S)
    ):
        if time.monotonic() >= deadline:
            raise _denied(
                keys,
                "its own alive token",
                f"liveliness_query on {keys.alive} and the liveliness_token back",
            )
        time.sleep(_SELF_CHECK_POLL_S)


def _see_own_status(
    checker: zenoh.Session, keys: TrackerKeys, mine: str
) -> list[dict[str, Any] | None]:
    """The other services answering ``status`` of ``keys``, once ``checker`` got our own."""
    deadline = time.monotonic() + _SELF_CHECK_S
    while True:
        answers = _other_services(checker, keys, None)
        others = [a for a in answers if not (isinstance(a, dict) and a.get("zid") == mine)]
        if len(others) < len(answers):
            return others
        if time.monotonic() >= deadline:
            raise _denied(keys, "its own status reply", f"query on {keys.status} and the reply")
        time.sleep(_SELF_CHECK_POLL_S)


def probe_config(settings: ServiceSettings) -> zenoh.Config | None:
    """The config of the uniqueness check's second session, for a service behind a router
    (where access control lives): a client of the service's own connect endpoints with its
    identity (credentials, TLS), listening nowhere; None when it connects to nothing."""
    config = _session_config(settings)
    connect = orjson.loads(config.get_json("connect/endpoints") or "[]")
    if isinstance(connect, dict):  # per-mode endpoints
        connect = connect.get(orjson.loads(config.get_json("mode") or '"peer"'), [])
    if not connect:
        return None
    probe = {
        "mode": "client",
        "connect/endpoints": connect,
        "listen/endpoints": [],
        "connect/timeout_ms": round(_SELF_CHECK_S * 1000),
        "connect/exit_on_failure": True,
        "scouting/multicast/enabled": False,
    }
    for key, value in probe.items():
        config.insert_json5(key, orjson.dumps(value).decode())
    return config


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


def mavlink_tracker_map(settings: ServiceSettings) -> dict[tuple[int, int | None], str]:
    """The ``--mavlink-tracker`` map; :class:`ServiceError` when a MAVLink option is malformed
    or names a tracker this service does not serve."""
    try:
        tracker_map = parse_tracker_map(settings.mavlink_trackers)
    except ValueError as exc:
        raise ServiceError(f"--mavlink-tracker: {exc}") from None
    named = [
        (f"--mavlink-tracker {s}", t)
        for s, t in zip(settings.mavlink_trackers, tracker_map.values(), strict=True)
    ]
    if settings.mavlink_out_tracker is not None:
        named.append(
            (f"--mavlink-out-tracker {settings.mavlink_out_tracker}", settings.mavlink_out_tracker)
        )
    for option, tracker in named:
        if tracker not in settings.trackers:
            raise ServiceError(
                f"{option} names tracker {tracker!r}, which this service does not serve (it "
                f"serves {', '.join(settings.trackers)}): add --tracker {tracker} or fix the id"
            )
    return tracker_map


def check_mavlink(settings: ServiceSettings) -> None:
    """Raises :class:`ServiceError` unless the MAVLink options can work: the map, the trackers
    they name, ``--mavlink-in`` (parses, resolves, its port is free) and ``--mavlink-out``."""
    mavlink_tracker_map(settings)
    for option, endpoint, check in (
        ("--mavlink-in", settings.mavlink_in, check_udpin),
        ("--mavlink-out", settings.mavlink_out, check_udpout),
    ):
        if endpoint is None:
            continue
        try:
            check(endpoint)
        except (ValueError, OSError) as exc:
            raise ServiceError(f"{option}: {exc}") from None


def _missing_folders(folder: Path) -> list[Path]:
    """``folder`` and those of its parents that do not exist yet, deepest first."""
    missing = []
    for path in (folder, *folder.parents):
        if path.exists():
            break
        missing.append(path)
    return missing


def check_calibration_files(settings: ServiceSettings) -> None:
    """Raises :class:`ServiceError` unless every tracker's calibration file is its own: not
    another prefix's or tracker's, not shared by two trackers (symbolic links followed), not a
    loop of links. Creates nothing."""
    files: dict[Path, str] = {}
    for tracker in settings.trackers:
        path = calibration_path(settings.calibration_path, tracker, settings.prefix)
        try:
            written = file_to_write(path).absolute()
            load_calibration(path, tracker, settings.prefix)
        except CalibrationError as exc:
            if exc.code == "save_failed":
                raise ServiceError(exc.message) from None
            if exc.owner is not None:
                raise ServiceError(
                    f"{exc.message}: another service's file; give each service and tracker "
                    "its own ({prefix} and {id} in --calibration-path)"
                ) from None
        if written in files:
            raise ServiceError(
                f"trackers {files[written]!r} and {tracker!r} would share the calibration file "
                f"{written}; give each its own"
            )
        files[written] = tracker


def check_calibration_folders(settings: ServiceSettings) -> list[Path]:
    """Raises :class:`ServiceError` unless every tracker's calibration folder (that of the file
    a save writes: a symbolic link is followed) is writable; returns the folders this created,
    deepest first (:func:`remove_empty_folders`)."""
    folders = {
        file_to_write(calibration_path(settings.calibration_path, t, settings.prefix)).parent
        for t in settings.trackers
    }
    created: list[Path] = []
    for folder in sorted(folders):
        missing = _missing_folders(Path(folder).absolute())
        try:
            check_writable(Path(folder))
        except CalibrationError as exc:
            remove_empty_folders(created + missing)
            raise ServiceError(
                f"{exc.message}; fix the folder's permissions or choose another --calibration-path"
            ) from None
        created = missing + created
    return created


def remove_empty_folders(folders: list[Path]) -> None:
    """Removes each of ``folders`` (deepest first) that exists and is empty: what a start that
    failed made, so that it leaves nothing behind."""
    for folder in folders:
        with contextlib.suppress(OSError):
            folder.rmdir()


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


_IDENTITIES = (  # what lets a router's access control tell this session from another
    "transport/auth/usrpwd/user",
    "transport/link/tls/connect_certificate",
    "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/private_key_pem",
)


def warn_if_ros2_open(settings: ServiceSettings, config: zenoh.Config) -> None:
    """Warns when ROS 2 Trigger services are offered by a session without an identity: then
    no access control can keep any ROS 2 node of the domain from commanding the trackers."""
    if not settings.ros2 or settings.ros2_read_only:
        return
    if any(orjson.loads(config.get_json(path) or "null") for path in _IDENTITIES):
        return
    log.warning(
        "ROS 2 without access control: any ROS 2 node in domain %d that reaches this service "
        "can teach, zero, reset or load its trackers through the Trigger services; use the "
        "secure deployment (credentials and the router's roles) or --ros2-read-only",
        settings.ros_domain(),
    )


def _session_config(settings: ServiceSettings) -> zenoh.Config:
    config = service_config(settings.mode, settings.listen, settings.connect, settings.zenoh_config)
    # A payload of up to 64 times the limit reaches the service and is counted as too_large
    # without being copied; a larger one (a hostile 256 MB put) is dropped by Zenoh before it
    # is reassembled in memory. A DROP put gives up on a congested link (a subscriber that
    # stopped reading) within 50 µs; a BLOCK put (--homed-congestion block) waits 1 s for it,
    # not Zenoh's 5 s, before Zenoh closes that link.
    config.insert_json5(
        "transport/link/rx/max_message_size", str(_OVERSIZE_COUNTED * settings.max_payload_bytes)
    )
    congestion = "transport/link/tx/queue/congestion_control"
    config.insert_json5(f"{congestion}/drop/wait_before_drop", str(_DROP_WAIT_US))
    config.insert_json5(f"{congestion}/block/wait_before_close", str(_BLOCK_CLOSE_US))
    return config


def _mode(config: zenoh.Config) -> str:
    return str(json.loads(config.get_json("mode") or "null") or "peer")


def _endpoints(config: zenoh.Config, key: str) -> str:
    """The endpoints of ``config`` under ``key``, for a log line (``none`` when empty)."""
    endpoints = json.loads(config.get_json(key) or "[]")
    if isinstance(endpoints, dict):  # the per-mode form: {"peer": [...], "router": [...]}
        endpoints = endpoints.get(_mode(config), [])
    if not isinstance(endpoints, list) or not endpoints:
        return "none"
    return ", ".join(str(e) for e in endpoints)


def _log_session(config: zenoh.Config, runtime: str | None) -> None:
    log.info(
        "Zenoh %s session: listening on %s, connecting to %s; ZENOH_RUNTIME %s",
        _mode(config),
        _endpoints(config, "listen/endpoints"),
        _endpoints(config, "connect/endpoints"),
        runtime or "not set (Zenoh's default threads)",
    )


def run_service(settings: ServiceSettings, stop: threading.Event) -> int:
    """Serves until ``stop`` is set (SIGINT/SIGTERM); returns the exit code (2: cannot start)."""
    stop_on_signals(stop, lambda name: log.info("%s received: stopping", name))
    try:
        check_mavlink(settings)
        check_ros2_packages(settings)
        check_calibration_files(settings)
        created = check_calibration_folders(settings)
    except ServiceError as exc:
        raise CommandFailed(str(exc), ExitCode.USAGE) from None
    try:
        return _serve(settings, stop)
    except CommandFailed:
        remove_empty_folders(created)
        raise


def _serve(settings: ServiceSettings, stop: threading.Event) -> int:
    """Opens the session and serves; :class:`CommandFailed` (exit 2) when it cannot start."""
    runtime = set_service_runtime(os.environ)  # before the first session of the process
    config = _session_config(settings)
    _log_session(config, runtime)
    warn_if_ros2_open(settings, config)
    try:  # zenoh.open blocks in client mode until a router answers: signals stay answered
        opened = open_interruptibly(config, timeout_s=None, stop=stop)
    except NotOpened as exc:
        if exc.kind == "failed":
            raise CommandFailed(
                f"cannot open the Zenoh session: {exc.detail}", ExitCode.USAGE
            ) from None
        log.info("stopped before the Zenoh session opened")
        logging.shutdown()
        os._exit(ExitCode.OK)  # the opening thread is blocked inside zenoh; do not wait for it
    with opened as session:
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
            behind_router = bool(list(session.info.routers_zid()))
            give_way_if_second(session, service, probe_config(settings) if behind_router else None)
        except (ServiceError, ValueError, OSError) as exc:
            service.close()
            raise CommandFailed(f"cannot serve: {exc}", ExitCode.USAGE) from None
        log.info(
            "serving %s under %s/ (Zenoh id %s)",
            ", ".join(service.trackers),
            settings.prefix,
            info.zid,
        )
        try:
            stop.wait()
        finally:
            service.close()
    log.info("stopped")
    return ExitCode.OK
