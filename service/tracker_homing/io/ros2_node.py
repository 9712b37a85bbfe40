"""The ROS 2 node ``/tracker_homing`` on the service's Zenoh session (rmw_zenoh_cpp's protocol).

Per tracker ID: ``/tracker_homing/ID/pose`` (PoseStamped) and one transform on ``/tf`` for every
output pose, the taught frame on ``/tf_static`` (transient local, depth 1) and Trigger services
``/tracker_homing/ID/{teach,zero,reset,load,cancel,fit,verify_p1,verify_p2,verify_p3}`` that run
the same code path as the Zenoh commands (none with ``ros2_read_only``); ``/diagnostics`` at
1 Hz. Each entity has its
liveliness token under ``@ros2_lv`` so that ROS 2 tools see it.

Poses are published on the thread that publishes the tracker's ``homed`` pose (outside its
lock); a calibration change only queues the new frame, which the node's thread publishes,
as it does the diagnostics. Replies to Trigger calls go out from the tracker's reply thread.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import zenoh
import zenoh.ext

from ..contract.calibration import AnyHoming
from ..contract.payloads import CommandResult, Status
from ..core.commands import Request
from ..core.homing import OutputPose, VerifyTarget
from ..core.samples import TOO_LARGE
from ..core.tracker import TrackerCore
from ..wire import ros2_messages as ros
from .settings import ServiceSettings, parse_ros2_inputs
from .tracker_server import CommandOrigin, TrackerServer

log = logging.getLogger("tracker_homing")

NODE = ros.NodeName("tracker_homing")
POSE_QOS = ros.Qos(depth=10)
STATIC_QOS = ros.Qos(depth=1, transient_local=True)  # as tf2's static broadcaster
SERVICE_QOS = ros.Qos(depth=10)  # rmw_qos_profile_services_default
HEARTBEAT_S = 0.5  # rmw_zenoh's sample miss detection heartbeat of transient-local publishers
DIAGNOSTICS_PERIOD_S = 1.0
_LOG_EVERY_S = 60.0
_REQUESTS: dict[str, Request] = {
    **{
        name: Request(name) for name in ("teach", "zero", "reset", "load", "cancel", "pivot", "fit")
    },
    **{f"verify_p{n}": Request("verify", verify=VerifyTarget(point=n)) for n in (1, 2, 3)},
}


class _Entities:
    """Declares the node's entities with consecutive ids (the node's own id is 0)."""

    def __init__(self, session: zenoh.Session, domain: int) -> None:
        self.session = session
        self.domain = domain
        self.zid = str(session.info.zid())
        self.ids = itertools.count(1)
        self.tokens: list[str] = []

    def token(self, key: str) -> zenoh.LivelinessToken:
        self.tokens.append(key)
        return self.session.liveliness().declare_token(key)

    def endpoint(self, endpoint: ros.Endpoint) -> tuple[str, str]:
        """(data key, liveliness token) of a new entity."""
        token = ros.endpoint_token(self.domain, self.zid, NODE, next(self.ids), endpoint)
        return ros.data_key(self.domain, endpoint), token


class _Publisher:
    """A ROS 2 publisher: Zenoh publisher (advanced for transient local), token, attachment."""

    def __init__(self, entities: _Entities, topic: str, type_name: str, qos: ros.Qos) -> None:
        key, token = entities.endpoint(ros.Endpoint("MP", topic, type_name, qos))
        drop = zenoh.CongestionControl.DROP  # rmw_zenoh's for keep last
        reliable = zenoh.Reliability.RELIABLE
        self._zenoh: zenoh.Publisher | zenoh.ext.AdvancedPublisher
        if qos.transient_local:  # history for late joiners, last sample recovery
            self._zenoh = zenoh.ext.declare_advanced_publisher(
                entities.session,
                key,
                congestion_control=drop,
                reliability=reliable,
                cache=zenoh.ext.CacheConfig(max_samples=qos.depth),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=None, sporadic_heartbeat=HEARTBEAT_S
                ),
                publisher_detection=True,
            )
        else:
            self._zenoh = entities.session.declare_publisher(
                key, congestion_control=drop, reliability=reliable
            )
        self._undeclare: Callable[[], None] = self._zenoh.undeclare
        self._token = entities.token(token)
        self.gid = ros.gid_of(token)
        self._seq = itertools.count(1)
        self._lock = threading.Lock()  # sequence numbers in the order of the puts

    def put(self, cdr: bytes, now_ns: int) -> None:
        with self._lock:
            attachment = ros.encode_attachment(next(self._seq), now_ns, self.gid)
            self._zenoh.put(cdr, attachment=attachment)

    def undeclare(self) -> None:
        self._token.undeclare()
        self._undeclare()


class _TriggerReply:
    """A Trigger call held until its command is done: a :class:`Replier`."""

    __slots__ = ("client", "key", "query")

    def __init__(self, query: zenoh.Query, key: str, client: ros.Attachment) -> None:
        self.query, self.key, self.client = query, key, client

    def send(self, tracker: str, result: CommandResult) -> None:
        try:
            attachment = ros.encode_attachment(
                self.client.sequence_number, time.time_ns(), self.client.source_gid
            )
            self.query.reply(self.key, ros.trigger_response_cdr(result), attachment=attachment)
        finally:
            self.query.drop()


class _Service:
    """A ``std_srvs/srv/Trigger`` server running one command of one tracker."""

    def __init__(
        self, entities: _Entities, name: str, server: TrackerServer, request: Request
    ) -> None:
        self.key, token = entities.endpoint(ros.Endpoint("SS", name, ros.TRIGGER, SERVICE_QOS))
        self.name, self._server, self._request = name, server, request
        self._queryable = entities.session.declare_queryable(
            self.key, self._on_query, complete=True
        )
        self._token = entities.token(token)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            client = self._client_of(query)
            if isinstance(client, ros.Attachment):
                reply = _TriggerReply(query, self.key, client)
                self._server.command(self._request, reply, CommandOrigin("ros2"))
                return
            error = client
        except Exception as exc:
            log.exception("ROS 2 call of %s failed", self.name)
            error = f"internal error: {exc}"
        try:
            query.reply_err(error)
        finally:
            query.drop()

    def _client_of(self, query: zenoh.Query) -> ros.Attachment | str:
        """The client's attachment of a Trigger call of this service, or why it is not one."""
        if str(query.key_expr) != self.key:
            return f"a call of {self.name} needs the key {self.key}, not a key expression"
        attachment = query.attachment
        client = None if attachment is None else ros.decode_attachment(attachment.to_bytes())
        if client is None:
            return "missing or invalid rmw_zenoh attachment (sequence number, time, GID)"
        payload = query.payload
        if (
            payload is None
            or len(payload) > ros.MAX_TRIGGER_REQUEST
            or not ros.is_trigger_request(payload.to_bytes())
        ):
            return "not a std_srvs/srv/Trigger request"
        return client

    def undeclare(self) -> None:
        self._token.undeclare()
        self._queryable.undeclare()


class _Input:
    """A subscription to a ``PoseStamped`` topic whose samples are one tracker's raw feed.

    It subscribes to the topic's key with any type hash (Jazzy's RIHS01 as Humble's
    ``TypeHashNotSupported``: the message has not changed) and declares rmw_zenoh's
    subscription token, so that ``ros2 topic info`` counts it. The header stamp becomes the
    sample's ``stamp``, the publisher's sequence number (attachment) its ``seq``.
    """

    def __init__(
        self, entities: _Entities, topic: str, server: TrackerServer, max_payload_bytes: int
    ) -> None:
        key, token = entities.endpoint(ros.Endpoint("MS", topic, ros.POSE_STAMPED, POSE_QOS))
        self.topic, self._server, self._max_bytes = topic, server, max_payload_bytes
        self._subscriber = entities.session.declare_subscriber(
            key.rsplit("/", 1)[0] + "/*", self._on_sample
        )
        self._token = entities.token(token)
        self._failures = 0
        self._failure_logged_at = -_LOG_EVERY_S

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            payload = sample.payload
            if len(payload) > self._max_bytes:
                self._server.ingest(TOO_LARGE)
                return
            attachment = sample.attachment
            header = None if attachment is None else ros.decode_attachment(attachment.to_bytes())
            seq = None if header is None or header.sequence_number < 0 else header.sequence_number
            self._server.ingest(ros.pose_stamped_sample(payload.to_bytes(), seq))
        except Exception:
            self._failures += 1
            now = time.monotonic()
            if now - self._failure_logged_at >= _LOG_EVERY_S:
                self._failure_logged_at = now
                log.exception("ROS 2 input %s failed (%d times so far)", self.topic, self._failures)

    def undeclare(self) -> None:
        self._token.undeclare()
        self._subscriber.undeclare()


@dataclass
class _Tracker:
    pose: _Publisher
    cdr: ros.PoseCdr
    frame: str
    base_frame: str
    accepted: int = 0
    counted_at: float = 0.0
    unsent: int = 0
    """Output poses not sent on ROS 2 (a stamp outside builtin_interfaces/Time, a failed put)."""
    unsent_reported: int = 0
    unsent_reason: str = ""


_STOP = object()


class Ros2Node:
    """The node, its publishers and, once :meth:`serve` is called, its services."""

    def __init__(self, session: zenoh.Session, settings: ServiceSettings) -> None:
        entities = self._entities = _Entities(session, settings.ros_domain())
        self._read_only = settings.ros2_read_only
        self._node = entities.token(ros.node_token(entities.domain, entities.zid, NODE))
        self._tf = _Publisher(entities, "/tf", ros.TF_MESSAGE, POSE_QOS)
        self._tf_static = _Publisher(entities, "/tf_static", ros.TF_MESSAGE, STATIC_QOS)
        self._diagnostics = _Publisher(entities, "/diagnostics", ros.DIAGNOSTIC_ARRAY, POSE_QOS)
        self._trackers: dict[str, _Tracker] = {}
        for tracker in settings.trackers:
            frame = settings.ros2_frame.replace("{id}", tracker)
            base = settings.ros2_base_frame.replace("{id}", tracker)
            pose = _Publisher(entities, f"/{NODE.name}/{tracker}/pose", ros.POSE_STAMPED, POSE_QOS)
            self._trackers[tracker] = _Tracker(pose, ros.PoseCdr(tracker, frame, base), frame, base)
        shared = {t.frame for t in self._trackers.values()}
        if len(self._trackers) > 1 and len(shared) == 1:
            log.warning(
                "ROS 2: every tracker's taught frame is %r on /tf_static (the last homed one "
                "wins); --ros2-frame 'cell_{id}' gives each tracker its own",
                shared.pop(),
            )
        self._services: list[_Service] = []
        self._inputs: list[_Input] = []
        self._input_topics = parse_ros2_inputs(settings.ros2_inputs)
        self._max_payload_bytes = settings.max_payload_bytes
        self._servers: Mapping[str, TrackerServer] = {}
        self._static: dict[str, ros.StaticTransform] = {}
        self._static_published = False
        self._changes: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="ros2", daemon=True)
        self._failures = 0
        self._failure_logged_at = -_LOG_EVERY_S

    @property
    def tokens(self) -> list[str]:
        """Every liveliness token the node declared."""
        return list(self._entities.tokens)

    def serve(self, servers: Mapping[str, TrackerServer]) -> None:
        """Declares the Trigger services of ``servers`` and starts /tf_static and diagnostics."""
        self._servers = servers
        for tracker, server in servers.items():
            for name, request in _REQUESTS.items() if not self._read_only else ():
                service = f"/{NODE.name}/{tracker}/{name}"
                self._services.append(_Service(self._entities, service, server, request))
        for topic, tracker in self._input_topics.items():
            self._inputs.append(
                _Input(self._entities, topic, servers[tracker], self._max_payload_bytes)
            )
            log.info("ROS 2: %s (geometry_msgs/msg/PoseStamped) feeds %s", topic, tracker)
        self._thread.start()
        log.info(
            "ROS 2 node /%s in domain %d: %d publishers, %s",
            NODE.name,
            self._entities.domain,
            3 + len(self._trackers),
            "no Trigger services (read-only)"
            if self._read_only
            else f"{len(self._services)} Trigger services",
        )

    def close(self) -> None:
        """Undeclares services, then publishers, then the node."""
        for service in self._services:
            service.undeclare()
        for feed in self._inputs:
            feed.undeclare()
        if self._thread.is_alive():
            self._changes.put(_STOP)
            self._thread.join(timeout=2.0)
        for tracker in self._trackers.values():
            tracker.pose.undeclare()
        for publisher in (self._tf, self._tf_static, self._diagnostics):
            publisher.undeclare()
        self._node.undeclare()

    # --- the hooks of TrackerServer ---------------------------------------------------

    def on_pose(self, tracker: str, pose: OutputPose, homed: bool) -> None:
        """Publishes ``pose`` and its transform; never raises (the caller is the sample path).

        A homed pose whose frame is not valid (a reference tracker says F_b moved or is lost)
        is not published: a ROS message has no flag to say so; /diagnostics says why.
        """
        if homed and not pose.frame_valid:
            return
        out = self._trackers[tracker]
        try:
            pose_cdr, tf_cdr = out.cdr.encode(pose, homed)
            now_ns = time.time_ns()
            out.pose.put(pose_cdr, now_ns)
            self._tf.put(tf_cdr, now_ns)
        except Exception as exc:
            out.unsent += 1
            out.unsent_reason = str(exc) or type(exc).__name__
            self._failures += 1
            now = time.monotonic()
            if now - self._failure_logged_at >= _LOG_EVERY_S:
                self._failure_logged_at = now
                log.exception("ROS 2: a pose was not published (%d so far)", self._failures)

    def on_calibration_changed(self, core: TrackerCore) -> None:
        """Queues the taught frame in force (called under the tracker's lock: never blocks)."""
        self._changes.put((core.tracker, core.homing.state.homing, time.time()))

    # --- the node's thread ------------------------------------------------------------

    def _run(self) -> None:
        due = time.monotonic()
        while True:
            try:
                change = self._changes.get(timeout=max(0.0, due - time.monotonic()))
            except queue.Empty:
                change = None
            try:
                if change is _STOP:
                    return
                if change is not None:
                    assert isinstance(change, tuple)
                    self._publish_static(*change)
                    continue
                due = max(due + DIAGNOSTICS_PERIOD_S, time.monotonic())
                self._publish_diagnostics()
            except Exception:
                log.exception("ROS 2: /tf_static or /diagnostics not published")

    def _publish_static(self, tracker: str, homing: AnyHoming | None, wall: float) -> None:
        """Republishes /tf_static with ``tracker``'s taught frame (or without it)."""
        out = self._trackers[tracker]
        self._static.pop(tracker, None)
        if homing is not None:  # last in the dict: it wins over an equal child frame id
            self._static[tracker] = ros.taught_frame(homing, out.base_frame, out.frame, wall)
        if not self._static and not self._static_published:
            return  # nothing while not homed
        transforms = {t.child_frame_id: t for t in self._static.values()}
        self._tf_static.put(ros.tf_static_cdr(list(transforms.values())), time.time_ns())
        self._static_published = True

    def _publish_diagnostics(self) -> None:
        statuses = []
        now = time.monotonic()
        for tracker, server in self._servers.items():
            status = Status.model_validate_json(server.status())
            out = self._trackers[tracker]
            accepted, elapsed = status.samples.accepted, now - out.counted_at
            rate = (accepted - out.accepted) / elapsed if out.counted_at and elapsed > 0 else 0.0
            out.accepted, out.counted_at = accepted, now
            total = out.unsent
            unsent = ros.UnsentPoses(total - out.unsent_reported, total, out.unsent_reason)
            out.unsent_reported = total
            statuses.append(ros.diagnostic_status(status, rate, unsent))
        self._diagnostics.put(ros.diagnostics_cdr(statuses, time.time()), time.time_ns())
