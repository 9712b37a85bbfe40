"""One tracker served over Zenoh: the thin adapter around a :class:`TrackerCore`.

Every entry point (raw sample, command, timer tick) takes the tracker's lock, so the core
sees one event at a time whichever thread delivers it; nothing that can block on a peer
runs under that lock. Homed poses are published in order after the lock is released (an
outbox drained by whichever thread holds the publishing turn); status changes go out on a
DROP publisher; replies to held queries (``teach``/``zero``/``verify`` answer when their
window ends) are sent by the tracker's reply thread, so a querier that stopped reading
delays only its own tracker's replies, never a sample. A calibration save runs under the
lock (the core holds a proposal meanwhile); whatever it raises, the proposal is resolved.
"""

from __future__ import annotations

import ctypes
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import orjson
import zenoh

from ..contract.calibration import Calibration
from ..contract.keys import TrackerKeys
from ..contract.payloads import (
    STATUS_OPTIONAL_FIELDS,
    CommandFailure,
    CommandResult,
    MavlinkOutStats,
    Status,
)
from ..core.commands import PutKind, Request
from ..core.history import history_result
from ..core.homing import OutputPose, failure
from ..core.samples import TOO_LARGE, Sample
from ..core.tracker import Effects, LoadFailure, Replier, TrackerCore
from ..wire.export import ExportRequest, export_homing
from ..wire.pose_json import encode_pose
from ..wire.raw_json import parse_raw
from .calibration_store import (
    CalibrationError,
    append_history,
    file_to_write,
    history_revision,
    load_calibration,
    read_history,
    save_calibration,
)
from .mavlink_udp import MavlinkSender
from .reference_feed import ReferenceFeed
from .sample_kernel import KERNEL, HomedSample, native_homing, output_pose
from .sessions import JSON, reply_document

_log = logging.getLogger("tracker_homing")


class PoseListener(Protocol):
    """Gets every output pose after it was published (e.g. the ROS 2 layer)."""

    def on_pose(self, tracker: str, pose: OutputPose, homed: bool) -> None:
        """One output pose of ``tracker``; called outside the tracker's lock, in order."""


@dataclass(frozen=True)
class CommandOrigin:
    """How a command came, for its event on ``{prefix}/{id}/commands``."""

    via: Literal["query", "put", "ros2"]
    parameters: str = ""
    payload: bytes | None = None


class LoggedCommand:
    """The holder of every command: sends the reply (if anyone waits), then publishes the
    command's event with what came, when, after which raw sample, and the reply."""

    __slots__ = ("after_seq", "inner", "origin", "publish", "received")

    def __init__(
        self,
        inner: Replier | None,
        origin: CommandOrigin,
        received: float,
        after_seq: int | None,
        publish: Callable[[bytes], None],
    ) -> None:
        self.inner, self.origin, self.received = inner, origin, received
        self.after_seq, self.publish = after_seq, publish

    def send(self, tracker: str, result: CommandResult) -> None:
        replied = time.time()
        try:
            if self.inner is not None:
                self.inner.send(tracker, result)
        finally:
            payload = self.origin.payload
            self.publish(
                orjson.dumps(
                    {
                        "tracker": tracker,
                        "command": result.command,
                        "via": self.origin.via,
                        "parameters": self.origin.parameters,
                        "payload": None
                        if payload is None
                        else payload.decode("utf-8", errors="replace"),
                        "received": self.received,
                        "replied": replied,
                        "after_seq": self.after_seq,
                        "ok": result.ok,
                        "reply": reply_document(tracker, result),
                    }
                )
            )


_RX_THREAD = threading.local()


def keep_thread_state() -> None:
    """Keeps this (Zenoh) thread's Python thread state alive between callbacks.

    A callback on Zenoh's receiving thread (``indirect=False``) enters Python through
    ``PyGILState_Ensure``/``Release``; when the thread has no thread state of its own, each call
    creates one and destroys it again, and with it the frame stack it maps and unmaps: a few
    mmap/munmap calls per sample, whose TLB shootdowns cost ~25 µs per sample on a 2-core VM.
    One ``PyGILState_Ensure`` never released makes the thread's state permanent.
    """
    ctypes.pythonapi.PyGILState_Ensure()
    _RX_THREAD.pinned = True


def _source_of(sample: zenoh.Sample) -> str | None:
    """The sender of a Zenoh sample as far as it says: its publisher's id when it carries
    source info, else the id of the clock that stamped it (its session's, or a router's
    that stamped it on the way), else None (Zenoh's default: nothing)."""
    info = sample.source_info
    if info is not None:
        return str(info.source_id)
    timestamp = sample.timestamp
    return None if timestamp is None else str(timestamp.get_id())


_CLOSE_WAIT_S = 2.0  # close waits this long at most for a homed put in progress
_LOG_EVERY_S = 60.0  # a failure on the sample path is logged once per this period


class TrackerServer:
    """Serves one tracker: raw in, homed and status out, commands, calibration file."""

    def __init__(
        self,
        core: TrackerCore,
        path: Path,
        *,
        max_payload_bytes: int,
        homed_congestion: zenoh.CongestionControl,
        mavlink_out: MavlinkSender | None = None,
        pose_listener: PoseListener | None = None,
        on_calibration_changed: Callable[[TrackerCore], None] | None = None,
        reference_feed: ReferenceFeed | None = None,
    ) -> None:
        self.core = core
        self.tracker = core.tracker
        self.keys = TrackerKeys(core.prefix, core.tracker)
        self.path = path
        self.max_payload_bytes = max_payload_bytes
        self.log = logging.LoggerAdapter(_log, {"tracker": self.tracker})
        self._homed_congestion = homed_congestion
        self._mavlink_out = mavlink_out
        self._pose_listener = pose_listener
        self._reference_feed = reference_feed
        self._on_calibration_changed = on_calibration_changed
        self._lock = threading.Lock()
        self._status_turn = threading.Lock()
        self._turn_ended = threading.Condition(self._lock)
        """Notified when a publishing turn ends (close waits for it before undeclaring)."""
        """Held from building a status under ``_lock`` until it is put: statuses leave in the
        order they were built."""
        self._native = native_homing(self.tracker) if KERNEL == "native" else None
        self._outbox: list[tuple[bytes, OutputPose | None]] = []
        self._publishing = False
        self._replies: queue.SimpleQueue[tuple[Replier, CommandResult] | None] = queue.SimpleQueue()
        self._reply_thread: threading.Thread | None = None
        self._failures = 0
        self._failure_logged_at = -_LOG_EVERY_S
        self._last_seq: int | None = None
        self._homed: zenoh.Publisher | None = None
        self._status: zenoh.Publisher | None = None
        self._commands: zenoh.Publisher | None = None
        self._raw: zenoh.Subscriber[None] | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._closed = False

    # --- life ---------------------------------------------------------------------------

    def start(self, session: zenoh.Session) -> None:
        """Loads the calibration file, then declares the tracker's Zenoh entities."""
        self._reply_thread = threading.Thread(
            target=self._reply_loop, name=f"reply-{self.tracker}", daemon=True
        )
        self._reply_thread.start()
        self._load_at_start()
        self._homed = session.declare_publisher(
            self.keys.homed, encoding=JSON, congestion_control=self._homed_congestion
        )
        self._status = session.declare_publisher(
            self.keys.status, encoding=JSON, congestion_control=zenoh.CongestionControl.DROP
        )
        self._commands = session.declare_publisher(
            self.keys.commands, encoding=JSON, congestion_control=zenoh.CongestionControl.DROP
        )
        self._raw = session.declare_subscriber(
            self.keys.raw, zenoh.handlers.Callback(self._on_raw, indirect=False)
        )
        self._token = session.liveliness().declare_token(self.keys.alive)
        self._publish_status_if_changed()

    def close(self) -> None:
        """Answers a held query with ``shutting_down`` and undeclares everything."""
        with self._lock:
            self._closed = True
            effects = self.core.close(time.time())
            self._apply(effects)
        self._replies.put(None)
        if self._reply_thread is not None:
            self._reply_thread.join(timeout=2.0)
        if self._raw is not None:
            self._raw.undeclare()
        if self._token is not None:
            self._token.undeclare()
        with self._lock:  # closed: no new publishing turn starts; the one in progress ends
            self._turn_ended.wait_for(lambda: not self._publishing, timeout=_CLOSE_WAIT_S)
            homed, self._homed = self._homed, None
        if homed is not None:
            homed.undeclare()
        with self._status_turn:  # a status put in progress ends first; none starts after
            status, self._status = self._status, None
        if status is not None:
            status.undeclare()
        if self._commands is not None:
            self._commands.undeclare()

    # --- samples ------------------------------------------------------------------------

    def _on_raw(self, sample: zenoh.Sample) -> None:
        if not getattr(_RX_THREAD, "pinned", False):
            keep_thread_state()
        try:
            payload = sample.payload
            if len(payload) > self.max_payload_bytes:  # refused before it is copied
                self.ingest(TOO_LARGE)
            elif self._native is not None:
                self._ingest_native(payload.to_bytes(), _source_of(sample))
            else:
                parsed = parse_raw(payload.to_bytes(), self.max_payload_bytes)
                self.ingest(parsed, _source_of(sample))
        except Exception:
            self._sample_path_failed()

    def ingest(self, parsed: Sample | str, source: str | None = None) -> None:
        """Feeds one parsed raw sample (or counts its reject reason); ``source`` names its
        sender where the input knows it (two feeds of one tracker, contract §5)."""
        now, wall = time.monotonic(), time.time()
        with self._lock:
            if self._closed:
                return
            if isinstance(parsed, str):
                self.core.reject(parsed)
                return
            pose, payload, effects = self._feed_core(parsed, now, wall, source)
            turn = self._queue(payload, pose, pose, effects)
        self._published(turn, payload, pose, effects)

    def _ingest_native(self, raw: bytes, source: str | None) -> None:
        """The native kernel's sample path: while no window averages, one native call gives
        the homed JSON, and the core does only its bookkeeping; else the natively parsed
        sample goes to the Python core."""
        assert self._native is not None
        now, wall = time.monotonic(), time.time()
        core = self.core
        pose: OutputPose | None
        with self._lock:
            if self._closed:
                return
            output = core.homing.output_state()
            if output is None:
                fields = self._native.parse(raw, self.max_payload_bytes)
                if isinstance(fields, str):
                    core.reject(fields)
                    return
                parsed = Sample(*fields)
                pose, payload, effects = self._feed_core(parsed, now, wall, source)
                turn = self._queue(payload, pose, pose, effects)
            else:
                homed = self._native.home(
                    raw, self.max_payload_bytes, output, core.homing.accepted + 1, wall
                )
                if isinstance(homed, str):
                    core.reject(homed)
                    return
                if self._reference_feed is not None:
                    self._reference_feed.add(
                        Sample(
                            homed.raw_position,
                            homed.raw_orientation,
                            homed.raw_stamp,
                            homed.raw_seq,
                        )
                    )
                effects = core.homed_elsewhere(homed.raw_seq, homed.raw_stamp, now, wall, source)
                payload = homed.json
                pose = None if self._pose_listener is None else output_pose(homed, output)
                turn = self._queue(payload, homed, pose, effects)
        self._published(turn, payload, pose, effects)

    def _feed_core(
        self, parsed: Sample, now: float, wall: float, source: str | None
    ) -> tuple[OutputPose, bytes, Effects | None]:
        """The Python core takes one accepted sample (under the lock)."""
        if self._reference_feed is not None:  # this tracker is the cell's reference
            self._reference_feed.add(parsed)
        pose, effects = self.core.sample(parsed, now, wall, source)
        return pose, encode_pose(self.core.tracker, pose), effects

    def _queue(
        self,
        payload: bytes,
        out: OutputPose | HomedSample,
        pose: OutputPose | None,
        effects: Effects | None,
    ) -> bool:
        """Under the lock, after the core took a sample: takes the publishing turn or queues
        the pose, offers it to MAVLink, applies the effects. True: this thread publishes."""
        self._last_seq = out.seq
        turn = not self._publishing
        if turn:  # nothing queued: this thread publishes, then drains what others queue
            self._publishing = True
        else:
            self._outbox.append((payload, pose))
        if self._mavlink_out is not None and out.home_done:  # UDP: never blocks long
            self._mavlink_out.offer(out.position, out.orientation, out.stamp)
        if effects is not None:  # after the pose: a new frame starts with the next one
            self._apply(effects)
        return turn

    def _published(
        self, turn: bool, payload: bytes, pose: OutputPose | None, effects: Effects | None
    ) -> None:
        """Outside the lock: publishes when this thread has the turn, then the status."""
        if turn:
            try:
                self._publish(payload, pose)
            finally:  # the turn is given back whatever the put or the listener raised
                self._drain_outbox()
        if effects is not None:
            self._publish_status_if_changed()

    def reject(self, reason: str) -> None:
        """Counts a sample dropped before parsing (e.g. a bad MAVLink datagram)."""
        with self._lock:
            self.core.reject(reason)

    def _publish(self, payload: bytes, pose: OutputPose | None) -> None:
        """Puts one pose on ``homed`` and hands it to the listener (by the publishing thread;
        ``pose`` is None only when there is no listener)."""
        if self._homed is not None:
            self._homed.put(payload)
        if self._pose_listener is not None and pose is not None:
            self._pose_listener.on_pose(self.tracker, pose, pose.home_done)

    def _drain_outbox(self) -> None:
        """Publishes the poses other threads queued meanwhile, in order, until none is left."""
        while True:
            with self._lock:
                batch, self._outbox = self._outbox, []
                if not batch:
                    self._publishing = False
                    self._turn_ended.notify_all()
                    return
            for payload, pose in batch:
                try:
                    self._publish(payload, pose)
                except Exception:  # counted and logged; the next poses still go out
                    self._sample_path_failed()

    def _sample_path_failed(self) -> None:
        """Logs a failure of the sample path once per minute, with a count, never per sample."""
        self._failures += 1
        now = time.monotonic()
        if now - self._failure_logged_at >= _LOG_EVERY_S:
            self._failure_logged_at = now
            self.log.exception("raw sample handling failed (%d times so far)", self._failures)

    # --- commands and timers ------------------------------------------------------------

    def command(
        self,
        request: Request | CommandFailure,
        replier: Replier | None,
        origin: CommandOrigin | None = None,
    ) -> None:
        """Runs a command; its result goes to ``replier`` (if any) when it is done, and its
        event (``origin``: how it came; default a query, or a put without ``replier``) to
        ``{prefix}/{id}/commands``."""
        now, wall = time.monotonic(), time.time()
        if origin is None:
            origin = CommandOrigin("put" if replier is None else "query")
        with self._lock:
            holder = LoggedCommand(replier, origin, wall, self._last_seq, self._publish_event)
            if isinstance(request, Request) and request.revision is not None:
                revision = request.revision
                effects = self.core.restore(revision, self._read_revision(revision), holder, wall)
            elif isinstance(request, Request) and request.name == "load":
                effects = self.core.load(self._read_file(), holder, wall)
            else:
                source: Literal["query", "put"] = "put" if replier is None else "query"
                effects = self.core.command(request, holder, now, wall, source=source)
            self._apply(effects)
        self._publish_status_if_changed()

    def count_put(self, kind: PutKind) -> None:
        """Counts a put on a command key (executed, falling edge or invalid)."""
        with self._lock:
            self.core.count_put(kind)

    def tick(self, now: float) -> None:
        """Timer: fails an averaging past its deadline and marks the tracker lost."""
        with self._lock:
            if self._closed:
                return
            effects = self.core.tick(now, time.time())
            if effects is not None:
                self._apply(effects)
        self._publish_status_if_changed()

    # --- documents ----------------------------------------------------------------------

    def status(self, mavlink_unrouted: dict[str, int] | None = None) -> bytes:
        """The status JSON (contract §5), with the MAVLink figures where there are any."""
        with self._lock:
            doc = self.core.status(time.monotonic())
        return self._status_json(doc, mavlink_unrouted)

    def export(self, request: ExportRequest) -> CommandResult:
        """The taught frame in force as ``request`` asks (read-only)."""
        with self._lock:
            homing = self.core.calibration().homing
        return export_homing(homing, request)

    def history(self) -> CommandResult:
        """The saved calibrations, oldest first (read-only; the history file is replaced
        whole, so it is read without the tracker's lock)."""
        try:
            entries = read_history(self.path, self.tracker, self.core.prefix)
        except CalibrationError as exc:
            return failure("history", "invalid_file", exc.message)
        return history_result(entries)

    def calibration(self) -> bytes:
        """The calibration in force, in the file's schema (``saved_at`` null if never saved)."""
        with self._lock:
            calibration = self.core.calibration()
        return calibration.model_dump_json().encode()

    def _publish_event(self, payload: bytes) -> None:
        """Puts one command event (from the reply thread)."""
        if self._commands is not None:
            self._commands.put(payload)

    def _publish_status_if_changed(self) -> None:
        """Publishes the status when it changed. The status turn is taken before the tracker's
        lock is released, so a status built later never leaves before this one (a DROP put
        waits at most Zenoh's wait_before_drop)."""
        with self._lock:
            if not self.core.status_changed():
                return
            doc = self.core.status(time.monotonic())
            self._status_turn.acquire()
        try:
            if self._status is not None:
                self._status.put(self._status_json(doc, None))
        finally:
            self._status_turn.release()

    def _status_json(self, doc: Status, mavlink_unrouted: dict[str, int] | None) -> bytes:
        out = None if self._mavlink_out is None else MavlinkOutStats(**self._mavlink_out.stats())
        doc = doc.model_copy(update={"mavlink_unrouted": mavlink_unrouted, "mavlink_out": out})
        absent = {name for name in STATUS_OPTIONAL_FIELDS if getattr(doc, name) is None}
        return doc.model_dump_json(exclude=absent).encode()

    # --- effects ------------------------------------------------------------------------

    def _apply(self, effects: Effects) -> None:
        """Carries out what the core asked for (under the lock): save, log, queue replies."""
        if effects.save is not None:
            effects = self._save(effects.save, effects)
        for level, message in effects.logs:
            getattr(self.log, level)("%s", message)
        if effects.calibration_changed:
            if self._mavlink_out is not None:
                self._mavlink_out.bump_reset_counter()
            if self._on_calibration_changed is not None:
                self._on_calibration_changed(self.core)
        for holder, result in effects.replies:
            if holder is not None:  # the core hands back what command() was given
                self._replies.put((holder, result))

    def _save(self, calibration: Calibration, effects: Effects) -> Effects:
        """Writes the proposal's file and resolves the proposal whatever happens."""
        error: str | None = None
        kind = self.core.save_kind
        try:
            report = save_calibration(self.path, calibration)
        except CalibrationError as exc:
            error = exc.message
        except Exception as exc:  # a bug or an unexpected OS state: never leave it pending
            self.log.exception("calibration save failed unexpectedly")
            error = f"cannot save calibration file {self.path}: {type(exc).__name__}: {exc}"
        else:
            if report.moved_aside is not None:
                effects.logs.append(
                    (
                        "warning",
                        f"the invalid calibration file was kept as {report.moved_aside} "
                        f"({report.moved_aside_reason})",
                    )
                )
            if report.housekeeping_error is not None:
                effects.logs.append(
                    ("warning", f"stale temporary files not cleaned: {report.housekeeping_error}")
                )
            self._record_history(calibration, kind, effects)
        resolved = self.core.saved(error, time.time())
        effects.save = None
        effects.replies.extend(resolved.replies)
        effects.logs.extend(resolved.logs)
        effects.calibration_changed |= resolved.calibration_changed
        return effects

    def _record_history(self, calibration: Calibration, kind: str, effects: Effects) -> None:
        """Appends a saved calibration to the history; a failure is logged, the save stands."""
        saved_at = time.time() if calibration.saved_at is None else calibration.saved_at.timestamp()
        try:
            entry = append_history(self.path, calibration, kind, saved_at)
        except CalibrationError as exc:
            effects.logs.append(("warning", f"the calibration history was not written: {exc}"))
        else:
            effects.logs.append(("info", f"calibration history: revision {entry.revision}"))

    def _read_revision(self, revision: int) -> Calibration | LoadFailure:
        try:
            calibration = history_revision(self.path, self.tracker, revision, self.core.prefix)
        except CalibrationError as exc:
            return LoadFailure("invalid_file", exc.message)
        if calibration is None:
            return LoadFailure(
                "no_revision",
                f"the calibration history holds no revision {revision} (see tracker-homing "
                "history; the last 100 saves are kept)",
            )
        return calibration

    def _read_file(self) -> Calibration | LoadFailure:
        try:
            return load_calibration(self.path, self.tracker, self.core.prefix)
        except CalibrationError as exc:
            return LoadFailure("no_file" if exc.code == "no_file" else "invalid_file", exc.message)

    def _load_at_start(self) -> None:
        if self.path.is_symlink():
            self.log.info(
                "calibration file %s is a symbolic link to %s: saves replace that file",
                self.path,
                file_to_write(self.path),
            )
        if not self.path.exists():
            self.log.info("no calibration file %s yet: serving the raw pose", self.path)
            return
        with self._lock:
            self._apply(self.core.load_at_start(self._read_file(), time.time()))

    def _reply_loop(self) -> None:
        while (item := self._replies.get()) is not None:
            replier, result = item
            try:
                replier.send(self.tracker, result)
            except Exception:
                self.log.exception("reply of %s failed", result.command)
