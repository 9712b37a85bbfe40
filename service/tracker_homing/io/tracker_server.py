"""One tracker served over Zenoh: the adapter between its key space and the homing core.

Every entry point (raw sample, command, timer tick, status query) takes the
tracker's lock, so the core sees one event at a time whichever Zenoh thread
delivers it. A ``teach``/``zero`` query is held and replied to when its
averaging ends (deferred reply), from the thread that fed the last sample.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from datetime import datetime, timezone
from typing import Any

import orjson
import zenoh

from .. import __version__
from ..contract.calibration import Calibration
from ..contract.keys import TrackerKeys
from ..contract.params import HomingParams
from ..core.homing import CommandResult, HomedPose, Proposal, TrackerHoming, error
from ..core.samples import Sample, parse_raw
from .calibration_store import (
    CalibrationError,
    calibration_path,
    load_calibration,
    save_calibration,
)
from .mavlink_udp import MavlinkSender

JSON = zenoh.Encoding.APPLICATION_JSON
AVERAGING_PARAMETERS = {"samples", "timeout"}


def encode_pose(tracker: str, pose: HomedPose) -> bytes:
    """The homed-pose JSON of SPEC 5."""
    w, x, y, z = pose.orientation
    px, py, pz = pose.position
    return orjson.dumps(
        {
            "tracker": tracker,
            "seq": pose.seq,
            "stamp": pose.stamp,
            "frame": pose.frame,
            "position": {"x": px, "y": py, "z": pz},
            "orientation": {"x": x, "y": y, "z": z, "w": w},
            "rotmat": pose.rotmat,
            "zyx_deg": pose.zyx_deg,
            "home_done": pose.home_done,
            "zero_done": pose.zero_done,
            "teach_point_order": pose.teach_point_order,
            "waiting_for_avg": pose.waiting_for_avg,
        }
    )


def _utc_now() -> datetime:
    return datetime.now(timezone.utc)


def parse_averaging_parameters(
    command: str, parameters: dict[str, str]
) -> tuple[int | None, float | None] | CommandResult:
    """``samples``/``timeout`` query parameters, or a ``bad_request`` result."""
    allowed = AVERAGING_PARAMETERS if command in ("teach", "zero") else set()
    unknown = sorted(set(parameters) - allowed)
    if unknown:
        accepted = ", ".join(sorted(allowed)) or "none"
        return error(
            command,
            "bad_request",
            f"unknown parameter(s) {', '.join(unknown)} for {command}; accepted: {accepted}",
        )
    samples: int | None = None
    timeout: float | None = None
    try:
        if "samples" in parameters:
            samples = int(parameters["samples"])
        if "timeout" in parameters:
            timeout = float(parameters["timeout"])
    except ValueError:
        return error(
            command,
            "bad_request",
            f"samples must be a whole number and timeout a number of seconds, got {parameters!r}",
        )
    return samples, timeout


class TrackerServer:
    """Serves one tracker: raw in, homed and status out, commands, calibration file."""

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str,
        tracker: str,
        params: HomingParams,
        calibration_template: str,
        *,
        loss_timeout_s: float,
        max_payload_bytes: int,
        homed_congestion: zenoh.CongestionControl,
        mavlink_out: MavlinkSender | None = None,
    ) -> None:
        self.tracker = tracker
        self.keys = TrackerKeys(prefix, tracker)
        self.params = params
        self.path = calibration_path(calibration_template, tracker)
        self.loss_timeout_s = loss_timeout_s
        self.max_payload_bytes = max_payload_bytes
        self.log = logging.LoggerAdapter(logging.getLogger("tracker_homing"), {"tracker": tracker})
        self._core = TrackerHoming(params)
        self._lock = threading.Lock()
        self._rejected: Counter[str] = Counter()
        self._last_sample_at: float | None = None
        self._tracking = "never"
        self._lost_count = 0
        self._last_lost_at: str | None = None
        self._last_gap_s: float | None = None
        self._last_error: dict[str, Any] | None = None
        self._last_result: dict[str, Any] | None = None
        self._pending_query: zenoh.Query | None = None
        self._pending_source = "put"
        self._in_force: Calibration | None = None
        self._status_signature: tuple[Any, ...] | None = None
        self._mavlink_out = mavlink_out
        self._closed = False
        self._load_at_start()
        self._homed = session.declare_publisher(
            self.keys.homed, encoding=JSON, congestion_control=homed_congestion
        )
        self._status = session.declare_publisher(
            self.keys.status, encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._raw = session.declare_subscriber(
            self.keys.raw, zenoh.handlers.Callback(self._on_raw, indirect=False)
        )
        self._token = session.liveliness().declare_token(self.keys.alive)
        with self._lock:
            self._publish_status_if_changed()

    # --- samples --------------------------------------------------------------------

    def _on_raw(self, sample: zenoh.Sample) -> None:
        try:
            self.ingest(parse_raw(sample.payload.to_bytes(), self.max_payload_bytes))
        except Exception:
            self.log.exception("raw sample handling failed")

    def ingest(self, parsed: Sample | str) -> None:
        """Feeds one parsed raw sample (or counts its reject reason)."""
        now = time.monotonic()
        with self._lock:
            if self._closed:
                return
            if isinstance(parsed, str):
                self._rejected[parsed] += 1
                return
            if parsed.stamp is None:
                parsed.stamp = time.time()
            previous, self._last_sample_at = self._last_sample_at, now
            pose, finished = self._core.feed(parsed, now)
            self._homed.put(encode_pose(self.tracker, pose))
            if self._mavlink_out is not None and pose.home_done:
                self._mavlink_out.offer(pose.position, pose.orientation, pose.stamp)
            # Only the tracking state or a finished command can change the status signature
            # here; skipping the check otherwise keeps it off the per-sample path.
            status_may_change = self._tracking != "ok" or finished is not None
            if self._tracking != "ok":
                if self._tracking == "lost" and previous is not None:
                    self._last_gap_s = now - previous
                    self.log.info("tracking regained after %.3f s without samples", now - previous)
                self._tracking = "ok"
            if finished is not None:
                self._finish(finished)
            if status_may_change:
                self._publish_status_if_changed()

    def count_reject(self, reason: str) -> None:
        """Counts a sample dropped before parsing (e.g. a bad MAVLink datagram)."""
        with self._lock:
            self._rejected[reason] += 1

    def tick(self, now: float) -> None:
        """Timer: fails an averaging past its deadline and marks the tracker lost."""
        with self._lock:
            if self._closed:
                return
            result = self._core.tick(now)
            if result is not None:
                self._complete(result, self._take_pending_query())
            last = self._last_sample_at
            if self._tracking == "ok" and last is not None and now - last > self.loss_timeout_s:
                self._tracking = "lost"
                self._lost_count += 1
                self._last_lost_at = _utc_now().isoformat()
                self.log.warning("tracking lost: no sample for %.3f s", now - last)
            self._publish_status_if_changed()

    # --- commands ---------------------------------------------------------------------

    def command(self, name: str, parameters: dict[str, str], query: zenoh.Query | None) -> None:
        """Runs a command; replies to ``query`` (when given) once it is done."""
        with self._lock:
            if self._closed:
                self._complete(error(name, "shutting_down", "the service is stopping"), query)
                return
            parsed = parse_averaging_parameters(name, parameters)
            if isinstance(parsed, CommandResult):
                self._complete(parsed, query)
            elif name in ("teach", "zero"):
                self._start_averaging(name, parsed, query)
            elif name == "reset":
                cancelled, result = self._core.reset()
                if cancelled is not None:
                    self._complete(cancelled, self._take_pending_query())
                self._in_force = None
                self._bump_mavlink_reset()
                self._complete(result, query)
            else:
                self._complete(self._load(), query)
            self._publish_status_if_changed()

    def _start_averaging(
        self, name: str, parsed: tuple[int | None, float | None], query: zenoh.Query | None
    ) -> None:
        samples, timeout = parsed
        now = time.monotonic()
        if name == "teach":
            refusal = self._core.start_teach(now, samples, timeout)
        else:
            refusal = self._core.start_zero(now, samples, timeout)
        if refusal is not None:
            self._complete(refusal, query)
            return
        self._pending_query = query
        self._pending_source = "query" if query is not None else "put"
        pending = self._core.pending
        assert pending is not None
        what = f"teach P{pending.point}" if name == "teach" else "zero"
        self.log.info("%s started: averaging %d samples", what, pending.target)

    def _load(self) -> CommandResult:
        busy = self._core.busy("load")
        if busy is not None:
            return busy
        try:
            calibration = load_calibration(self.path, self.tracker)
        except CalibrationError as exc:
            return error("load", exc.code, exc.message)
        result = self._core.load(calibration)
        if result.ok:
            self._in_force = calibration
            self._bump_mavlink_reset()
        return result

    def _load_at_start(self) -> None:
        if not self.path.exists():
            self.log.info("no calibration file %s yet: serving the raw pose", self.path)
            return
        result = self._load()
        if result.ok:
            self.log.info("calibration loaded from %s", self.path)
        else:
            self._record(result)
            self.log.error("calibration %s not loaded: %s", self.path, result.message)

    def _finish(self, finished: CommandResult | Proposal) -> None:
        result = self._save(finished) if isinstance(finished, Proposal) else finished
        self._complete(result, self._take_pending_query())

    def _save(self, proposal: Proposal) -> CommandResult:
        calibration = Calibration(
            tracker=self.tracker,
            saved_at=_utc_now(),
            parameters=self.params,
            homing=proposal.state.homing,
            zero=proposal.state.zero,
        )
        try:
            report = save_calibration(self.path, calibration)
        except CalibrationError as exc:
            self.log.error("calibration not saved: %s", exc.message)
            return self._core.refuse(
                proposal, "save_failed", f"{exc.message}; nothing changed, the old file is kept"
            )
        if report.moved_aside is not None:
            self.log.warning(
                "the invalid calibration file was kept as %s (%s)",
                report.moved_aside,
                report.moved_aside_reason,
            )
        self.log.info("calibration saved to %s", self.path)
        self._in_force = calibration
        self._bump_mavlink_reset()
        return self._core.accept(proposal)

    def _take_pending_query(self) -> zenoh.Query | None:
        query, self._pending_query = self._pending_query, None
        return query

    def _complete(self, result: CommandResult, query: zenoh.Query | None) -> None:
        self._record(result)
        payload = orjson.dumps({"tracker": self.tracker, **result.payload()})
        if result.ok:
            self.log.info("%s ok: %s", result.command, result.message)
        else:
            self.log.warning("%s failed (%s): %s", result.command, result.code, result.message)
        if query is None:
            return
        try:
            if result.ok:
                query.reply(query.key_expr, payload, encoding=JSON)
            else:
                query.reply_err(payload, encoding=JSON)
        finally:
            query.drop()

    def _record(self, result: CommandResult) -> None:
        entry = {**result.payload(), "at": _utc_now().isoformat()}
        if result.ok:
            self._last_result = entry
        else:
            self._last_error = entry

    def _bump_mavlink_reset(self) -> None:
        if self._mavlink_out is not None:
            self._mavlink_out.bump_reset_counter()

    # --- status and calibration --------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The status document (SPEC 5): flags, pending command, counters, last error."""
        with self._lock:
            return self._status_doc(time.monotonic())

    def _status_doc(self, now: float) -> dict[str, Any]:
        core = self._core
        pending = core.pending
        last = self._last_sample_at
        return {
            "tracker": self.tracker,
            "frame": "homed" if core.home_done else "raw",
            "home_done": core.home_done,
            "zero_done": core.zero_done,
            "teach_point_order": core.teach_point_order,
            "waiting_for_avg": core.waiting_for_avg,
            "pending": None
            if pending is None
            else {
                "command": pending.command,
                "point": pending.point,
                "collected": pending.collected,
                "target": pending.target,
                "source": self._pending_source,
            },
            "tracking": self._tracking,
            "last_sample_age_s": None if last is None else now - last,
            "loss_timeout_s": self.loss_timeout_s,
            "lost_count": self._lost_count,
            "last_lost_at": self._last_lost_at,
            "last_gap_s": self._last_gap_s,
            "samples": {
                "accepted": core.accepted,
                "rejected": sum(self._rejected.values()),
                "rejected_by_reason": dict(sorted(self._rejected.items())),
            },
            "last_error": self._last_error,
            "last_result": self._last_result,
            "parameters": self.params.model_dump(),
            "calibration_path": str(self.path),
            "version": __version__,
        }

    def calibration(self) -> dict[str, Any]:
        """The calibration in force, in the file's schema (``saved_at`` null if never saved)."""
        with self._lock:
            if self._in_force is not None:
                return self._in_force.model_dump(mode="json")
            state = self._core.state
            return Calibration(
                tracker=self.tracker,
                saved_at=None,
                parameters=self.params,
                homing=state.homing,
                zero=state.zero,
            ).model_dump(mode="json")

    def _publish_status_if_changed(self) -> None:
        core = self._core
        pending = core.pending
        signature = (
            core.home_done,
            core.zero_done,
            core.teach_point_order,
            None if pending is None else (pending.command, pending.point),
            self._tracking,
            None if self._last_error is None else self._last_error["at"],
            None if self._last_result is None else self._last_result["at"],
        )
        if signature != self._status_signature:
            self._status_signature = signature
            self._status.put(orjson.dumps(self._status_doc(time.monotonic())))

    # --- shutdown ---------------------------------------------------------------------

    def close(self) -> None:
        """Answers a held query with ``shutting_down`` and undeclares everything."""
        with self._lock:
            self._closed = True
            cancelled = self._core.cancel("shutting_down", "cancelled: the service is stopping")
            if cancelled is not None:
                self._complete(cancelled, self._take_pending_query())
        self._raw.undeclare()
        self._token.undeclare()
        self._homed.undeclare()
        self._status.undeclare()
