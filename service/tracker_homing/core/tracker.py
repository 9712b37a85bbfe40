"""One served tracker, sans-I/O: the logic between the key space and the homing core.

:class:`TrackerCore` takes parsed samples, requests, timer ticks, loaded files and the
outcome of saves, each with the time (``now`` monotonic, ``wall`` UNIX seconds), and returns
what the adapter must do as :class:`Effects`: replies to held queries (the adapter's
:class:`Replier`), a calibration to save, log lines, and whether the status or the calibration
changed. It also builds the status and calibration documents. The adapter
(``io/tracker_server.py``) only moves bytes: it owns the Zenoh entities, the file store and the
lock.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any, Literal, Protocol

import numpy as np
from pydantic import TypeAdapter

from ..contract.calibration import Calibration
from ..contract.calibration import ReferencePose as StoredReference
from ..contract.params import HomingParams
from ..contract.payloads import (
    CommandFailure,
    CommandResult,
    PendingCommand,
    PutCounters,
    Quaternion,
    RecordedFailure,
    RecordedResult,
    RecordedVerify,
    ReferenceCorrection,
    ReferenceStatus,
    SampleCounters,
    ServiceInfo,
    Status,
    Vector3,
    VerifyResult,
)
from .commands import PutKind, Request
from .feed_watch import DUPLICATE_WINDOW_S, FeedChange, FeedWatch
from .homing import OutputPose, Proposal, ProposalPending, TrackerHoming, failure
from .reference import ReferenceMode, ReferenceReading, ReferenceVerdict, ReferenceWatch
from .rotations import angles_to_deg, matrix_to_quat
from .samples import Sample
from .tracking import TrackingMonitor

LogLevel = Literal["info", "warning", "error"]
Kernel = Literal["native", "python"]


class Replier(Protocol):
    """Where a command's result goes: a held Zenoh query, a ROS 2 service call, ... (the
    adapter's; the core hands it back with the result, None for a put: no reply)."""

    def send(self, tracker: str, result: CommandResult) -> None:
        """Delivers ``result`` (called once, from the adapter's reply thread)."""


@dataclass
class Effects:
    """What the adapter must do after one event, in order."""

    replies: list[tuple[Replier | None, CommandResult]] = field(default_factory=list)
    save: Calibration | None = None
    """A completed homing or zeroing to write; report the outcome with :meth:`saved`."""
    logs: list[tuple[LogLevel, str]] = field(default_factory=list)
    calibration_changed: bool = False
    """Homing or zeroing in force changed (MAVLink reset_counter, ROS 2 /tf_static)."""


@dataclass(frozen=True)
class ReferenceConfig:
    """A reference tracker fixed to the cell (contract §9): its id, the mode, and where its
    readings come from (the adapter's rolling mean of its raw samples)."""

    tracker: str
    mode: ReferenceMode
    read: Callable[[], ReferenceReading]


@dataclass(frozen=True)
class LoadFailure:
    """A calibration that could not be loaded: ``no_file`` or ``invalid_file`` (a file, or the
    history), ``no_revision`` (no such revision in the history)."""

    code: Literal["no_file", "invalid_file", "no_revision"]
    message: str


_RECORDED: TypeAdapter[Any] = TypeAdapter(RecordedResult)
_IDENTITY = np.eye(3)


def _utc(wall: float) -> datetime:
    return datetime.fromtimestamp(wall, timezone.utc)


class TrackerCore:
    """The service logic of one tracker (contract §4-6), one event at a time."""

    def __init__(
        self,
        prefix: str,
        tracker: str,
        params: HomingParams,
        *,
        loss_timeout_s: float,
        calibration_path: str,
        service: ServiceInfo,
        version: str,
        reference: ReferenceConfig | None = None,
        kernel: Kernel = "python",
    ) -> None:
        self.prefix = prefix
        self.kernel: Kernel = kernel
        """What computes the per-sample path, said in the status (the adapter chooses it)."""
        self.tracker = tracker
        self.params = params
        self.calibration_path = calibration_path
        self.service = service
        self.version = version
        self.reference = reference
        self._watch = (
            None
            if reference is None
            else ReferenceWatch(
                reference.mode, params.reference_drift_mm, params.reference_drift_deg
            )
        )
        self.homing = TrackerHoming(params, None if reference is None else self._reference_now)
        self.tracking = TrackingMonitor(loss_timeout_s)
        self.feed = FeedWatch()
        self._rejected: Counter[str] = Counter()
        self._puts: Counter[PutKind] = Counter()
        self._holder: Replier | None = None
        self._source: Literal["query", "put"] = "put"
        self._proposal: Proposal | None = None
        self._in_force: Calibration | None = None
        self._last_error: RecordedFailure | None = None
        self._last_result: Any = None
        self._last_verify: RecordedVerify | None = None
        self._signature: tuple[Any, ...] | None = None
        self._status_seq = 0
        self._closed = False

    # --- samples (the hot path) ------------------------------------------------------

    def sample(
        self, sample: Sample, now: float, wall: float, source: str | None = None
    ) -> tuple[OutputPose, Effects | None]:
        """The output pose of one accepted sample, and effects if any.

        ``source``: what the adapter knows of the sender (a Zenoh source id), or None; it
        tells two feeds apart. A sample without a stamp gets ``wall`` (its receive time).
        """
        effects = self._observe(sample.seq, sample.stamp, source, now, wall)
        if sample.stamp is None:
            sample.stamp = wall
        pose, finished = self.homing.feed(sample, now)
        if finished is not None:
            effects = effects or Effects()
            if isinstance(finished, Proposal):
                self._proposal = finished
                effects.save = self._calibration_of(finished, wall)
            else:
                self._finish(finished, self._take_holder(), wall, effects)
        return pose, effects

    def homed_elsewhere(
        self, seq: int | None, stamp: float | None, now: float, wall: float, source: str | None
    ) -> Effects | None:
        """Takes one accepted sample whose output pose and ``homed`` JSON the native kernel
        computed from :meth:`TrackerHoming.output_state` (no window averaging): the same
        bookkeeping as :meth:`sample`. ``seq`` and ``stamp`` [s] as sent (None: none)."""
        effects = self._observe(seq, stamp, source, now, wall)
        self.homing.count_homed_elsewhere()
        return effects

    def _observe(
        self, seq: int | None, stamp: float | None, source: str | None, now: float, wall: float
    ) -> Effects | None:
        """The feed watch and the tracking monitor take one accepted sample."""
        effects: Effects | None = None
        change = self.feed.observe(seq, stamp, source, now)
        if change is not None:
            effects = Effects()
            self._feed_changed(change, wall, effects)
        tracking = self.tracking
        if tracking.state == "ok":
            tracking.last_sample_at = now
        else:
            gap = tracking.sample(now)
            effects = effects or Effects()
            if gap is not None:
                effects.logs.append(
                    ("info", f"tracking regained after {gap:.3f} s without samples")
                )
        return effects

    def reject(self, reason: str) -> None:
        """Counts a sample dropped by reason (not JSON, bad quaternion, a bad datagram, ...)."""
        self._rejected[reason] += 1

    def saved(self, error: str | None, wall: float) -> Effects:
        """The outcome of writing :attr:`Effects.save`: None when written, else why not."""
        proposal, self._proposal = self._proposal, None
        if proposal is None:
            raise RuntimeError("saved() without a calibration to save")
        effects = Effects()
        result: CommandResult
        if error is None:
            result = self.homing.accept(proposal)
            self._in_force = self._calibration_of(proposal, wall)
            self._homing_changed(wall, effects)
            effects.logs.append(("info", f"calibration saved to {self.calibration_path}"))
        else:
            effects.logs.append(("error", f"calibration not saved: {error}"))
            result = self.homing.refuse(
                proposal, "save_failed", f"{error}; nothing changed, the old file is kept"
            )
        self._finish(result, self._take_holder(), wall, effects)
        return effects

    # --- commands --------------------------------------------------------------------

    def command(
        self,
        request: Request | CommandFailure,
        holder: Replier | None,
        now: float,
        wall: float,
        *,
        source: Literal["query", "put"] | None = None,
    ) -> Effects:
        """Runs teach, zero, verify, pivot, reset, cancel or tool (a refused request is answered
        as is).

        ``source`` says whether a caller waits for the reply (default: a ``holder`` means a
        query, None a put); an adapter that wraps every command in a holder says it here.
        """
        self._require_no_proposal()
        effects = Effects()
        if isinstance(request, CommandFailure):
            self._finish(request, holder, wall, effects)
            return effects
        if self._closed:
            self._finish(
                failure(request.name, "shutting_down", "the service is stopping"),
                holder,
                wall,
                effects,
            )
            return effects
        homing = self.homing
        if request.name == "fit":
            self._propose(homing.fit(request.drop), holder, wall, effects)
        elif request.name in ("teach", "zero", "verify", "pivot"):
            if request.at_c is not None:
                refusal = homing.start_teach_at(
                    now, request.at_c, request.samples, request.timeout_s
                )
            elif request.name == "teach":
                refusal = homing.start_teach(now, request.samples, request.timeout_s)
            elif request.name == "pivot":
                refusal = homing.start_pivot(now, request.samples, request.timeout_s)
            elif request.name == "zero":
                refusal = homing.start_zero(now, request.samples, request.timeout_s)
            else:
                assert request.verify is not None
                refusal = homing.start_verify(
                    now, request.verify, request.samples, request.timeout_s
                )
            if refusal is not None:
                self._finish(refusal, holder, wall, effects)
                return effects
            self._holder = holder
            self._source = source or ("put" if holder is None else "query")
            pending = homing.pending
            assert pending is not None
            what = request.name if pending.point is None else f"{request.name} P{pending.point}"
            effects.logs.append(("info", f"{what} started: averaging {pending.target} samples"))
        elif request.name == "reset":
            ended, result = homing.reset()
            if ended is not None:
                self._finish(ended, self._take_holder(), wall, effects)
            self._in_force = None
            self._homing_changed(wall, effects)
            self._finish(result, holder, wall, effects)
        elif request.name == "cancel":
            ended, cancelled = homing.cancel()
            if ended is not None:
                self._finish(ended, self._take_holder(), wall, effects)
            self._finish(cancelled, holder, wall, effects)
        elif request.name == "tool":
            self._tool(request.clear_tool, holder, wall, effects, source)
        else:
            raise ValueError(f"{request.name} is not run by command(); load() reads a file")
        return effects

    def _tool(
        self,
        clear: bool,
        holder: Replier | None,
        wall: float,
        effects: Effects,
        source: Literal["query", "put"] | None,
    ) -> None:
        """``cmd/tool``: the tool in force (a read, never recorded), or its clearing, saved
        like a homing before it takes effect."""
        if not clear:
            effects.replies.append((holder, self.homing.tool_result()))
            return
        outcome = self.homing.clear_tool()
        if not isinstance(outcome, Proposal):
            self._finish(outcome, holder, wall, effects)
            return
        self._proposal = outcome
        self._holder = holder
        self._source = source or ("put" if holder is None else "query")
        effects.save = self._calibration_of(outcome, wall)

    def load(
        self, loaded: Calibration | LoadFailure, holder: Replier | None, wall: float
    ) -> Effects:
        """Replaces homing and zeroing with a file's (``loaded``, read by the adapter)."""
        self._require_no_proposal()
        effects = Effects()
        if self._closed:
            result: CommandResult = failure("load", "shutting_down", "the service is stopping")
        elif isinstance(loaded, LoadFailure):
            result = self.homing.busy("load") or failure("load", loaded.code, loaded.message)
        else:
            result = self.homing.load(loaded, loaded.parameters)
            if result.ok:
                self._in_force = loaded
                self._homing_changed(wall, effects)
                self._log_taught_parameters(effects)
                self._warn_if_unwatched(effects)
        self._finish(result, holder, wall, effects)
        return effects

    def restore(
        self, revision: int, saved: Calibration | LoadFailure, holder: Replier | None, wall: float
    ) -> Effects:
        """``load?revision=N``: puts revision ``revision`` of the history (``saved``, read by
        the adapter) in force through the save path a teach takes: a new revision."""
        self._require_no_proposal()
        effects = Effects()
        if self._closed:
            self._finish(
                failure("load", "shutting_down", "the service is stopping"), holder, wall, effects
            )
        elif isinstance(saved, LoadFailure):
            refusal = self.homing.busy("load") or failure("load", saved.code, saved.message)
            self._finish(refusal, holder, wall, effects)
        else:
            self._propose(self.homing.restore(saved, revision), holder, wall, effects)
        return effects

    @property
    def save_kind(self) -> str:
        """The command whose save is pending (teach, zero, fit, load), for the history."""
        if self._proposal is None:
            raise RuntimeError("no save is pending")
        return self._proposal.result.command

    def _propose(
        self,
        proposal: Proposal | CommandFailure,
        holder: Replier | None,
        wall: float,
        effects: Effects,
    ) -> None:
        """A proposal made at once (fit, restore) is to be saved; a refusal is answered."""
        if isinstance(proposal, CommandFailure):
            self._finish(proposal, holder, wall, effects)
            return
        self._proposal = proposal
        self._holder = holder
        self._source = "put" if holder is None else "query"
        effects.save = self._calibration_of(proposal, wall)

    def load_at_start(self, loaded: Calibration | LoadFailure, wall: float) -> Effects:
        """Takes the file found at start: in force when valid (no ``last_result``: nothing
        was commanded), else the refusal is logged and recorded in ``last_error``."""
        effects = Effects()
        if isinstance(loaded, LoadFailure):
            result: CommandResult = failure("load", loaded.code, loaded.message)
        else:
            result = self.homing.load(loaded, loaded.parameters)
            if result.ok:
                self._in_force = loaded
                self._homing_changed(wall, effects)
                effects.logs.append(("info", f"calibration loaded from {self.calibration_path}"))
                self._log_taught_parameters(effects)
                self._warn_if_unwatched(effects)
                return effects
        self._finish(result, None, wall, effects)
        effects.logs.append(("error", f"calibration not loaded at start: {result.message}"))
        return effects

    def _log_taught_parameters(self, effects: Effects) -> None:
        """Logs which parameters the loaded homing was taught under, when they are not the
        ones in force (its points keep them; everything done from now on uses the new)."""
        taught = self._taught_parameters()
        if taught is None:
            return
        now = self.params.model_dump()
        changed = ", ".join(
            f"{name} {value!r} (now {now[name]!r})"
            for name, value in taught.model_dump().items()
            if value != now[name]
        )
        effects.logs.append(
            (
                "warning",
                f"the homing was taught with other parameters: {changed}; its points keep "
                "them, the next teach, zero and verify use the ones in force",
            )
        )

    def count_put(self, kind: PutKind) -> None:
        """Counts a sample on a command key by what it did (executed, falling edge, invalid,
        not a put)."""
        self._puts[kind] += 1

    def tick(self, now: float, wall: float) -> Effects | None:
        """Timer: fails an averaging past its deadline and declares a lost tracking."""
        if self._proposal is not None:
            return None
        effects: Effects | None = None
        timed_out = self.homing.tick(now)
        if timed_out is not None:
            effects = Effects()
            self._finish(timed_out, self._take_holder(), wall, effects)
        silent = self.tracking.tick(now, wall)
        if silent is not None:
            effects = effects or Effects()
            effects.logs.append(("warning", f"tracking lost: no sample for {silent:.3f} s"))
        if self.reference is not None:
            effects = self._judge_reference(wall, effects)
        change = self.feed.tick(now)
        if change is not None:
            effects = effects or Effects()
            self._feed_changed(change, wall, effects)
        return effects

    def close(self, wall: float) -> Effects:
        """The service is stopping: the averaging in progress ends with ``shutting_down``."""
        effects = Effects()
        self._closed = True
        if self._proposal is None:
            ended = self.homing.abort("shutting_down", "was cancelled: the service is stopping")
            if ended is not None:
                self._finish(ended, self._take_holder(), wall, effects)
        return effects

    # --- the feed ---------------------------------------------------------------------

    def _feed_changed(self, change: FeedChange, wall: float, effects: Effects) -> None:
        """A second feed showed (``duplicate_feed`` in ``last_error``) or is gone (a log)."""
        if change == "single":
            effects.logs.append(
                ("info", f"one feed again: no out-of-order sample for {DUPLICATE_WINDOW_S:g} s")
            )
            return
        self._finish(
            failure(
                "raw",
                "duplicate_feed",
                f"two feeds publish {self.prefix}/{self.tracker}/raw: samples keep arriving "
                "out of order (seq not increasing, stamp going back, or another sender); the "
                "homed pose mixes them: stop one of them",
            ),
            None,
            wall,
            effects,
        )

    # --- the reference tracker --------------------------------------------------------

    def _homing_changed(self, wall: float, effects: Effects) -> None:
        """Homing or zeroing in force changed: tell the adapter, and judge the reference
        against the new homing at once (not only at the next tick)."""
        effects.calibration_changed = True
        if self.reference is not None:
            self._judge_reference(wall, effects)

    def _warn_if_unwatched(self, effects: Effects) -> None:
        """A loaded homing taught without the configured reference: say that nothing watches it."""
        homing = self.homing
        if self.reference is not None and homing.home_done and homing.stored_reference is None:
            effects.logs.append(
                (
                    "warning",
                    f"the homing in force holds no pose of the reference tracker "
                    f"{self.reference.tracker}, so nothing watches its frame "
                    "(status.reference.state not_recorded): teach it again to record one",
                )
            )

    def _reference_now(self) -> StoredReference | str:
        """REF's averaged raw pose for a taught point that completes now, or why there is none."""
        assert self.reference is not None
        reading = self.reference.read()
        if reading.lost:
            return (
                f"the reference tracker {self.reference.tracker} is not tracked (no recent sample)"
            )
        if reading.mean is None:
            return (
                f"the reference tracker {self.reference.tracker} has sent only {reading.samples} "
                "samples since it was last lost, not a full window"
            )
        return StoredReference(
            tracker=self.reference.tracker,
            position=Vector3.of(reading.mean.position),
            orientation=Quaternion.of_wxyz(matrix_to_quat(reading.mean.rotation)),
            samples=reading.samples,
        )

    def _judge_reference(self, wall: float, effects: Effects | None) -> Effects | None:
        """Reads REF, applies the correction (compensate) and the frame validity."""
        assert self.reference is not None and self._watch is not None
        before = self._watch.verdict
        verdict = self._watch.judge(self.homing.stored_reference, self.reference.read())
        if verdict.change is not before.change:
            self.homing.compensate(verdict.change)
        self.homing.frame_valid = verdict.frame_valid
        if verdict.state == before.state and verdict.frame_valid == before.frame_valid:
            return effects
        effects = effects or Effects()
        effects.logs.append(("info", f"reference {self.reference.tracker}: {verdict.state}"))
        if verdict.state == "drifted" and self._watch.mode == "watch":
            self._finish(
                failure(
                    "reference",
                    "frame_drift",
                    f"the reference tracker {self.reference.tracker} moved "
                    f"{verdict.drift_mm:.1f} mm / {verdict.drift_deg:.2f} deg since the homing "
                    f"(limits {self.params.reference_drift_mm:g} mm / "
                    f"{self.params.reference_drift_deg:g} deg): the base stations moved; homed "
                    "poses are not valid until it is back or the tracker is homed again",
                ),
                None,
                wall,
                effects,
            )
        return effects

    def _reference_status(self) -> ReferenceStatus | None:
        if self.reference is None or self._watch is None:
            return None
        verdict: ReferenceVerdict = self._watch.verdict
        change = verdict.change
        correction = (
            None
            if change is None
            else ReferenceCorrection(
                translation_mm=Vector3.of(change.translation * 1000.0),
                rotation_deg=float(angles_to_deg(change.rotation[None], _IDENTITY)[0]),
            )
        )
        return ReferenceStatus(
            tracker=self.reference.tracker,
            mode=self._watch.mode,
            state=verdict.state,
            drift_mm=verdict.drift_mm,
            drift_deg=verdict.drift_deg,
            correction=correction,
        )

    # --- documents -------------------------------------------------------------------

    def status(self, now: float) -> Status:
        """The status document (contract §5), numbered: each call gets the next ``status_seq``."""
        homing, tracking = self.homing, self.tracking
        pending = homing.pending
        self._status_seq += 1
        return Status(
            tracker=self.tracker,
            status_seq=self._status_seq,
            frame="homed" if homing.home_done else "raw",
            home_done=homing.home_done,
            zero_done=homing.zero_done,
            teach_point_order=homing.teach_point_order,
            waiting_for_avg=homing.waiting_for_avg,
            pending=None
            if pending is None
            else PendingCommand(
                command=pending.command,
                point=pending.point,
                collected=pending.collected,
                target=pending.target,
                source=self._source,
            ),
            tracking=tracking.state,
            last_sample_age_s=tracking.age_s(now),
            loss_timeout_s=tracking.loss_timeout_s,
            lost_count=tracking.lost_count,
            last_lost_at=None if tracking.last_lost_wall is None else _utc(tracking.last_lost_wall),
            last_gap_s=tracking.last_gap_s,
            samples=SampleCounters(
                accepted=homing.accepted,
                rejected=sum(self._rejected.values()),
                rejected_by_reason=dict(sorted(self._rejected.items())),
                out_of_order=self.feed.out_of_order,
                duplicate_feeds=self.feed.duplicates,
            ),
            duplicate_feed=self.feed.duplicate,
            puts=PutCounters(
                executed=self._puts["executed"],
                falling_edge=self._puts["falling_edge"],
                invalid=self._puts["invalid"],
                not_put=self._puts["not_put"],
            ),
            last_error=self._last_error,
            last_result=self._last_result,
            verify=self._last_verify,
            uncertainty=None if homing.state.homing is None else homing.state.homing.uncertainty,
            frame_valid=homing.frame_valid,
            reference=self._reference_status(),
            parameters=self.params,
            taught_parameters=self._taught_parameters(),
            calibration_path=self.calibration_path,
            service=self.service,
            version=self.version,
            kernel=self.kernel,
        )

    def _taught_parameters(self) -> HomingParams | None:
        """The homing's parameters when they are not the ones in force, else None."""
        homing = self.homing.state.homing
        if homing is None or homing.parameters == self.params:
            return None
        return homing.parameters

    def status_changed(self) -> bool:
        """True once after each change of flags, pending command, tracking or last results
        (counters ride along: they do not count as a change)."""
        homing = self.homing
        pending = homing.pending
        signature = (
            homing.home_done,
            homing.zero_done,
            homing.teach_point_order,
            None if pending is None else (pending.command, pending.point),
            self.tracking.state,
            self.feed.duplicate,
            self.homing.frame_valid,
            None if self._watch is None else self._watch.verdict.state,
            id(self._last_error),
            id(self._last_result),
            id(self._last_verify),
        )
        if signature == self._signature:
            return False
        self._signature = signature
        return True

    def calibration(self) -> Calibration:
        """The calibration in force, in the file's schema (``saved_at`` null if never saved)."""
        if self._in_force is not None:
            return self._in_force
        state = self.homing.state
        return Calibration(
            prefix=self.prefix,
            tracker=self.tracker,
            saved_at=None,
            parameters=self.params,
            homing=state.homing,
            zero=state.zero,
            tool=state.tool,
        )

    # --- internals -------------------------------------------------------------------

    def _calibration_of(self, proposal: Proposal, wall: float) -> Calibration:
        return Calibration(
            prefix=self.prefix,
            tracker=self.tracker,
            saved_at=_utc(wall),
            parameters=self.params,
            homing=proposal.state.homing,
            zero=proposal.state.zero,
            tool=proposal.state.tool,
        )

    def _require_no_proposal(self) -> None:
        if self._proposal is not None:
            raise ProposalPending("report the pending save with saved() first")

    def _take_holder(self) -> Replier | None:
        holder, self._holder = self._holder, None
        return holder

    def _finish(
        self, result: CommandResult, holder: Replier | None, wall: float, effects: Effects
    ) -> None:
        """Records ``result`` in the status, logs it and queues its reply."""
        at = {"at": _utc(wall)}
        if isinstance(result, CommandFailure):
            self._last_error = RecordedFailure.model_validate({**result.model_dump(), **at})
            effects.logs.append(
                ("warning", f"{result.command} failed ({result.error}): {result.message}")
            )
        else:
            if isinstance(result, VerifyResult):
                self._last_verify = RecordedVerify.model_validate({**result.model_dump(), **at})
            else:
                self._last_result = _RECORDED.validate_python({**result.model_dump(), **at})
            effects.logs.append(("info", f"{result.command} ok: {result.message}"))
        effects.replies.append((holder, result))
