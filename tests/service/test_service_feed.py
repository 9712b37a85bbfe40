"""Two feeds of one tracker are noticed, counted and reported; one feed that restarts is not
(contract §5). Real publishers, each on its own Zenoh session, and the service as a process.

Two feeds 3.6 m apart on ``tracker/vive1/raw`` make the homed pose alternate between two
frames while every sample is valid on its own: only their order tells (``seq`` going back,
``stamp`` going back, or a second sender where Zenoh says who sent a sample).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import orjson
import pytest
import zenoh

from support.service import ServiceProcess
from support.sessions import Collector, get_json, is_matching, open_session, wait_until
from tracker_homing.core.feed_watch import DUPLICATE_WINDOW_S

RAW = "tracker/vive1/raw"
RATE_HZ = 200.0


class Feeder:
    """One publisher of vive1's raw samples on its own session: ``seq`` from ``first_seq``
    and ``stamp`` its send time, or neither (``numbered=False``)."""

    def __init__(
        self,
        session: zenoh.Session,
        x_m: float,
        *,
        first_seq: int = 0,
        numbered: bool = True,
    ) -> None:
        self.sent = 0
        self._x, self._seq, self._numbered = x_m, first_seq, numbered
        self._stop = threading.Event()
        self._publisher = session.declare_publisher(RAW)
        wait_until(lambda: is_matching(self._publisher) or None, 10.0, 0.05, "the service")
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            doc: dict[str, Any] = {
                "position": {"x": self._x, "y": 0.2, "z": 0.3},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            }
            if self._numbered:
                doc |= {"stamp": time.time(), "seq": self._seq}
            self._publisher.put(orjson.dumps(doc))
            self._seq += 1
            self.sent += 1
            self._stop.wait(1.0 / RATE_HZ)  # pacing the feed

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._publisher.undeclare()


@contextmanager
def feeding(endpoint: str, x_m: float, **kwargs: Any) -> Iterator[Feeder]:
    """A :class:`Feeder` on a session of its own (``timestamped``: Zenoh stamps its samples
    with the session's id); stopped and closed at the end."""
    timestamped = kwargs.pop("timestamped", False)
    extra = {"timestamping/enabled": True} if timestamped else None
    with open_session("client", connect=[endpoint], extra=extra) as session:
        feeder = Feeder(session, x_m, **kwargs)
        try:
            yield feeder
        finally:
            feeder.stop()


def status(session: zenoh.Session) -> dict[str, Any]:
    [(ok, doc)] = get_json(session, "tracker/vive1/status", timeout_s=10.0)
    assert ok, doc
    return dict(doc)


@pytest.fixture
def service(tmp_path: Path) -> Iterator[ServiceProcess]:
    with ServiceProcess(tmp_path) as service:
        yield service


@pytest.mark.parametrize("numbered", [True, False], ids=["by seq and stamp", "by sender"])
def test_two_feeds_on_one_tracker_are_a_duplicate_feed(
    service: ServiceProcess, numbered: bool
) -> None:
    """Both counting from 0 with wall-clock stamps; or neither numbered, told apart by the
    ids Zenoh stamps their samples with. The duplicate ends once one of them stops."""
    with ExitStack() as stack:
        session = stack.enter_context(open_session("client", connect=[service.endpoint]))
        published = stack.enter_context(Collector(session, "tracker/vive1/status"))
        kwargs = {"numbered": numbered, "timestamped": not numbered}
        stack.enter_context(feeding(service.endpoint, 0.1, **kwargs))
        with feeding(service.endpoint, 3.7, **kwargs):
            wait_until(lambda: status(session)["duplicate_feed"] or None, 15.0, 0.1, "a duplicate")
            during = status(session)
            positions = {round(d["position"]["x"], 1) for d in _homed(session, 40)}
        ended_by = time.monotonic() + DUPLICATE_WINDOW_S + 10.0
        wait_until(
            lambda: not status(session)["duplicate_feed"] or None,
            ended_by - time.monotonic(),
            0.1,
            "the duplicate to end",
        )
        after = status(session)
    assert positions == {0.1, 3.7}  # what the consumers of homed saw: two frames
    assert during["last_error"]["error"] == "duplicate_feed"
    assert during["last_error"]["command"] == "raw"
    assert "two feeds publish tracker/vive1/raw" in during["last_error"]["message"]
    assert during["samples"]["duplicate_feeds"] == 1 and during["samples"]["out_of_order"] >= 2
    assert during["samples"]["rejected"] == 0  # every sample valid on its own
    assert after["samples"]["duplicate_feeds"] == 1 and not after["duplicate_feed"]
    flags = [item.json()["duplicate_feed"] for item in published.items()]
    assert True in flags and flags[-1] is False  # both changes were published on status
    assert any("duplicate_feed" in line for line in service.lines)


def _homed(session: zenoh.Session, count: int) -> list[dict[str, Any]]:
    with Collector(session, "tracker/vive1/homed") as homed:
        return [item.json() for item in homed.wait_for(count)]


def test_one_feed_that_restarts_is_not_a_duplicate(service: ServiceProcess) -> None:
    """A feeder restarted (a new session, seq from 0 again) a moment after it stopped: one
    out-of-order sample, no duplicate_feed, nothing in last_error."""
    with open_session("client", connect=[service.endpoint]) as session:
        with feeding(service.endpoint, 0.1, first_seq=0) as first:
            wait_until(lambda: first.sent >= 300 or None, 15.0, 0.05, "the first run")
        with feeding(service.endpoint, 0.1, first_seq=0) as second:
            wait_until(lambda: second.sent >= 300 or None, 15.0, 0.05, "the second run")
            wait_until(
                lambda: status(session)["samples"]["accepted"] >= 600 or None,
                15.0,
                0.05,
                "both runs accepted",
            )
            doc = status(session)
    assert doc["samples"]["out_of_order"] == 1
    assert doc["samples"]["duplicate_feeds"] == 0 and not doc["duplicate_feed"]
    assert doc["last_error"] is None
