"""The sans-I/O service logic of one tracker, :class:`TrackerCore`, and its Effects contract:
what the adapter must do after each event (replies, a calibration to save, logs, whether the
calibration in force changed) and what ``status`` says, with no network, file or clock.

Expected frames come from the known hidden frames of :mod:`support.cells` (scipy), never from
the code under test.
"""

from __future__ import annotations

from datetime import datetime, timezone

import numpy as np
import pytest

from support.cells import EXACT, P1_C, P2_C, P3_C, R_P1, R_P2, R_P3, WORLD, N, still
from tracker_homing.contract.calibration import Calibration
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import CommandFailure, CommandResult, ServiceInfo
from tracker_homing.core.commands import Request
from tracker_homing.core.homing import ProposalPending
from tracker_homing.core.samples import Sample
from tracker_homing.core.tracker import Effects, Kernel, LoadFailure, TrackerCore

SERVICE = ServiceInfo(
    zid="0", host="test", pid=1, started_at=datetime(2026, 1, 1, tzinfo=timezone.utc)
)
WALL = 1_798_200_000.0  # UNIX seconds of the events (2026-12-25)


class _HeldQuery:
    """Stands for the adapter's held query (the core only hands it back)."""

    def send(self, tracker: str, result: CommandResult) -> None:
        raise AssertionError("the core never sends a reply itself")


HOLDER = _HeldQuery()


def make_core(kernel: Kernel = "python", **params: object) -> TrackerCore:
    return TrackerCore(
        "tracker",
        "vive1",
        HomingParams(avg_samples=N, **params),
        loss_timeout_s=0.5,
        calibration_path="calibration/tracker/vive1.json",
        service=SERVICE,
        version="test",
        kernel=kernel,
    )


class Clock:
    """Monotonic time of the events [s], 250 Hz between samples."""

    def __init__(self) -> None:
        self.now = 100.0

    def step(self) -> float:
        self.now += 0.004
        return self.now


def window(
    core: TrackerCore,
    clock: Clock,
    samples: list[Sample],
    *,
    report_save: bool = True,
    save_error: str | None = None,
) -> list[Effects]:
    """Feeds ``samples``; the effects of every sample that had some. A save the window asks
    for is reported at once when ``report_save`` (written, or failed with ``save_error``)."""
    out = []
    for sample in samples:
        _pose, effects = core.sample(sample, clock.step(), WALL)
        if effects is None:
            continue
        out.append(effects)
        if effects.save is not None and report_save:
            out.append(core.saved(save_error, WALL))
    return out


def teach_all(core: TrackerCore, clock: Clock, *, last_save: str | None = None) -> list[Effects]:
    """P1, P2 and P3 taught from still windows of the known cell; P3's save reported as
    ``last_save``. The effects of P3's window."""
    effects: list[Effects] = []
    for p, r in ((P1_C, R_P1), (P2_C, R_P2), (P3_C, R_P3)):
        core.command(Request("teach"), HOLDER, clock.now, WALL)
        effects = window(core, clock, still(WORLD, p, r), save_error=last_save)
    return effects


def replies_of(effects: list[Effects]) -> list[object]:
    return [result for e in effects for _holder, result in e.replies]


def test_a_completed_homing_is_a_proposal_until_its_save_is_reported() -> None:
    core, clock = make_core(), Clock()
    for p, r in ((P1_C, R_P1), (P2_C, R_P2)):
        core.command(Request("teach"), HOLDER, clock.now, WALL)
        window(core, clock, still(WORLD, p, r))
    core.command(Request("teach"), HOLDER, clock.now, WALL)
    effects = window(core, clock, still(WORLD, P3_C, R_P3), report_save=False)
    asking = [e for e in effects if e.save is not None]
    assert len(asking) == 1 and asking[0].replies == []
    save = asking[0].save
    assert isinstance(save, Calibration)
    assert save.prefix == "tracker" and save.tracker == "vive1" and save.homing is not None
    # The frame in the proposal is the cell's, from scipy's frame of the hidden cell.
    np.testing.assert_allclose(np.array(save.homing.r_bc), WORLD.r_bc.as_matrix(), atol=EXACT)
    # Nothing is in force yet, and no other event may reach the core before the outcome.
    assert not core.homing.home_done and core.status(clock.now).teach_point_order == 2
    with pytest.raises(ProposalPending):
        core.command(Request("zero"), HOLDER, clock.now, WALL)
    done = core.saved(None, WALL)
    assert done.calibration_changed
    assert [holder for holder, _ in done.replies] == [HOLDER]
    assert done.replies[0][1].ok and core.homing.home_done
    assert core.calibration().homing == save.homing
    assert any("calibration saved to" in text for _level, text in done.logs)


def test_a_failed_save_refuses_the_homing_and_keeps_the_state() -> None:
    core, clock = make_core(), Clock()
    effects = teach_all(core, clock, last_save="disk full")
    (reply,) = [r for r in replies_of(effects[-1:])]
    assert isinstance(reply, CommandFailure) and reply.error == "save_failed"
    assert "disk full" in reply.message
    assert not effects[-1].calibration_changed
    status = core.status(clock.now)
    assert not status.home_done and status.teach_point_order == 2
    assert status.last_error is not None and status.last_error.error == "save_failed"
    assert ("error", "calibration not saved: disk full") in effects[-1].logs
    with pytest.raises(RuntimeError):
        core.saved(None, WALL)  # no save is pending any more


def test_the_file_at_start_is_taken_when_valid_and_reported_when_not() -> None:
    taught, clock = make_core(), Clock()
    teach_all(taught, clock)
    file = taught.calibration()
    assert file.homing is not None

    fresh = make_core()
    effects = fresh.load_at_start(file, WALL)
    assert effects.calibration_changed and effects.replies == []
    status = fresh.status(0.0)
    assert status.home_done and status.last_result is None and status.last_error is None

    broken = make_core()
    effects = broken.load_at_start(LoadFailure("invalid_file", "not JSON"), WALL)
    assert not effects.calibration_changed
    assert effects.replies == [(None, effects.replies[0][1])]
    status = broken.status(0.0)
    assert not status.home_done
    assert status.last_error is not None and status.last_error.error == "invalid_file"
    assert any(level == "error" and "not loaded at start" in text for level, text in effects.logs)


def test_load_replaces_the_homing_and_a_failure_changes_nothing() -> None:
    taught, clock = make_core(), Clock()
    teach_all(taught, clock)
    file = taught.calibration()
    core = make_core()
    missing = core.load(LoadFailure("no_file", "no such file"), HOLDER, WALL)
    ((holder, result),) = missing.replies
    assert holder is HOLDER and isinstance(result, CommandFailure) and result.error == "no_file"
    assert not missing.calibration_changed and not core.homing.home_done
    loaded = core.load(file, HOLDER, WALL)
    assert loaded.calibration_changed and loaded.replies[0][1].ok and core.homing.home_done


def test_closing_ends_the_averaging_in_progress_and_refuses_what_follows() -> None:
    core, clock = make_core(), Clock()
    core.command(Request("teach"), HOLDER, clock.now, WALL)
    window(core, clock, still(WORLD, P1_C, R_P1)[: N // 2])
    effects = core.close(WALL)
    ((holder, result),) = effects.replies
    assert holder is HOLDER and isinstance(result, CommandFailure)
    assert result.error == "shutting_down" and not core.homing.waiting_for_avg
    later = core.command(Request("zero"), HOLDER, clock.now, WALL)
    assert [r.error for _h, r in later.replies if isinstance(r, CommandFailure)] == [
        "shutting_down"
    ]
    loads = core.load(LoadFailure("no_file", "x"), HOLDER, WALL)
    assert [r.error for _h, r in loads.replies if isinstance(r, CommandFailure)] == [
        "shutting_down"
    ]


def test_closing_with_a_save_pending_leaves_the_outcome_to_the_save() -> None:
    core, clock = make_core(), Clock()
    for p, r in ((P1_C, R_P1), (P2_C, R_P2)):
        core.command(Request("teach"), HOLDER, clock.now, WALL)
        window(core, clock, still(WORLD, p, r))
    core.command(Request("teach"), HOLDER, clock.now, WALL)
    window(core, clock, still(WORLD, P3_C, R_P3), report_save=False)
    assert core.close(WALL).replies == []  # the proposal's reply waits for the save
    done = core.saved(None, WALL)
    assert done.replies[0][0] is HOLDER and done.replies[0][1].ok


def test_status_changes_on_flags_and_results_and_not_on_counters() -> None:
    core, clock = make_core(), Clock()
    assert core.status_changed()  # the first status is a change
    assert not core.status_changed()
    core.reject("not_json")
    core.count_put("invalid")
    window(core, clock, still(WORLD, P1_C, R_P1)[:2])  # tracking starts: a change
    assert core.status_changed()
    window(core, clock, still(WORLD, P1_C, R_P1)[:3])  # more samples: counters only
    assert not core.status_changed()
    status = core.status(clock.now)
    assert status.samples.rejected_by_reason == {"not_json": 1}
    assert status.samples.accepted == 5 and status.puts.invalid == 1
    core.command(Request("teach"), None, clock.now, WALL)  # a pending command: a change
    assert core.status_changed()
    assert core.status(clock.now).pending is not None
    window(core, clock, still(WORLD, P1_C, R_P1))  # P1 stored: a change
    assert core.status_changed() and core.status(clock.now).teach_point_order == 1


def test_an_averaging_past_its_deadline_fails_on_a_tick() -> None:
    core, clock = make_core(avg_timeout_s=1.0), Clock()
    core.command(Request("teach"), HOLDER, clock.now, WALL)
    assert core.tick(clock.now + 0.5, WALL) is None
    effects = core.tick(clock.now + 1.5, WALL)
    assert effects is not None
    ((holder, result),) = effects.replies
    assert holder is HOLDER and isinstance(result, CommandFailure) and result.error == "timeout"
    assert core.status(clock.now + 1.5).teach_point_order == 0


def test_a_silent_tracker_is_lost_on_a_tick_and_regained_by_a_sample() -> None:
    core, clock = make_core(), Clock()
    window(core, clock, still(WORLD, P1_C, R_P1)[:2])
    effects = core.tick(clock.now + 0.6, WALL)  # loss_timeout_s is 0.5
    assert effects is not None
    assert any(level == "warning" and "tracking lost" in t for level, t in effects.logs)
    assert core.status(clock.now + 0.6).tracking == "lost"
    clock.now += 1.0
    (regained,) = window(core, clock, still(WORLD, P1_C, R_P1)[:1])
    assert any("tracking regained" in text for _level, text in regained.logs)
    assert core.status(clock.now).tracking == "ok"


def test_reset_and_cancel_reply_to_the_averaging_they_end_and_to_their_caller() -> None:
    core, clock = make_core(), Clock()
    teach_all(core, clock)
    waiting, caller = _HeldQuery(), _HeldQuery()
    core.command(Request("zero"), waiting, clock.now, WALL)
    cancelled = core.command(Request("cancel"), caller, clock.now, WALL)
    assert [h for h, _ in cancelled.replies] == [waiting, caller]
    assert isinstance(cancelled.replies[0][1], CommandFailure)
    assert cancelled.replies[0][1].error == "cancelled" and cancelled.replies[1][1].ok
    assert not cancelled.calibration_changed and core.homing.home_done
    core.command(Request("zero"), waiting, clock.now, WALL)
    reset = core.command(Request("reset"), caller, clock.now, WALL)
    assert [h for h, _ in reset.replies] == [waiting, caller]
    assert reset.calibration_changed and not core.homing.home_done
    assert core.calibration().homing is None and reset.save is None  # the file is not touched


def test_a_sample_without_a_stamp_gets_its_receive_time() -> None:
    core = make_core()
    sample = still(WORLD, P1_C, R_P1)[0]
    sample.stamp = None
    pose, _effects = core.sample(sample, 1.0, WALL)
    assert pose.stamp == WALL


def test_a_sample_homed_elsewhere_is_counted_and_watched_as_one_fed_here() -> None:
    """The native kernel's bookkeeping (homed_elsewhere) against sample(): the same counters,
    tracking, feed watch (seq going back twice: a second feed) and kernel in the status."""
    here, elsewhere, clock = make_core(), make_core("native"), Clock()
    samples = still(WORLD, P1_C, R_P1)
    for seq, sample in zip((1, 2, 1, 3, 1), samples, strict=False):
        sample.seq = seq
        now = clock.step()
        here.sample(sample, now, WALL, "a")
        elsewhere.homed_elsewhere(seq, sample.stamp, now, WALL, "a")
    a, b = here.status(clock.now), elsewhere.status(clock.now)
    assert b.samples == a.samples and b.samples.accepted == 5
    assert b.samples.out_of_order == 2 and b.duplicate_feed and a.duplicate_feed
    assert (b.tracking, b.last_error) == (a.tracking, a.last_error) != ("ok", None)
    assert (a.kernel, b.kernel) == ("python", "native")
    assert elsewhere.homing.accepted == 5
