"""The Python client of the service and of the simulator, over Zenoh.

The command line, the demo and the tests use it; so can any Python program::

    from tracker_homing.io.client import TrackerClient, client_config, open_session

    with open_session(client_config(["tcp/127.0.0.1:7447"], 5.0), timeout_s=5.0) as session:
        client = TrackerClient(session, "vive1")
        reply = client.teach()          # held until the window is averaged
        print(reply.ok, reply.message, reply.value.point if reply.ok else reply.failure.error)

Rules: every call has a timeout and may be given a ``stop`` event (Ctrl-C) that ends its wait
at once. A reply is a :class:`Reply` (ok or error): its JSON as it came (``doc``) and, read
with the contract's models (:mod:`~tracker_homing.contract.reading`: unknown fields ignored,
a missing one raises :class:`UnreadableReply`), ``value`` (an ok reply: the model of what was
asked) or ``failure`` (a :class:`~tracker_homing.contract.payloads.CommandError`). No reply
raises :class:`NoReply`, more
than one reply from services that own the tracker raises :class:`AmbiguousReply` (two services
answered; ``unknown_tracker`` errors from services that do not own it are not counted).
``teach``, ``zero`` and ``verify`` ask the service for a window that ends
:data:`REPLY_MARGIN_S` before the client gives up, so the service answers ``timeout`` first;
if the client gives up anyway (no reply, or ``stop``), it sends ``cmd/cancel`` so that no
window goes on unattended.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Generic, TypeVar

import orjson
import zenoh
from annotated_types import Ge, Le

from ..contract.calibration import Calibration
from ..contract.exit_codes import CommandFailed, ExitCode
from ..contract.keys import (
    DEFAULT_PREFIX,
    DEFAULT_TRACKER,
    TrackerKeys,
    check_prefix,
    check_tracker_id,
)
from ..contract.params import HomingParams
from ..contract.payloads import (
    CancelReply,
    CommandError,
    CommandReply,
    ExportReply,
    FitReply,
    HistoryReply,
    LoadReply,
    LoadRevisionReply,
    PivotReply,
    Status,
    TeachAtReply,
    TeachHomedReply,
    TeachPointReply,
    TeachReply,
    ToolReply,
    VerifyReply,
    ZeroReply,
)
from ..contract.reading import Unreadable, read
from .sessions import OPEN_GRACE_S, NotOpened, open_interruptibly
from .zenoh_config import DEFAULT_ENDPOINT, build_config

log = logging.getLogger("tracker_homing.cli")
JSON = zenoh.Encoding.APPLICATION_JSON
REPLY_MARGIN_S = 2.0
"""The service's averaging window ends this long before the client's timeout [s]."""
DEFAULT_TIMEOUT_S = 5.0
"""Timeout of the quick commands (status, reset, load, ...) [s]."""


def reply_timeout(avg_timeout_s: float) -> float:
    """How long to wait for the reply to an averaging command whose window may last
    ``avg_timeout_s`` (the service's ``avg_timeout_s``, or the ``timeout`` asked) [s]."""
    return avg_timeout_s + REPLY_MARGIN_S


DEFAULT_AVG_TIMEOUT_S = float(HomingParams.model_fields["avg_timeout_s"].default)
"""The service's window when its ``avg_timeout_s`` is not known [s]."""
DEFAULT_AVERAGING_TIMEOUT_S = reply_timeout(DEFAULT_AVG_TIMEOUT_S)
"""Timeout of teach, zero and verify: the service's default window and the margin [s]."""
CANCEL_TIMEOUT_S = 0.3
"""How long a ``cancel`` sent on Ctrl-C or on a timeout waits for its reply [s]."""
CANCELLED_GRACE_S = 0.25
"""After that cancel, how long the interrupted command waits for its own (cancelled) reply [s]."""
_POLL_S = 0.05
_UNKNOWN_TRACKER = "unknown_tracker"
_ZENOH_TIMEOUT = b"Timeout"


def _window_bounds() -> tuple[float, float]:
    low, high = 0.0, float("inf")
    for meta in HomingParams.model_fields["avg_timeout_s"].metadata:
        if isinstance(meta, Ge):
            low = float(meta.ge)  # type: ignore[arg-type]
        elif isinstance(meta, Le):
            high = float(meta.le)  # type: ignore[arg-type]
    return low, high


def window_timeout(timeout_s: float) -> float:
    """The averaging window asked of the service for a client timeout [s].

    ``timeout_s`` less :data:`REPLY_MARGIN_S` (less a quarter of it for short timeouts),
    within the bounds of ``avg_timeout_s``.
    """
    low, high = _window_bounds()
    margin = min(REPLY_MARGIN_S, timeout_s / 4.0)
    return min(high, max(low, timeout_s - margin))


# ---------------------------------------------------------------------- errors
class ClientError(CommandFailed):
    """A request that got no usable answer (exit 3 unless said otherwise)."""


class Unreachable(ClientError):
    """The Zenoh session could not be opened in time."""


class Interrupted(ClientError):
    """``stop`` was set before the answer came."""


class NoReply(ClientError):
    """Nobody answered in time."""


class AmbiguousReply(ClientError):
    """More than one service that owns the tracker answered; ``replies`` holds them all."""

    def __init__(self, message: str, replies: Sequence[Reply[Any]]) -> None:
        super().__init__(message)
        self.replies = list(replies)


class UnreadableReply(ClientError):
    """A reply that does not match the contract this program reads (a field it needs is
    missing or malformed): the service speaks another version of it."""


# ---------------------------------------------------------------------- sessions
def client_config(
    connect: Sequence[str] | None,
    timeout_s: float,
    config_file: Path | None = None,
    *,
    reconnect: bool = False,
    config_label: str = "--zenoh-config",
) -> zenoh.Config:
    """The command line's policy: client mode, multicast scouting off, ``connect`` (default
    tcp/127.0.0.1:7447 unless ``config_file`` names endpoints), fail after ``timeout_s``.

    ``reconnect``: a long-running client comes back after its router or peer restarts.
    ``config_label``: where ``config_file`` came from, for error messages.
    """
    endpoints = list(connect or ([] if config_file is not None else [DEFAULT_ENDPOINT]))
    return build_config(
        "client",
        (),
        endpoints,
        config_file,
        connect_timeout_s=timeout_s,
        reconnect=reconnect,
        multicast_scouting=False,
        config_label=config_label,
    )


def unreachable_message(where: str, timeout_s: float) -> str:
    """What to check when a client cannot reach Zenoh at ``where``."""
    return (
        f"cannot reach Zenoh at {where} within {_secs(timeout_s)} s: is `tracker-homing serve` "
        f"running and listening there (its --listen, default {DEFAULT_ENDPOINT})? This command "
        "connects in client mode: it needs a listening peer such as serve, or a Zenoh router, "
        "at that endpoint (check --connect or TRACKER_HOMING_CONNECT)"
    )


def open_session(
    config: zenoh.Config,
    *,
    timeout_s: float | None,
    stop: threading.Event | None = None,
    where: str = DEFAULT_ENDPOINT,
    grace_s: float = OPEN_GRACE_S,
) -> zenoh.Session:
    """Open a Zenoh session without blocking the caller beyond ``timeout_s`` or ``stop``
    (:func:`~.sessions.open_interruptibly`): Unreachable when it fails or does not open in
    time (``timeout_s`` None: as long as it takes), Interrupted when ``stop`` is set first.
    """
    wait = "as long as it takes" if timeout_s is None else f"up to {_secs(timeout_s)} s"
    log.debug("opening a Zenoh session to %s (%s)", where, wait)
    try:
        return open_interruptibly(config, timeout_s=timeout_s, stop=stop, grace_s=grace_s)
    except NotOpened as exc:
        if exc.kind == "stopped":
            raise Interrupted(f"interrupted while connecting to Zenoh at {where}") from None
        if exc.detail:
            log.debug("zenoh: %s", exc.detail)
        raise Unreachable(unreachable_message(where, timeout_s or 0.0)) from None


# ---------------------------------------------------------------------- replies
M = TypeVar("M")
Reader = Callable[[Any, str], M]
"""Reads an ok reply's JSON (and what it answers, for the error): the contract's model of it."""


def as_is(doc: Any, _what: str) -> Any:
    """The reader of replies that have no model (the simulator's): the JSON itself."""
    return doc


def reading(model: Any) -> Reader[Any]:
    """The reader of replies of ``model`` (a model, or a union of models); annotate the reader
    with the model where it is a union."""

    def read_reply(doc: Any, what: str) -> Any:
        return read(model, doc, what)

    return read_reply


@dataclass(frozen=True)
class Reply(Generic[M]):
    """One reply: ``ok`` (a reply) or not (a ``reply_err``), its JSON (or text) as it came and
    who sent it; :attr:`value` and :attr:`failure` read it with the contract's models.

    ``interrupted`` is set when the request was interrupted and this reply came after the
    client sent ``cancel`` (whose own reply is ``cancel``).
    """

    ok: bool
    doc: Any
    replier: str | None = None
    interrupted: bool = False
    cancel: Reply[CancelReply] | None = field(default=None, compare=False)
    reader: Reader[M] = field(default=as_is, compare=False, repr=False)
    what: str = field(default="the reply", compare=False, repr=False)

    @property
    def value(self) -> M:
        """The ok reply as its model; :class:`UnreadableReply` when it does not match it."""
        if not self.ok:
            raise ValueError(f"{self.what} is an error reply: {self.message}")
        try:
            return self.reader(self.doc, f"the reply to {self.what}")
        except Unreadable as exc:
            raise UnreadableReply(str(exc)) from None

    @property
    def failure(self) -> CommandError:
        """The error reply as its model; :class:`UnreadableReply` when it does not match it."""
        if self.ok:
            raise ValueError(f"{self.what} is not an error reply")
        try:
            return read(CommandError, self.doc, f"the error reply to {self.what}")
        except Unreadable as exc:
            raise UnreadableReply(str(exc)) from None

    @property
    def error(self) -> str | None:
        """The error code of an error reply (``busy``, ``timeout``, ...); None for an ok reply
        (and for an error that is not the contract's, e.g. a text)."""
        if self.ok:
            return None
        try:
            return self.failure.error
        except UnreadableReply:
            return None

    @property
    def message(self) -> str:
        """The reply's sentence for a person (its ``message``, else the whole reply)."""
        text = self.doc.get("message") if isinstance(self.doc, dict) else None
        if isinstance(text, str):
            return text
        return self.doc if isinstance(self.doc, str) else orjson.dumps(self.doc).decode()


def _decode(payload: bytes) -> Any:
    try:
        return orjson.loads(payload)
    except orjson.JSONDecodeError:
        return payload.decode("utf-8", errors="replace")


class PendingQuery:
    """A ``get`` in flight; its replies are gathered by a callback as they come."""

    def __init__(
        self, session: zenoh.Session, selector: str, payload: Any, timeout_s: float
    ) -> None:
        self.selector = selector
        self._lock = threading.Lock()
        self._replies: list[Reply[Any]] = []
        self.finished = threading.Event()
        kwargs: dict[str, Any] = {}
        if payload is not None:
            kwargs = {"payload": orjson.dumps(payload), "encoding": JSON}
        session.get(
            selector,
            zenoh.handlers.Callback(self._on_reply, self.finished.set),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=max(0.001, timeout_s),
            **kwargs,
        )

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            ok, payload = True, reply.ok.payload.to_bytes()
        elif reply.err is not None:
            ok, payload = False, reply.err.payload.to_bytes()
            if payload == _ZENOH_TIMEOUT:  # zenoh's own error when the query times out
                return
        else:
            return
        replier = None if reply.replier_id is None else str(reply.replier_id.zid)
        with self._lock:
            self._replies.append(Reply(ok, _decode(payload), replier))

    @property
    def replies(self) -> list[Reply[Any]]:
        """The replies received so far."""
        with self._lock:
            return list(self._replies)

    def wait(self, deadline: float, stop: threading.Event | None = None) -> bool:
        """Wait until every replier has answered (True), ``deadline`` or ``stop`` (False)."""
        while not self.finished.wait(_POLL_S):
            if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
                return False
        return True


def choose_reply(replies: Sequence[Reply[M]], what: str) -> Reply[M]:
    """The one reply that answers ``what``.

    ``unknown_tracker`` errors come from services that do not own the tracker and count only
    when nothing else came. NoReply for none, AmbiguousReply for more than one.
    """
    owned = [r for r in replies if r.error != _UNKNOWN_TRACKER]
    if len(owned) > 1:
        repliers = ", ".join(r.replier or "?" for r in owned)
        raise AmbiguousReply(
            f"{len(owned)} replies to {what} (from Zenoh ids {repliers}): more than one service "
            "or simulator answers for this tracker; stop all but one (the replies are on stdout)",
            owned,
        )
    if owned:
        return owned[0]
    if replies:
        return replies[0]
    raise NoReply(f"no reply to {what}")


def _selector(key: str, params: Mapping[str, object]) -> str:
    if not params:
        return key
    return key + "?" + ";".join(f"{name}={value}" for name, value in params.items())


def _secs(value: float) -> str:
    """Seconds for a sentence: 4.992 -> "5", 0.25 -> "0.2"."""
    return f"{round(value, 1):g}"


def _seconds(value: float) -> str:
    return f"{value:.3f}".rstrip("0").rstrip(".")


# ---------------------------------------------------------------------- the client
class TrackerClient:
    """Commands, status and simulator control of one tracker ``{prefix}/{id}`` over ``session``.

    ``stop`` (e.g. set by SIGINT) ends any wait at once: quick requests raise Interrupted,
    averaging ones cancel their window first (see :meth:`averaging`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        tracker: str = DEFAULT_TRACKER,
        prefix: str = DEFAULT_PREFIX,
        *,
        stop: threading.Event | None = None,
    ) -> None:
        self.session = session
        self.tracker = check_tracker_id(tracker)
        self.prefix = check_prefix(prefix)
        self.keys = TrackerKeys(prefix, tracker)
        self.stop = stop

    def _what(self, name: str) -> str:
        return f"{name} of {self.keys.base}"

    def request(
        self,
        key: str,
        name: str,
        reader: Reader[M],
        *,
        params: Mapping[str, object] | None = None,
        payload: Any = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
    ) -> Reply[M]:
        """One ``get`` on ``key``: its one reply, read by ``reader`` (NoReply, AmbiguousReply,
        Interrupted)."""
        what = self._what(name)
        query = PendingQuery(self.session, _selector(key, params or {}), payload, timeout_s)
        log.debug("sent %s", query.selector)
        finished = query.wait(time.monotonic() + timeout_s, self.stop)
        if not finished and not query.replies and self.stop is not None and self.stop.is_set():
            raise Interrupted(f"interrupted while waiting for the reply to {what}")
        return self._choose(query, what, timeout_s, reader)

    def _choose(
        self, query: PendingQuery, what: str, timeout_s: float, reader: Reader[M]
    ) -> Reply[M]:
        replies = [replace(r, reader=reader, what=what) for r in query.replies]
        if not replies:
            raise NoReply(
                f"no reply to {what} within {_secs(timeout_s)} s: is a service for "
                f"{self.keys.base} running and connected to this Zenoh network?"
            )
        return choose_reply(replies, what)

    # --- quick commands -----------------------------------------------------------------
    def status(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Reply[Status]:
        """The tracker's status document."""
        return self.request(self.keys.status, "status", reading(Status), timeout_s=timeout_s)

    def calibration(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Reply[Calibration]:
        """The calibration in force (the file's schema)."""
        key = self.keys.calibration
        return self.request(key, "calibration", reading(Calibration), timeout_s=timeout_s)

    def export(
        self, fmt: str, inverse: bool, timeout_s: float = DEFAULT_TIMEOUT_S
    ) -> Reply[ExportReply]:
        """The taught frame in format ``fmt`` (F_c in F_b; ``inverse``: F_b in F_c)."""
        params = {"format": fmt, "inverse": "true" if inverse else "false"}
        return self.request(
            self.keys.cmd("export"),
            "export",
            reading(ExportReply),
            params=params,
            timeout_s=timeout_s,
        )

    def command(self, name: str, timeout_s: float = DEFAULT_TIMEOUT_S) -> Reply[CommandReply]:
        """``reset``, ``load`` or ``cancel``: one reply."""
        reader: Reader[CommandReply] = reading(CommandReply)
        return self.request(self.keys.cmd(name), name, reader, timeout_s=timeout_s)

    def fit(self, drop: int | None = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> Reply[FitReply]:
        """Fit the frame to the points taught with ``teach(at=...)`` (without point ``drop``)."""
        params = {} if drop is None else {"drop": drop}
        key = self.keys.cmd("fit")
        return self.request(key, "fit", reading(FitReply), params=params, timeout_s=timeout_s)

    def history(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Reply[HistoryReply]:
        """The saved calibrations, oldest first, with the change of frame between them."""
        key = self.keys.cmd("history")
        return self.request(key, "history", reading(HistoryReply), timeout_s=timeout_s)

    def load(
        self, revision: int | None = None, timeout_s: float = DEFAULT_TIMEOUT_S
    ) -> Reply[LoadReply | LoadRevisionReply]:
        """Load the calibration file again, or restore ``revision`` of the history (saved as a
        new revision)."""
        key = self.keys.cmd("load")
        if revision is None:
            return self.request(key, "load", reading(LoadReply), timeout_s=timeout_s)
        reader: Reader[LoadRevisionReply] = reading(LoadRevisionReply)
        params = {"revision": revision}
        return self.request(key, "load", reader, params=params, timeout_s=timeout_s)

    def cancel(self, timeout_s: float = CANCEL_TIMEOUT_S) -> Reply[CancelReply]:
        """End an averaging in progress (its caller gets ``cancelled``); ok no-op otherwise."""
        key = self.keys.cmd("cancel")
        return self.request(key, "cancel", reading(CancelReply), timeout_s=timeout_s)

    # --- averaging commands -------------------------------------------------------------
    def teach(
        self,
        *,
        samples: int | None = None,
        at: Sequence[float] | None = None,
        timeout_s: float = DEFAULT_AVERAGING_TIMEOUT_S,
    ) -> Reply[TeachPointReply | TeachHomedReply | TeachAtReply]:
        """Teach the next point (held until its window is averaged); with ``at`` (x, y, z in
        F_c [m]) record a point of known position for :meth:`fit` instead."""
        params = {} if at is None else {"at": ",".join(repr(float(v)) for v in at)}
        reader: Reader[TeachPointReply | TeachHomedReply | TeachAtReply] = reading(TeachReply)
        return self.averaging("teach", reader, timeout_s=timeout_s, samples=samples, params=params)

    def zero(
        self, *, samples: int | None = None, timeout_s: float = DEFAULT_AVERAGING_TIMEOUT_S
    ) -> Reply[ZeroReply]:
        """Zero at the current pose (held until its window is averaged)."""
        return self.averaging("zero", reading(ZeroReply), timeout_s=timeout_s, samples=samples)

    def verify(
        self,
        *,
        point: int | None = None,
        expected: Sequence[float] | None = None,
        samples: int | None = None,
        timeout_s: float = DEFAULT_AVERAGING_TIMEOUT_S,
    ) -> Reply[VerifyReply]:
        """Compare a window with taught point ``point`` (1, 2, 3) or ``expected`` (x, y, z in
        F_c [m]); the reply says ``within_tolerance``. Exactly one of the two."""
        if (point is None) == (expected is None):
            raise ValueError("verify needs exactly one of point and expected")
        params: dict[str, object] = {}
        payload = None
        if point is not None:
            params["point"] = point
        else:
            assert expected is not None
            x, y, z = (float(v) for v in expected)
            payload = {"expected": {"x": x, "y": y, "z": z}}
        return self.averaging(
            "verify",
            reading(VerifyReply),
            timeout_s=timeout_s,
            samples=samples,
            params=params,
            payload=payload,
        )

    def averaging(
        self,
        name: str,
        reader: Reader[M],
        *,
        timeout_s: float,
        samples: int | None = None,
        params: Mapping[str, object] | None = None,
        payload: Any = None,
    ) -> Reply[M]:
        """An averaging command with the window ``timeout=`` :func:`window_timeout`.

        When no reply comes in ``timeout_s``, or ``stop`` is set, ``cancel`` is sent; an
        interrupted command then returns its ``cancelled`` reply (``interrupted`` set) if the
        service sends it within :data:`CANCELLED_GRACE_S`, else raises Interrupted. A timeout
        raises NoReply naming what the cancel did.
        """
        what = self._what(name)
        query_params: dict[str, object] = dict(params or {})
        if samples is not None:
            query_params["samples"] = samples
        query_params["timeout"] = _seconds(window_timeout(timeout_s))
        query = PendingQuery(
            self.session, _selector(self.keys.cmd(name), query_params), payload, timeout_s
        )
        log.debug("sent %s", query.selector)
        query.wait(time.monotonic() + timeout_s, self.stop)
        if query.replies:
            return self._choose(query, what, timeout_s, reader)
        # No answer: make sure no window goes on that nobody waits for.
        cancel = self._cancel_quietly()
        if self.stop is not None and self.stop.is_set():
            if cancel is not None:  # the service is there: its cancelled reply is on the way
                query.wait(time.monotonic() + CANCELLED_GRACE_S)
            if query.replies:
                reply = self._choose(query, what, timeout_s, reader)
                return replace(reply, interrupted=True, cancel=cancel)
            raise Interrupted(
                f"interrupted while waiting for the reply to {what}; {_cancel_outcome(cancel)}"
            )
        raise NoReply(
            f"no reply to {what} within {_secs(timeout_s)} s (is a service for {self.keys.base} "
            f"running and connected?); {_cancel_outcome(cancel)}"
        )

    def _cancel_quietly(self) -> Reply[CancelReply] | None:
        query = PendingQuery(self.session, self.keys.cmd("cancel"), None, CANCEL_TIMEOUT_S)
        query.wait(time.monotonic() + CANCEL_TIMEOUT_S)
        what = self._what("cancel")
        try:
            replies = [replace(r, reader=reading(CancelReply), what=what) for r in query.replies]
            return choose_reply(replies, what)
        except ClientError:
            return None

    # --- the tool tip (contract §10) -----------------------------------------------------
    def pivot(
        self, *, samples: int | None = None, timeout_s: float = DEFAULT_AVERAGING_TIMEOUT_S
    ) -> Reply[PivotReply]:
        """Pivot calibration of the tool tip (held until its window is collected and solved)."""
        return self.averaging("pivot", reading(PivotReply), timeout_s=timeout_s, samples=samples)

    def tool(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Reply[ToolReply]:
        """The tool tip in force (a read)."""
        return self.request(self.keys.cmd("tool"), "tool", reading(ToolReply), timeout_s=timeout_s)

    def clear_tool(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Reply[Any]:
        """Removes the tool: a put of ``{"clear": true}`` on ``cmd/tool`` (a change, which a get
        cannot make, so that read rights never clear it: contract §11). A put has no reply: the
        outcome is the tool result or failure the service records in ``status`` next."""
        what = self._what("tool clear")
        deadline = time.monotonic() + timeout_s
        before = self.status(timeout_s=timeout_s)
        if not before.ok or not isinstance(before.doc, dict):
            return before
        self.session.put(self.keys.cmd("tool"), b'{"clear": true}', encoding=JSON)
        while True:
            left = deadline - time.monotonic()
            if left <= 0.0:
                raise NoReply(f"no outcome of {what} in status within {_secs(timeout_s)} s")
            if self.stop is None:
                time.sleep(_POLL_S)
            elif self.stop.wait(_POLL_S):
                raise Interrupted(f"interrupted while waiting for the outcome of {what}")
            now = self.status(timeout_s=left)
            outcome = _tool_outcome(before.doc, now.doc, self.tracker) if now.ok else None
            if outcome is not None:
                return outcome

    # --- the simulator ------------------------------------------------------------------
    def sim_goto(
        self,
        position_c: Sequence[float],
        rpy_deg: Sequence[float] = (0.0, 0.0, 0.0),
        timeout_s: float = DEFAULT_TIMEOUT_S,
    ) -> Reply[Any]:
        """Move the simulated tracker to ``position_c`` [m] in F_c, turned by roll, pitch,
        yaw [deg] (R_c,tr = Rz(yaw) Ry(pitch) Rx(roll))."""
        x, y, z = (float(v) for v in position_c)
        roll, pitch, yaw = (float(v) for v in rpy_deg)
        payload = {
            "position": {"x": x, "y": y, "z": z},
            "rpy_deg": {"roll": roll, "pitch": pitch, "yaw": yaw},
        }
        key = TrackerKeys(self.prefix, self.tracker).sim("goto")
        return self.request(key, "sim goto", as_is, payload=payload, timeout_s=timeout_s)

    def sim_base(
        self,
        translate_mm: Sequence[float],
        rotate_deg: Sequence[float],
        timeout_s: float = DEFAULT_TIMEOUT_S,
    ) -> Reply[Any]:
        """Move the simulated base frame F_b of this tracker's sim (every tracker in it): rotate
        by roll, pitch, yaw [deg] about F_b's origin, then translate [mm], from where it began."""
        x, y, z = (float(v) for v in translate_mm)
        roll, pitch, yaw = (float(v) for v in rotate_deg)
        payload = {
            "translate_mm": {"x": x, "y": y, "z": z},
            "rotate_deg": {"roll": roll, "pitch": pitch, "yaw": yaw},
        }
        key = TrackerKeys(self.prefix, self.tracker).sim("base")
        return self.request(key, "sim base", as_is, payload=payload, timeout_s=timeout_s)

    def sim_pivot(
        self, tilt_deg: float, period_s: float, timeout_s: float = DEFAULT_TIMEOUT_S
    ) -> Reply[Any]:
        """Make the simulated tracker turn about its commanded position (its tool's tip) by
        ``tilt_deg``, the tilt going round once per ``period_s``, until the next ``sim goto``."""
        payload = {"tilt_deg": float(tilt_deg), "period_s": float(period_s)}
        key = TrackerKeys(self.prefix, self.tracker).sim("pivot")
        return self.request(key, "sim pivot", as_is, payload=payload, timeout_s=timeout_s)

    def sim_truth(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Reply[Any]:
        """The simulator's hidden F_c-in-F_b transform (``r_bc``, ``p_bc``) now in force."""
        key = TrackerKeys(self.prefix, self.tracker).sim("truth")
        return self.request(key, "sim truth", as_is, timeout_s=timeout_s)


def _tool_outcome(before: dict[str, Any], now: Any, tracker: str) -> Reply[Any] | None:
    """The reply-like outcome of a tool command recorded in ``now`` (a status) since
    ``before``: its ``last_result`` (ok) or ``last_error``, without ``at``; None: not yet."""
    if not isinstance(now, dict):
        return None
    for field_name, ok in (("last_result", True), ("last_error", False)):
        doc = now.get(field_name)
        if isinstance(doc, dict) and doc.get("command") == "tool" and doc != before.get(field_name):
            return Reply(ok, {"tracker": tracker, **{k: v for k, v in doc.items() if k != "at"}})
    return None


def _cancel_outcome(cancel: Reply[CancelReply] | None) -> str:
    if cancel is None:
        return "sent cancel, which got no reply either"
    if cancel.ok:
        return f"sent cancel: {cancel.message}"
    return f"sent cancel, refused: {cancel.message}"


__all__ = [
    "CANCEL_TIMEOUT_S",
    "DEFAULT_AVERAGING_TIMEOUT_S",
    "DEFAULT_TIMEOUT_S",
    "REPLY_MARGIN_S",
    "AmbiguousReply",
    "ClientError",
    "ExitCode",
    "Interrupted",
    "NoReply",
    "PendingQuery",
    "Reply",
    "TrackerClient",
    "Unreachable",
    "UnreadableReply",
    "choose_reply",
    "client_config",
    "open_session",
    "reading",
    "reply_timeout",
    "window_timeout",
]
