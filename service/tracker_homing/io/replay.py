"""``tracker-homing replay``: a recording's raw samples published again, with their timing.

Each tracker's recorded raw payloads are put on ``{prefix}/{id}/raw`` exactly as recorded, at
their recorded times (``log_time``) scaled by ``speed``, on a reliable publisher with
congestion control BLOCK (a replay loses nothing). The recorded homed poses are never
published: the service under test computes its own.

With ``with_commands`` the recorded commands are issued again, each right after the raw sample
it followed in the original session (``after_seq``; by its receive time where the raw samples
carry no ``seq``), the way it came (a get with the same parameters and payload, or a put; a
ROS 2 call as a get). The replay then holds the next sample back until the service shows it
has the command (its reply, its event on ``commands``, or its window on ``status``), so every
averaging window holds the same samples as in the original session: a homing re-run offline
comes out the same to the last bit.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import orjson
import zenoh

from ..contract.keys import TrackerKeys
from .recording import Recorded

JSON = zenoh.Encoding.APPLICATION_JSON
CONFIRM_TIMEOUT_S = 2.0
"""How long a replay waits for the service to show it has a re-issued command [s]."""
REPLY_GRACE_S = 10.0
"""A re-issued get waits this much longer than the original took for its reply [s]."""


@dataclass
class Step:
    """One thing to do at ``log_time`` (ns): put ``raw`` or issue ``command``."""

    tracker: str
    log_time: int
    raw: bytes | None = None
    command: dict[str, Any] | None = None


def _seq(payload: bytes) -> int | None:
    try:
        doc = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return None
    seq = doc.get("seq") if isinstance(doc, dict) else None
    return seq if type(seq) is int else None


def schedule(recorded: Iterable[Recorded], with_commands: bool) -> list[Step]:
    """The replay's steps in order: every raw sample; with ``with_commands`` each command
    placed right after the raw sample it followed (its ``after_seq``), else by its
    ``received`` time, and at the very start when it came before any sample."""
    raws: dict[str, list[Step]] = {}
    seqs: dict[str, list[int | None]] = {}
    commands: list[tuple[str, dict[str, Any]]] = []
    for item in recorded:
        if item.stream == "raw":
            raws.setdefault(item.tracker, []).append(Step(item.tracker, item.log_time, item.data))
            seqs.setdefault(item.tracker, []).append(_seq(item.data))
        elif with_commands:
            try:
                event = orjson.loads(item.data)
            except orjson.JSONDecodeError:
                continue
            if isinstance(event, dict) and isinstance(event.get("command"), str):
                commands.append((item.tracker, event))
    after: dict[tuple[str, int], list[Step]] = {}  # (tracker, raw index) -> commands after it
    before: list[Step] = []
    searched_from: dict[str, int] = {}
    commands.sort(key=lambda te: float(te[1].get("received", 0.0)))
    for tracker, event in commands:
        own = raws.get(tracker, [])
        index = _position(event, own, seqs.get(tracker, []), searched_from.get(tracker, 0))
        if index is None:
            before.append(Step(tracker, own[0].log_time if own else 0, command=event))
            continue
        searched_from[tracker] = index
        step = Step(tracker, own[index].log_time, command=event)
        after.setdefault((tracker, index), []).append(step)
    indexed = [
        (step.log_time, tracker, index, step)
        for tracker, steps in raws.items()
        for index, step in enumerate(steps)
    ]
    indexed.sort(key=lambda entry: (entry[0], entry[1], entry[2]))
    out = list(before)
    for _time, tracker, index, step in indexed:
        out.append(step)
        out.extend(after.get((tracker, index), []))
    return out


def _position(
    event: dict[str, Any], raws: Sequence[Step], seqs: Sequence[int | None], start: int
) -> int | None:
    """The index of the raw sample the command came after, or None: before every sample."""
    after_seq = event.get("after_seq")
    if after_seq is None or not raws:
        return None
    for index in range(start, len(seqs)):
        if seqs[index] == after_seq:
            return index
    received_ns = float(event.get("received", 0.0)) * 1e9
    earlier = [i for i, step in enumerate(raws) if step.log_time <= received_ns]
    return earlier[-1] if earlier else None


Mark = tuple[object, ...]


@dataclass
class _Confirmations:
    """Marks of the service taking a command: ``("event", tracker, command, after_seq)`` (its
    event on ``commands``: the same ``after_seq`` as recorded, so a late event of an earlier
    command does not count), ``("pending", tracker, command)`` (its window on ``status``) and
    ``("reply", n)`` (the reply to the n-th re-issued get)."""

    condition: threading.Condition = field(default_factory=threading.Condition)
    seen: dict[Mark, int] = field(default_factory=dict)

    def add(self, mark: Mark) -> None:
        with self.condition:
            self.seen[mark] = self.seen.get(mark, 0) + 1
            self.condition.notify_all()

    def counts(self, marks: Sequence[Mark]) -> list[int]:
        with self.condition:
            return [self.seen.get(mark, 0) for mark in marks]

    def wait_any(
        self, marks: Sequence[Mark], before: Sequence[int], timeout_s: float, stop: threading.Event
    ) -> bool:
        """True once any of ``marks`` was seen more often than ``before``."""
        deadline = time.monotonic() + timeout_s
        with self.condition:
            while all(self.seen.get(m, 0) <= b for m, b in zip(marks, before, strict=True)):
                remaining = deadline - time.monotonic()
                if remaining <= 0.0 or stop.is_set():
                    return False
                self.condition.wait(min(remaining, 0.05))
        return True


class Replayer:
    """Publishes a schedule into ``session`` under ``prefix``."""

    def __init__(self, session: zenoh.Session, prefix: str, trackers: Sequence[str]) -> None:
        self.session = session
        self.prefix = prefix
        self.publishers = {
            tracker: session.declare_publisher(
                TrackerKeys(prefix, tracker).raw,
                encoding=JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for tracker in trackers
        }
        self._confirmed = _Confirmations()
        self._pending: list[threading.Event] = []
        self._watchers: list[zenoh.Subscriber[None]] = []
        self.unconfirmed: list[str] = []
        self.published = 0

    def wait_for_subscribers(self, timeout_s: float, stop: threading.Event) -> list[str]:
        """The trackers whose raw key nobody subscribes to after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not stop.is_set():
            missing = [t for t, p in self.publishers.items() if not _matching(p)]
            if not missing or time.monotonic() >= deadline:
                return missing
            stop.wait(0.02)
        return []

    def watch_commands(self) -> None:
        """Subscribes to ``commands`` and ``status`` to see the service take each command."""
        for tracker in self.publishers:
            keys = TrackerKeys(self.prefix, tracker)
            self._watchers.append(
                self.session.declare_subscriber(keys.commands, self._on_event(tracker))
            )
            self._watchers.append(
                self.session.declare_subscriber(keys.status, self._on_status(tracker))
            )

    def _on_event(self, tracker: str) -> Any:
        def callback(sample: zenoh.Sample) -> None:
            doc = _json(sample.payload.to_bytes())
            if isinstance(doc, dict) and isinstance(doc.get("command"), str):
                self._confirmed.add(("event", tracker, doc["command"], doc.get("after_seq")))

        return callback

    def _on_status(self, tracker: str) -> Any:
        def callback(sample: zenoh.Sample) -> None:
            doc = _json(sample.payload.to_bytes())
            pending = doc.get("pending") if isinstance(doc, dict) else None
            if isinstance(pending, dict) and isinstance(pending.get("command"), str):
                self._confirmed.add(("pending", tracker, pending["command"]))

        return callback

    def run(self, steps: Sequence[Step], speed: float, stop: threading.Event) -> bool:
        """Publishes ``steps`` at their times / ``speed``; False when stopped first."""
        if not steps:
            return True
        origin_ns = steps[0].log_time
        started = time.monotonic()
        for step in steps:
            due = started + (step.log_time - origin_ns) / 1e9 / speed
            delay = due - time.monotonic()
            if delay > 0.0 and stop.wait(delay):
                return False
            if stop.is_set():
                return False
            if step.raw is not None:
                self.publishers[step.tracker].put(step.raw)
                self.published += 1
            elif step.command is not None:
                self._issue(step.tracker, step.command, stop)
        return True

    def _issue(self, tracker: str, event: dict[str, Any], stop: threading.Event) -> None:
        name = str(event["command"])
        key = TrackerKeys(self.prefix, tracker).cmd(name)
        payload = event.get("payload")
        body = None if payload is None else str(payload).encode()
        marks: list[Mark] = [
            ("event", tracker, name, event.get("after_seq")),
            ("pending", tracker, name),
            ("reply", len(self._pending)),
        ]
        before = self._confirmed.counts(marks)
        if event.get("via") == "put":
            self.session.put(key, body or b"", encoding=JSON)
        else:
            parameters = str(event.get("parameters") or "")
            selector = f"{key}?{parameters}" if parameters else key
            took = float(event.get("replied", 0.0)) - float(event.get("received", 0.0))
            finished = threading.Event()
            mark = marks[2]
            self._pending.append(finished)

            def on_reply(_reply: zenoh.Reply) -> None:
                self._confirmed.add(mark)

            kwargs: dict[str, Any] = {} if body is None else {"payload": body, "encoding": JSON}
            self.session.get(
                selector,
                zenoh.handlers.Callback(on_reply, finished.set),
                timeout=max(0.0, took) + REPLY_GRACE_S,
                **kwargs,
            )
        confirmed = self._confirmed.wait_any(marks, before, CONFIRM_TIMEOUT_S, stop)
        if not confirmed and not stop.is_set():
            self.unconfirmed.append(key)

    def finish(self, timeout_s: float, stop: threading.Event) -> None:
        """Waits (up to ``timeout_s``) for the replies of the re-issued gets still open."""
        deadline = time.monotonic() + timeout_s
        for finished in self._pending:
            while not finished.wait(0.05):
                if stop.is_set() or time.monotonic() >= deadline:
                    return

    def close(self) -> None:
        """Undeclares the publishers and watchers."""
        for watcher in self._watchers:
            watcher.undeclare()
        for publisher in self.publishers.values():
            publisher.undeclare()


def _matching(publisher: zenoh.Publisher) -> bool:
    """``Publisher.matching_status`` is a MatchingStatus at runtime (the stub says bool)."""
    status: Any = publisher.matching_status
    return bool(status.matching)


def _json(payload: bytes) -> Any:
    try:
        return orjson.loads(payload)
    except orjson.JSONDecodeError:
        return None
