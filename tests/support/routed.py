"""The router kill/restart cycle of the robustness suite (``test_robust_router.py``, soak)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import zenoh

from .robust import PoseChecker, RawStreamer, status
from .service import ServiceProcess
from .sessions import RouterProcess, get_json, get_json_when_ready, open_session, wait_until

RESUME_DEADLINE_S = 5.0
"""The service must publish again within this long of the router's return."""


@dataclass
class RouterFigures:
    """What the router cycles showed."""

    cycles: int = 0
    down_s: list[float] = field(default_factory=list)
    """Router down (kill to ready again) per cycle [s]."""
    resume_s: list[float] = field(default_factory=list)
    """Router ready to the first homed pose of a sample sent after it [s]."""
    gaps_s: list[float] = field(default_factory=list)
    """``last_gap_s`` the service reported per cycle [s]."""
    outage_s: list[float] = field(default_factory=list)
    """Router kill to the first homed pose of a sample sent after its return [s]."""


def router_service(folder: Any, router: RouterProcess, loss_timeout_s: float) -> ServiceProcess:
    """The service in client mode on ``router`` (no listen endpoint of its own)."""
    args = ["--mode", "client", "--connect", router.endpoint]
    return ServiceProcess(folder, [*args, "--loss-timeout-s", str(loss_timeout_s)], listen=False)


@dataclass
class RoutedStream:
    """A client-mode service behind ``router``, fed at 1 kHz and watched by a pose checker."""

    service: ServiceProcess
    session: zenoh.Session
    streamer: RawStreamer
    checker: PoseChecker


@contextmanager
def routed_stream(folder: Any, router: RouterProcess) -> Iterator[RoutedStream]:
    """Starts the service on ``router`` and a 1 kHz raw stream; yields once poses flow."""
    with (
        router_service(folder, router, loss_timeout_s=0.3) as service,
        open_session("client", connect=[router.endpoint]) as session,
    ):
        get_json_when_ready(session, "tracker/vive1/status")
        checker = PoseChecker(session, "tracker/vive1/homed", keep_seqs=True)
        streamer = RawStreamer(session, rate_hz=1000.0)
        try:
            streamer.set_pose((0.1, 0.2, 0.3))
            streamer.resume()
            checker.wait_count(100, timeout_s=10.0)
            yield RoutedStream(service, session, streamer, checker)
        finally:
            streamer.close()
            checker.close()


def router_cycle(
    router: RouterProcess,
    service: ServiceProcess,
    session: Any,
    streamer: RawStreamer,
    checker: PoseChecker,
    figures: RouterFigures,
) -> dict[str, Any]:
    """SIGKILL the router under the stream, wait until the service logged the loss, start the
    router again on the same port, then require a homed pose of a sample sent after the
    router's return within RESUME_DEADLINE_S, and a status that shows the gap."""
    before = status(session)
    assert before["tracking"] == "ok", before
    mark = service.log_mark()
    killed = time.monotonic()
    router.kill()
    service.wait_for_log("tracking lost", 10.0, start=mark)  # the service saw the gap
    router.start()
    ready = time.monotonic()
    first_after = streamer.sent  # samples from here on were sent after the router is back
    deadline = ready + RESUME_DEADLINE_S
    checker.wait_seq_at_least(first_after, "vive1", max(0.0, deadline - time.monotonic()))
    resumed = time.monotonic()
    service.wait_for_log("tracking regained", 10.0, start=mark)
    after = wait_until(
        lambda: next((doc for ok, doc in get_json(session, "tracker/vive1/status") if ok), None),
        10.0,
        0.01,
        "a status reply after the router's return",
    )
    assert isinstance(after, dict)
    assert after["tracking"] == "ok", after
    assert after["lost_count"] == before["lost_count"] + 1, (before, after)
    assert after["last_lost_at"] is not None and after["last_lost_at"] != before["last_lost_at"]
    gap = after["last_gap_s"]
    assert gap is not None and gap > after["loss_timeout_s"], after
    assert gap < resumed - killed + 1.0, (gap, resumed - killed)
    assert after["last_sample_age_s"] < gap, after
    figures.cycles += 1
    figures.down_s.append(ready - killed)
    figures.resume_s.append(resumed - ready)
    figures.gaps_s.append(gap)
    figures.outage_s.append(resumed - killed)
    checker.assert_all_sound()
    return dict(after)
