"""Zenoh sessions and queries, one way for the service, the client, the console and the
simulator: opening a session without blocking the caller, and answering a query.

Configurations are built by :mod:`.zenoh_config`; this module opens them. ``zenoh.open``
blocks (in client mode until a router answers), so :func:`open_interruptibly` runs it on a
thread and waits for it, a deadline or a ``stop`` event, whichever comes first. Every
queryable callback goes through :func:`answering`, which always replies (a callback that
raised would leave the querier waiting for its timeout), and every command result goes out
through :func:`reply` (``reply`` or ``reply_err`` with the contract's document, then drop).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

import orjson
import zenoh

from ..contract.payloads import CommandResult
from ..core.homing import failure
from .zenoh_config import zenoh_error_text

JSON = zenoh.Encoding.APPLICATION_JSON
OPEN_GRACE_S = 0.5
"""How much longer than its connect timeout :func:`open_interruptibly` waits for zenoh [s]."""
_POLL_S = 0.05
_log = logging.getLogger("tracker_homing")


# ---------------------------------------------------------------------- opening
class NotOpened(Exception):
    """A session that did not open: zenoh ``failed`` (``detail`` says why), the deadline
    passed (``timeout``) or ``stop`` was set first (``stopped``)."""

    def __init__(self, kind: Literal["failed", "timeout", "stopped"], detail: str = "") -> None:
        super().__init__(detail or kind)
        self.kind = kind
        self.detail = detail


def open_interruptibly(
    config: zenoh.Config,
    *,
    timeout_s: float | None,
    stop: threading.Event | None = None,
    grace_s: float = OPEN_GRACE_S,
) -> zenoh.Session:
    """Open a Zenoh session without blocking the caller beyond ``timeout_s`` (None: as long
    as it takes) plus ``grace_s``, or ``stop``; :class:`NotOpened` otherwise.

    ``config`` should carry the same connect timeout, so that zenoh gives up first. A session
    that opens after the caller gave up is closed. A process that gave up on an open must end
    with ``os._exit`` (as ``tracker-homing`` does): the thread left inside ``zenoh.open``
    aborts a normal interpreter exit.
    """
    lock = threading.Lock()
    opened: list[zenoh.Session] = []
    failed: list[str] = []
    abandoned = False
    done = threading.Event()

    def opener() -> None:
        try:
            session = zenoh.open(config)
        except Exception as exc:  # any failure is reported to the waiting caller
            failed.append(zenoh_error_text(exc))
            done.set()
            return
        with lock:
            if abandoned:
                session.close()
                return
            opened.append(session)
        done.set()

    threading.Thread(target=opener, name="zenoh-open", daemon=True).start()
    deadline = None if timeout_s is None else time.monotonic() + timeout_s + grace_s
    while not done.wait(_POLL_S):
        timed_out = deadline is not None and time.monotonic() >= deadline
        if timed_out or (stop is not None and stop.is_set()):
            with lock:
                if opened:  # it opened at the last moment
                    return opened[0]
                abandoned = True  # the process must end with os._exit (see cli.main)
            raise NotOpened("timeout" if timed_out else "stopped")
    if failed:
        raise NotOpened("failed", failed[0])
    return opened[0]


# ---------------------------------------------------------------------- answering
def reply_json(query: zenoh.Query, doc: dict[str, Any]) -> None:
    """An ok reply of ``doc`` as JSON on the query's key."""
    query.reply(query.key_expr, orjson.dumps(doc), encoding=JSON)


def reply_document(tracker: str | None, result: CommandResult) -> dict[str, object]:
    """The reply of a command as a get receives it: ``result`` with ``tracker``."""
    return {"tracker": tracker, **result.model_dump(mode="json")}


def reply(query: zenoh.Query, tracker: str | None, result: CommandResult) -> None:
    """Replies ``result`` (ok: ``reply``, failure: ``reply_err``) with ``tracker``, then drops.

    A result that cannot be encoded is answered ``internal`` instead: the query always ends
    with a reply, never with silence until the client's timeout.
    """
    try:
        try:
            payload = orjson.dumps(reply_document(tracker, result))
        except (TypeError, ValueError) as exc:  # orjson.JSONEncodeError is a TypeError
            _log.exception("the %s reply could not be encoded", result.command)
            result = failure(result.command, "internal", f"the reply could not be encoded: {exc}")
            payload = orjson.dumps(reply_document(tracker, result))
        if result.ok:
            query.reply(query.key_expr, payload, encoding=JSON)
        else:
            query.reply_err(payload, encoding=JSON)
    finally:
        query.drop()


class ZenohReply:
    """A held Zenoh query as the core's :class:`~tracker_homing.core.tracker.Replier`."""

    __slots__ = ("query",)

    def __init__(self, query: zenoh.Query) -> None:
        self.query = query

    def send(self, tracker: str, result: CommandResult) -> None:
        reply(self.query, tracker, result)


def answering(
    handler: Callable[[zenoh.Query], None],
    *,
    tracker: str | None = None,
    command: str = "query",
    refusals: tuple[type[Exception], ...] = (),
) -> Callable[[zenoh.Query], None]:
    """A queryable callback that always answers (a raising callback would leave silence).

    An exception of ``refusals`` from ``handler`` is answered as ``bad_request`` with its text;
    any other is logged and answered as ``internal``; both as a ``CommandFailure`` of
    ``command``, with ``tracker``.
    """

    where = {} if tracker is None else {"tracker": tracker}  # the log shows "-" without one

    def callback(query: zenoh.Query) -> None:
        try:
            handler(query)
        except Exception as exc:
            if isinstance(exc, refusals):
                result = failure(command, "bad_request", str(exc))
            else:
                _log.exception("query %s failed", query.selector, extra=where)
                text = f"internal error: {type(exc).__name__}: {exc}"
                result = failure(command, "internal", text)
            try:
                reply(query, tracker, result)
            except Exception:
                _log.exception("the error reply to %s failed", query.selector, extra=where)

    return callback


__all__ = [
    "JSON",
    "OPEN_GRACE_S",
    "NotOpened",
    "ZenohReply",
    "answering",
    "open_interruptibly",
    "reply",
    "reply_document",
    "reply_json",
]
