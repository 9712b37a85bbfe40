"""A test queryable that answers like `tracker-homing serve` for one tracker (SPEC 5).

For the client side of commands whose service side lives elsewhere, or to play a second
service that answers for the same tracker. It records every query it receives (leaf,
parameters, payload) and answers:

- ``cmd/teach``, ``cmd/zero``, ``cmd/verify``: held like an averaging window; after the
  query's ``timeout`` parameter (seconds) an error reply ``timeout`` (unless ``hold``, which
  never gives up); ``verify`` with ``window_s`` set replies ok after that long, with
  ``within_tolerance`` as configured;
- ``cmd/cancel``: every held query gets the error reply ``cancelled``, the cancel an ok
  reply; with nothing held an ok no-op (``answer_cancel=False``: no reply at all);
- ``cmd/reset``, ``cmd/load``: ok; ``status``: a status document; any other id:
  ``unknown_tracker`` (when ``other_ids`` is set, for any id matched by ``{prefix}/*``).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import orjson
import zenoh

JSON = zenoh.Encoding.APPLICATION_JSON
AVERAGING = ("teach", "zero", "verify")


@dataclass(frozen=True)
class Received:
    """One query the mimic received."""

    leaf: str
    parameters: dict[str, str]
    payload: Any


_FLAGS: dict[str, Any] = {"home_done": False, "zero_done": False, "teach_point_order": 1}
_WINDOW: dict[str, Any] = {
    "samples": 100,
    "spread_mm": 0.3,
    "spread_deg": 0.05,
    "rms_mm": 0.1,
    "rms_deg": 0.02,
}
_ORIGIN = {"x": 0.0, "y": 0.0, "z": 0.0}
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def ok_reply(command: str, message: str, **fields: Any) -> dict[str, Any]:
    """An ok reply of ``command`` as the contract has it (without ``tracker``): P1 stored for
    teach, a zero at the origin, a verify of P1 0.4 mm off; ``fields`` set."""
    shape: dict[str, dict[str, Any]] = {
        "teach": {"point": 1, **_WINDOW, "position_b": _ORIGIN, "orientation_b": _IDENTITY},
        "zero": {**_WINDOW, "p0": _ORIGIN, "r0": _IDENTITY},
        "verify": {
            **_WINDOW,
            "point": 1,
            "expected_c": _ORIGIN,
            "measured_c": {"x": 0.0004, "y": 0.0, "z": 0.0},
            "deviation_mm": 0.4,
            "deviation_c_mm": {"x": 0.4, "y": 0.0, "z": 0.0},
            "tolerance_mm": 2.0,
            "within_tolerance": True,
        },
        "cancel": {"cancelled": None},
    }
    base = {"ok": True, "command": command, "message": message, **_FLAGS}
    return base | shape.get(command, {}) | fields


def status_document(tracker: str, **fields: Any) -> dict[str, Any]:
    """A status document of the shape the service publishes (SPEC 5), with ``fields`` set."""
    doc: dict[str, Any] = {
        "tracker": tracker,
        "status_seq": 7,
        "frame": "raw",
        "home_done": False,
        "zero_done": False,
        "teach_point_order": 1,
        "waiting_for_avg": True,
        "pending": {
            "command": "teach",
            "point": 2,
            "collected": 40,
            "target": 100,
            "source": "query",
        },
        "tracking": "ok",
        "last_sample_age_s": 0.004,
        "loss_timeout_s": 0.5,
        "lost_count": 0,
        "last_lost_at": None,
        "last_gap_s": None,
        "samples": {"accepted": 12345, "rejected": 2, "rejected_by_reason": {"not_json": 2}},
        "puts": {"executed": 0, "falling_edge": 0, "invalid": 0, "not_put": 0},
        "last_error": {
            "ok": False,
            "command": "teach",
            "error": "too_close",
            "message": "P2 is 5.0 mm from P1; it must be at least 20.0 mm away.",
            "at": "2026-12-15T10:00:00+00:00",
        },
        "last_result": {
            **ok_reply("teach", "P1 stored; teach P2 next"),
            "at": "2026-12-15T09:59:00+00:00",
        },
        "verify": None,
        "uncertainty": None,
        "frame_valid": True,
        "reference": None,
        "parameters": {"avg_samples": 100},
        "taught_parameters": None,
        "calibration_path": f"calibration/tracker/{tracker}.json",
        "service": {"zid": "0", "host": "mimic", "pid": 1, "started_at": "2026-12-15T09:00:00Z"},
        "version": "0.1.0",
        "kernel": "python",
    }
    doc.update(fields)
    return doc


class MimicService:
    """Answers ``{prefix}/{tracker}/...`` like the service; see the module docstring."""

    def __init__(
        self,
        session: zenoh.Session,
        tracker: str = "vive1",
        prefix: str = "tracker",
        *,
        hold: bool = False,
        answer_cancel: bool = True,
        within_tolerance: bool = True,
        window_s: float | None = None,
        other_ids: bool = False,
        status: dict[str, Any] | None = None,
    ) -> None:
        self.tracker = tracker
        self.hold = hold
        self.answer_cancel = answer_cancel
        self.within_tolerance = within_tolerance
        self.window_s = window_s
        self.status = status or status_document(tracker)
        self._cond = threading.Condition()
        self._received: list[Received] = []
        self._held: list[tuple[str, zenoh.Query]] = []
        self._unanswered: list[zenoh.Query] = []
        self._timers: list[threading.Timer] = []
        base = f"{prefix}/*" if other_ids else f"{prefix}/{tracker}"
        self._queryables = [
            session.declare_queryable(f"{base}/cmd/*", self._on_command),
            session.declare_queryable(f"{base}/status", self._on_status),
        ]

    # --- answers ------------------------------------------------------------------------
    def _reply(self, query: zenoh.Query, doc: dict[str, Any], ok: bool = True) -> None:
        body = orjson.dumps({"tracker": self.tracker, **doc})
        if ok:
            query.reply(query.key_expr, body, encoding=JSON)
        else:
            query.reply_err(body, encoding=JSON)

    def _error(self, query: zenoh.Query, command: str, code: str, message: str) -> None:
        doc = {"ok": False, "command": command, "error": code, "message": message}
        self._reply(query, doc, ok=False)

    def _record(self, query: zenoh.Query) -> tuple[str, str, dict[str, str]]:
        key = str(query.key_expr)
        tracker = key.split("/")[-3] if "/cmd/" in key else key.split("/")[-2]
        leaf = key.rsplit("/", 1)[-1]
        pairs = (part.partition("=") for part in str(query.parameters).split(";") if part)
        params = {name: value for name, _, value in pairs}
        payload = None if query.payload is None else orjson.loads(query.payload.to_bytes())
        with self._cond:
            self._received.append(Received(leaf, params, payload))
            self._cond.notify_all()
        return tracker, leaf, params

    def _on_status(self, query: zenoh.Query) -> None:
        tracker, _, _ = self._record(query)
        if tracker != self.tracker:
            self._error(query, "status", "unknown_tracker", f"not serving {tracker!r}")
        elif not self.hold:
            self._reply(query, self.status)
        else:
            with self._cond:
                self._unanswered.append(query)

    def _on_command(self, query: zenoh.Query) -> None:
        tracker, name, params = self._record(query)
        if tracker != self.tracker:
            self._error(query, name, "unknown_tracker", f"not serving {tracker!r}")
            query.drop()
            return
        if name == "cancel":
            self._on_cancel(query)
            return
        if name not in AVERAGING:
            self._reply(query, ok_reply(name, f"{name} done"))
            query.drop()
            return
        with self._cond:
            self._held.append((name, query))
        delay = self.window_s
        if delay is None and not self.hold and "timeout" in params:
            delay = float(params["timeout"])
        if delay is not None:
            timer = threading.Timer(delay, self._end_window, (name, query, delay))
            timer.daemon = True
            self._timers.append(timer)
            timer.start()

    def _end_window(self, name: str, query: zenoh.Query, delay: float) -> None:
        with self._cond:
            if (name, query) not in self._held:
                return
            self._held.remove((name, query))
        if self.window_s is not None:
            doc = ok_reply(name, f"{name} done")
            if name == "verify":
                doc |= {"within_tolerance": self.within_tolerance}
            self._reply(query, doc)
        else:
            self._error(query, name, "timeout", f"{name}: 0 of 100 samples in {delay:g} s")
        query.drop()

    def _on_cancel(self, query: zenoh.Query) -> None:
        with self._cond:
            held, self._held = self._held, []
        if not self.answer_cancel:
            with self._cond:
                self._held = held
                self._unanswered.append(query)
            return
        for name, pending in held:
            self._error(pending, name, "cancelled", f"{name} cancelled")
            pending.drop()
        message = f"cancelled {held[0][0]}" if held else "nothing to cancel"
        cancelled = held[0][0] if held else None
        self._reply(query, ok_reply("cancel", message, cancelled=cancelled))
        query.drop()

    # --- for the test ---------------------------------------------------------------------
    def received(self, leaf: str | None = None) -> list[Received]:
        """The queries received so far (only those on ``leaf``, if given)."""
        with self._cond:
            return [r for r in self._received if leaf is None or r.leaf == leaf]

    def wait_for(self, leaf: str, timeout_s: float = 10.0, count: int = 1) -> Received:
        """The ``count``-th query on ``leaf`` (AssertionError after ``timeout_s``)."""
        with self._cond:
            if not self._cond.wait_for(lambda: len(self.received(leaf)) >= count, timeout_s):
                raise AssertionError(f"the mimic got no {leaf} query within {timeout_s:g} s")
            return self.received(leaf)[count - 1]

    def close(self) -> None:
        """Undeclare; held queries are dropped unanswered."""
        for timer in self._timers:
            timer.cancel()
        for queryable in self._queryables:
            queryable.undeclare()
        with self._cond:
            dropped = [q for _, q in self._held] + self._unanswered
            self._held, self._unanswered = [], []
        for query in dropped:
            query.drop()

    def __enter__(self) -> MimicService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
