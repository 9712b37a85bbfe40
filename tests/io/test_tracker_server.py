"""The Zenoh adapter of one tracker (`io/tracker_server.py`) over real sessions on loopback.

Homed poses leave in the order the core made them, whichever thread delivered the raw
sample and whichever thread holds the publishing turn; a pose listener that raises costs
only its own call, never the poses after it. The core numbers samples without a ``seq`` by
the count of accepted samples, under the tracker's lock, so that count is the order the
poses were made in. A queryable wrapped by ``answering`` answers whatever its handler
raises, with the error shape of every command.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from pathlib import Path

import orjson
import pytest
import zenoh

from support.sessions import (
    Collector,
    SessionFactory,
    free_port,
    get_json_when_ready,
    is_matching,
    tcp_endpoint,
    wait_until,
)
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import CancelResult, CommandError, ServiceInfo
from tracker_homing.core.commands import Request
from tracker_homing.core.homing import OutputPose
from tracker_homing.core.samples import Sample
from tracker_homing.core.tracker import TrackerCore
from tracker_homing.io.sessions import answering, reply
from tracker_homing.io.tracker_server import PoseListener, TrackerServer

THREADS = 4
PER_THREAD = 500


class Sessions:
    """The server's session (listening) and a peer connected to it (the subscriber side)."""

    def __init__(self, zsession: SessionFactory) -> None:
        endpoint = tcp_endpoint(free_port())
        self.server = zsession("peer", listen=[endpoint])
        self.peer = zsession("peer", connect=[endpoint])


@pytest.fixture
def sessions(zsession: SessionFactory) -> Sessions:
    return Sessions(zsession)


def _server(
    session: zenoh.Session, folder: Path, listener: PoseListener | None = None
) -> TrackerServer:
    info = ServiceInfo(zid="test", host="test", pid=1, started_at=datetime.now(timezone.utc))
    core = TrackerCore(
        "tracker",
        "vive1",
        HomingParams(),
        loss_timeout_s=60.0,
        calibration_path=str(folder / "vive1.json"),
        service=info,
        version="test",
    )
    server = TrackerServer(
        core,
        folder / "vive1.json",
        max_payload_bytes=65_536,
        homed_congestion=zenoh.CongestionControl.BLOCK,
        pose_listener=listener,
    )
    server.start(session)
    return server


@pytest.fixture
def homed(sessions: Sessions) -> Iterator[Collector]:
    with Collector(sessions.peer, "tracker/vive1/homed") as collector:
        yield collector


def _wait_matched(session: zenoh.Session) -> None:
    """Until the peer's subscriber is known to the server's session (a publisher sees it)."""
    publisher = session.declare_publisher("tracker/vive1/homed")
    try:
        wait_until(lambda: is_matching(publisher), 10.0, what="the peer's subscriber")
    finally:
        publisher.undeclare()


def _sample(i: int) -> Sample:
    return Sample((0.001 * i, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), stamp=float(i + 1))


def test_poses_leave_in_the_order_they_were_made(
    sessions: Sessions, homed: Collector, tmp_path: Path
) -> None:
    _wait_matched(sessions.server)
    server = _server(sessions.server, tmp_path)
    start = threading.Barrier(THREADS)

    def feed() -> None:
        start.wait(10.0)
        for i in range(PER_THREAD):
            server.ingest(_sample(i))

    threads = [threading.Thread(target=feed) for _ in range(THREADS)]
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(30.0)
        received = homed.wait_for(THREADS * PER_THREAD, timeout_s=30.0)
    finally:
        server.close()
    assert [item.json()["seq"] for item in received] == list(range(1, THREADS * PER_THREAD + 1))


class FailsOnce:
    """A pose listener whose first call raises; it records every pose it was given."""

    def __init__(self) -> None:
        self.seqs: list[int] = []

    def on_pose(self, tracker: str, pose: OutputPose, homed: bool) -> None:
        self.seqs.append(pose.seq)
        if len(self.seqs) == 1:
            raise RuntimeError("listener bug")


def test_a_failing_listener_costs_only_its_own_call(
    sessions: Sessions, homed: Collector, tmp_path: Path
) -> None:
    _wait_matched(sessions.server)
    listener = FailsOnce()
    server = _server(sessions.server, tmp_path, listener)
    try:
        with pytest.raises(RuntimeError, match="listener bug"):
            server.ingest(_sample(0))  # the raw callback counts and logs what this raises
        for i in range(1, 10):
            server.ingest(_sample(i))
        received = homed.wait_for(10, timeout_s=10.0)
    finally:
        server.close()
    assert [item.json()["seq"] for item in received] == list(range(1, 11))
    assert listener.seqs == list(range(1, 11))


def _raises(exc: Exception) -> Callable[[zenoh.Query], None]:
    def handler(query: zenoh.Query) -> None:
        raise exc

    return handler


@pytest.mark.parametrize(
    ("raised", "code", "message"),
    [
        (ValueError("no such pose"), "bad_request", "no such pose"),
        (KeyError("bug"), "internal", "internal error: KeyError: 'bug'"),
    ],
    ids=["refusal", "bug"],
)
def test_answering_replies_whatever_the_handler_raises(
    sessions: Sessions, raised: Exception, code: str, message: str
) -> None:
    handler = answering(
        _raises(raised), tracker="vive1", command="sim goto", refusals=(ValueError,)
    )
    queryable = sessions.server.declare_queryable("tracker/vive1/sim/goto", handler)
    try:
        [(ok, doc)] = get_json_when_ready(sessions.peer, "tracker/vive1/sim/goto")
    finally:
        queryable.undeclare()
    assert not ok
    error = CommandError.model_validate(doc)
    assert (error.tracker, error.command, error.error, error.message) == (
        "vive1",
        "sim goto",
        code,
        message,
    )


def test_statuses_leave_in_the_order_they_were_built(sessions: Sessions, tmp_path: Path) -> None:
    """Commands from several threads each change the status (a new last result); the statuses
    published must arrive numbered in increasing order, none older after a newer one."""
    server = _server(sessions.server, tmp_path)
    per_thread = 150
    start = threading.Barrier(THREADS)

    def cancel() -> None:
        start.wait(10.0)
        for _ in range(per_thread):
            server.command(Request("cancel"), None)

    with Collector(sessions.peer, "tracker/vive1/status") as statuses:
        publisher = sessions.server.declare_publisher("tracker/vive1/status")
        try:
            wait_until(lambda: is_matching(publisher), 10.0, what="the status subscriber")
        finally:
            publisher.undeclare()
        threads = [threading.Thread(target=cancel) for _ in range(THREADS)]
        try:
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(30.0)
            # The last status published is numbered one below the one a query builds now.
            last = orjson.loads(server.status())["status_seq"] - 1
            statuses.wait_for_match(
                lambda item: item.json()["status_seq"] == last, 30.0, what="the last status"
            )
            seqs = [item.json()["status_seq"] for item in statuses.items()]
        finally:
            server.close()
    assert len(seqs) >= THREADS * per_thread // 2  # DROP may lose some; never reorder them
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_a_result_that_cannot_be_encoded_is_answered_internal(sessions: Sessions) -> None:
    """The reply to a query is never silence: a result whose fields cannot be serialised
    (built here without validation) goes out as an ``internal`` error, at once."""
    valid = CancelResult(
        ok=True,
        command="cancel",
        message="nothing to cancel",
        cancelled=None,
        home_done=False,
        zero_done=False,
        teach_point_order=0,
    )
    broken = valid.model_copy(update={"cancelled": object()})  # model_copy does not validate

    def handler(query: zenoh.Query) -> None:
        reply(query, "vive1", broken)

    queryable = sessions.server.declare_queryable("tracker/vive1/cmd/cancel", handler)
    try:
        [(ok, doc)] = get_json_when_ready(sessions.peer, "tracker/vive1/cmd/cancel")
    finally:
        queryable.undeclare()
    error = CommandError.model_validate(doc)
    assert not ok and (error.tracker, error.command, error.error) == ("vive1", "cancel", "internal")
    assert error.message.startswith("the reply could not be encoded")
