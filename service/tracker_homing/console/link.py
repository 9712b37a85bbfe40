"""The console's Zenoh side: what the service says about each tracker, and its commands.

One client-mode session (connect timeout -1 and fast retry, so it waits for the router
and comes back after a restart), opened in the background
(:func:`~tracker_homing.io.sessions.open_interruptibly`, ended by :meth:`ServiceLink.close`)
so that the page is served meanwhile. The trackers are those of the ``{prefix}/*/alive``
liveliness tokens (present while a service serves the tracker): a token that goes away takes
its tracker out of the list (it is kept, as not served, among the last ``GONE_KEPT`` gone,
so that a page showing it says so); statuses are kept only for trackers a token announced.
Zenoh callbacks only store what arrived; queries (status, calibration, commands) run on
worker threads, never on the page's thread: a teach is held until its averaging ends.
Homed poses arrive into a ring of one (Zenoh keeps the newest, in Rust): the console runs
no Python per pose, only once per page update.

Every payload is read with the contract's models (:mod:`~tracker_homing.contract.reading`):
one that lacks a field the console needs is not shown as blanks but said, in the tracker's
``problem`` (and the log), until a readable one comes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import orjson
import zenoh

from ..contract.calibration import Calibration
from ..contract.keys import TrackerKeys, is_tracker_id, split_key
from ..contract.payloads import CommandError, CommandFailure, CommandReply, HomedPose, Status
from ..contract.reading import Unreadable, read, read_json
from ..io.client import (
    DEFAULT_AVG_TIMEOUT_S,
    ClientError,
    NoReply,
    PendingQuery,
    Reply,
    choose_reply,
    reply_timeout,
)
from ..io.sessions import NotOpened, open_interruptibly
from .poses import NOT_TAUGHT, PoseSample, Taught, pose_sample, taught_of
from .words import Result, describe_outcome, newest_outcome, newest_result, outcome_tone, signature

log = logging.getLogger("tracker_homing.console")

GONE_KEPT = 64  # trackers whose token went away, kept (oldest dropped first) for the pages
MAX_PAYLOAD_BYTES = 1 << 20
QUERY_TIMEOUT_S = 5.0
QUERY_GRACE_S = 0.5  # a query past its timeout is given up this much later
OUTCOMES_KEPT = 3
AVERAGING_COMMANDS = ("teach", "zero", "verify", "pivot")


@dataclass(frozen=True)
class Outcome:
    """A command's result as shown: ok or not, the sentence, when it arrived (monotonic), and
    its tone (ok, warning or error: :func:`~.words.outcome_tone`)."""

    ok: bool
    text: str
    at: float
    tone: str


@dataclass
class _Tracker:
    alive: bool = False
    status: Status | None = None
    taught: Taught = NOT_TAUGHT
    pose_payload: bytes | None = None
    pose_at: float | None = None  # when the page last found a new pose (monotonic)
    outcomes: list[tuple[bytes, Outcome]] = field(default_factory=list)
    running: str | None = None  # the console's own command in flight
    seen_outcome_at: tuple[Any, Any] = (None, None)
    problem: str | None = None  # why the last status, calibration or pose could not be read


@dataclass(frozen=True)
class TrackerSnapshot:
    """One tracker as the page draws it."""

    tracker: str
    alive: bool
    status: Status | None
    taught: Taught
    pose: PoseSample | None
    pose_at: float | None
    outcomes: tuple[Outcome, ...]
    running: str | None
    problem: str | None = None
    """Why a payload of this tracker could not be read (it does not match the contract)."""


class ServiceLink:
    """The Zenoh session of the console and everything it heard, thread-safe."""

    def __init__(self, config: zenoh.Config, prefix: str, where: str) -> None:
        self.prefix = prefix
        self.where = where
        self._config = config
        self._lock = threading.Lock()
        self._trackers: dict[str, _Tracker] = {}
        self._gone: OrderedDict[str, None] = OrderedDict()  # not served, oldest first
        self._session: zenoh.Session | None = None
        self._open_error: str | None = None
        self._closing = False
        self._closed = threading.Event()  # ends a wait for the session that has not opened
        self._subscribers: list[Any] = []
        self._homed: dict[str, zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]] = {}
        self._in_flight: set[tuple[str, str]] = set()
        self._queries = ThreadPoolExecutor(max_workers=4, thread_name_prefix="console-query")
        self._commands = ThreadPoolExecutor(max_workers=8, thread_name_prefix="console-command")
        self._opener = threading.Thread(target=self._open, name="console-zenoh", daemon=True)

    # --- session --------------------------------------------------------------------

    def start(self) -> None:
        """Opens the session in the background (it waits for a router or peer)."""
        self._opener.start()

    def _open(self) -> None:
        try:
            session = open_interruptibly(self._config, timeout_s=None, stop=self._closed)
        except NotOpened as exc:  # failed, or closed before it opened
            if exc.kind == "failed":
                self._open_error = exc.detail
                log.error("cannot open the Zenoh session: %s", exc.detail)
            return
        with self._lock:
            if self._closing:
                session.close()
                return
            self._session = session
        every = TrackerKeys.every(self.prefix)
        alive_key = every.alive
        self._subscribers = [
            session.liveliness().declare_subscriber(alive_key, self._on_alive, history=True),
            session.declare_subscriber(every.status, self._on_status),
        ]
        log.info("console: Zenoh session open (%s), watching %s", self.where, alive_key)

    def connection(self) -> tuple[str, str]:
        """``(state, sentence)``: state is connecting, connected, disconnected or failed."""
        if self._open_error is not None:
            return "failed", f"Cannot open the Zenoh session: {self._open_error}"
        session = self._session
        if session is None:
            return "connecting", f"Connecting to Zenoh at {self.where}…"
        try:
            linked = any(True for _ in session.info.routers_zid()) or any(
                True for _ in session.info.peers_zid()
            )
        except zenoh.ZError:
            linked = False
        if linked:
            return "connected", f"Zenoh: connected to {self.where}"
        return "disconnected", f"Zenoh: NO connection to {self.where}: retrying…"

    def close(self) -> None:
        """Undeclares everything and closes the session; held commands are dropped."""
        self._closed.set()
        with self._lock:
            self._closing = True
            session, self._session = self._session, None
        self._queries.shutdown(wait=False, cancel_futures=True)
        self._commands.shutdown(wait=False, cancel_futures=True)
        if session is not None:
            session.close()

    # --- what arrives -----------------------------------------------------------------

    def _tracker_of(self, key: str) -> str | None:
        split = split_key(self.prefix, key)
        return None if split is None or not is_tracker_id(split[0]) else split[0]

    def _on_alive(self, sample: zenoh.Sample) -> None:
        tracker = self._tracker_of(str(sample.key_expr))
        if tracker is not None:
            self.served(tracker, sample.kind != zenoh.SampleKind.DELETE)

    def served(self, tracker: str, alive: bool) -> None:
        """A tracker's ``alive`` token appeared (``alive``) or went away."""
        with self._lock:
            entry = self._trackers.get(tracker)
            if entry is None and not alive:
                return
            if entry is None:
                entry = self._trackers[tracker] = _Tracker()
            if alive and not entry.alive:  # a service (re)started: its status and results only
                entry.outcomes, entry.seen_outcome_at = [], (None, None)
                entry.status = None
            entry.alive = alive
            self._gone.pop(tracker, None)
            if not alive:
                self._gone[tracker] = None
                while len(self._gone) > GONE_KEPT:
                    oldest, _ = self._gone.popitem(last=False)
                    del self._trackers[oldest]
        log.info("console: %s %s", tracker, "served" if alive else "no longer served")
        if alive:
            self.refresh(tracker)

    def _on_status(self, sample: zenoh.Sample) -> None:
        tracker = self._tracker_of(str(sample.key_expr))
        payload = sample.payload.to_bytes()
        if tracker is None or len(payload) > MAX_PAYLOAD_BYTES:
            return
        self._store_status(tracker, payload)

    def _unreadable(self, tracker: str, problem: str) -> None:
        """A payload of ``tracker`` that does not match the contract: said, not shown blank."""
        with self._lock:
            entry = self._trackers.get(tracker)
            if entry is None or entry.problem == problem:
                return
            entry.problem = problem
        log.error("console: %s", problem)

    def _store_status(self, tracker: str, payload: bytes) -> None:
        try:
            status = read_json(Status, payload, f"the status of {tracker}")
        except Unreadable as exc:
            self._unreadable(tracker, str(exc))
            return
        if status.tracker != tracker:
            return
        with self._lock:
            entry = self._trackers.get(tracker)
            if entry is None or _older(status, entry.status):
                return
            previous, entry.status, entry.problem = entry.status, status, None
            outcome = newest_outcome(status)
            result = newest_result(status)
            error = status.last_error
            outcome_at = (
                None if result is None else result.at,
                None if error is None else error.at,
            )
            if outcome is not None and outcome_at != entry.seen_outcome_at:
                self._add_outcome(entry, outcome)
            entry.seen_outcome_at = outcome_at
        if previous is None or signature(previous) != signature(status):
            self._submit_query("calibration", tracker, self._fetch_calibration)

    @staticmethod
    def _add_outcome(entry: _Tracker, result: Result) -> None:
        """Adds a result to the tracker's list, once (its reply and its status record match)."""
        key = orjson.dumps(
            result.model_dump(mode="json", exclude={"at", "tracker"}),
            option=orjson.OPT_SORT_KEYS,
        )
        outcome = Outcome(
            not isinstance(result, CommandFailure),
            describe_outcome(result),
            time.monotonic(),
            outcome_tone(result),
        )
        _keep(entry, key, outcome)

    # --- what the page asks for -------------------------------------------------------

    def trackers(self) -> list[str]:
        """Every tracker served now (its ``alive`` token is there), sorted."""
        with self._lock:
            return sorted(t for t, entry in self._trackers.items() if entry.alive)

    def snapshot(self, tracker: str) -> TrackerSnapshot:
        """A copy of what is known about ``tracker``, its newest pose decoded (call it from one
        thread: it takes the pose out of the subscriber's ring)."""
        subscriber = self._homed.get(tracker)
        newest = None if subscriber is None else subscriber.try_recv()
        with self._lock:
            entry = self._trackers.get(tracker) or _Tracker()
            if newest is not None and tracker in self._trackers:
                entry.pose_payload = newest.payload.to_bytes()
                entry.pose_at = time.monotonic()
            payload = entry.pose_payload
            snapshot = TrackerSnapshot(
                tracker=tracker,
                alive=entry.alive,
                status=entry.status,
                taught=entry.taught,
                pose=None,
                pose_at=entry.pose_at,
                outcomes=tuple(o for _k, o in entry.outcomes),
                running=entry.running,
                problem=entry.problem,
            )
        if payload is None or len(payload) > MAX_PAYLOAD_BYTES:
            return snapshot
        try:
            pose = read_json(HomedPose, payload, f"the homed pose of {tracker}")
        except Unreadable as exc:
            self._unreadable(tracker, str(exc))
            return dataclasses.replace(snapshot, problem=str(exc))
        return dataclasses.replace(snapshot, pose=pose_sample(pose))

    def watch_poses(self, trackers: set[str]) -> None:
        """Subscribes to the homed poses of exactly these trackers."""
        session = self._session
        if session is None:
            return
        for tracker in set(self._homed) - trackers:
            self._homed.pop(tracker).undeclare()
        for tracker in trackers - set(self._homed):
            key = TrackerKeys(self.prefix, tracker).homed
            self._homed[tracker] = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))

    def refresh(self, tracker: str) -> None:
        """Re-reads the status and the calibration of ``tracker`` (in the background)."""
        self._submit_query("status", tracker, self._fetch_status)
        self._submit_query("calibration", tracker, self._fetch_calibration)

    def refresh_status(self, tracker: str) -> None:
        """Re-reads the status (e.g. the samples collected while averaging)."""
        self._submit_query("status", tracker, self._fetch_status)

    def _submit_query(self, kind: str, tracker: str, fetch: Callable[[str], None]) -> None:
        with self._lock:
            if (kind, tracker) in self._in_flight or self._closing:
                return
            self._in_flight.add((kind, tracker))

        def run() -> None:
            try:
                fetch(tracker)
            except Exception:
                log.exception("console: %s query for %s failed", kind, tracker)
            finally:
                with self._lock:
                    self._in_flight.discard((kind, tracker))

        self._queries.submit(run)

    def _get(self, selector: str, timeout_s: float) -> Reply[Any]:
        """The one reply to ``selector`` within ``timeout_s``, as :func:`choose_reply` chooses
        it (NoReply, also without a session; AmbiguousReply)."""
        session = self._session
        if session is None:
            raise NoReply(f"no reply to {selector}: no Zenoh session")
        pending = PendingQuery(session, selector, None, timeout_s)
        pending.wait(time.monotonic() + timeout_s + QUERY_GRACE_S)
        if not pending.replies:  # how long it waited says more than choose_reply's sentence
            raise NoReply(f"no reply within {timeout_s:g} s to {selector}")
        return choose_reply(pending.replies, selector)

    def _fetch_status(self, tracker: str) -> None:
        with contextlib.suppress(ClientError):  # no answer: the publications keep it current
            chosen = self._get(TrackerKeys(self.prefix, tracker).status, QUERY_TIMEOUT_S)
            if chosen.ok:
                self._store_status(tracker, orjson.dumps(chosen.doc))

    def _fetch_calibration(self, tracker: str) -> None:
        key = TrackerKeys(self.prefix, tracker).calibration
        try:
            chosen = self._get(key, QUERY_TIMEOUT_S)
        except ClientError:
            return
        if not chosen.ok:
            return
        try:
            calibration = read(Calibration, chosen.doc, f"the calibration of {tracker}")
        except Unreadable as exc:
            self._unreadable(tracker, str(exc))
            return
        taught = taught_of(calibration)
        with self._lock:
            entry = self._trackers.get(tracker)
            if entry is not None:
                entry.taught = taught

    # --- commands ---------------------------------------------------------------------

    def command(self, tracker: str, name: str, parameters: str = "") -> bool:
        """Runs ``cmd/<name>[?parameters]`` on a worker; its outcome joins the tracker's list.

        False (nothing sent) for a tracker that is not served now.
        """
        with self._lock:
            entry = self._trackers.get(tracker)
            if entry is None or not entry.alive or self._closing:
                return False
            status = entry.status
            entry.running = name
        window_s = DEFAULT_AVG_TIMEOUT_S if status is None else status.parameters.avg_timeout_s
        timeout_s = reply_timeout(window_s) if name in AVERAGING_COMMANDS else QUERY_TIMEOUT_S
        key = TrackerKeys(self.prefix, tracker).cmd(name)
        selector = f"{key}?{parameters}" if parameters else key
        log.info("console: %s on %s", selector, tracker)
        self._commands.submit(self._run_command, tracker, name, selector, timeout_s)
        return True

    def _run_command(self, tracker: str, name: str, selector: str, timeout_s: float) -> None:
        result: Result | None = None
        try:
            chosen = self._get(selector, timeout_s)
            what = f"the reply to {name} of {tracker}"
            if chosen.ok:
                reply: CommandReply = read(CommandReply, chosen.doc, what)
                result = reply
            else:
                result = read(CommandError, chosen.doc, f"the error {what}")
        except (ClientError, Unreadable) as exc:  # no reply, two replies, or not the contract's
            failed = _failed(name, str(exc))
        except Exception as exc:
            log.exception("console: %s failed", selector)
            failed = _failed(name, f"{type(exc).__name__}: {exc}")
        with self._lock:
            entry = self._trackers.get(tracker)
            if entry is None:
                return
            entry.running = None
            if result is not None:
                self._add_outcome(entry, result)
            else:
                _keep(entry, failed.text.encode(), failed)
        self.refresh(tracker)


def _keep(entry: _Tracker, key: bytes, outcome: Outcome) -> None:
    """``outcome`` first in the tracker's list, in place of an equal one (same ``key``)."""
    kept = [(k, o) for k, o in entry.outcomes if k != key]
    entry.outcomes = [(key, outcome), *kept][:OUTCOMES_KEPT]


def _failed(command: str, message: str) -> Outcome:
    """A command that got no usable reply (none, more than one, or one not the contract's)."""
    text = f"{command.capitalize()} failed (no usable reply): {message}"
    return Outcome(False, text, time.monotonic(), "error")


def _older(status: Status, than: Status | None) -> bool:
    """True for a status older than the one kept: a query's reply that arrives after a newer
    publication (fewer samples accepted by the same service process)."""
    return than is not None and status.samples.accepted < than.samples.accepted
