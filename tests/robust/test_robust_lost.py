"""A tracker that stops publishing: ``status`` turns ``lost`` and no stale pose follows.

Two trackers stream at 200 Hz into one service (``--loss-timeout-s 0.3``). vive1 stops:
its status is published as ``lost`` after the loss timeout while vive2 stays ``ok``; the
homed poses of vive1 are exactly one per raw sample sent (seq 0 … N, in order) and none
arrives after the last one, checked while vive2's stream keeps flowing (0.5 s of its
poses as the clock). Positive control: vive1 resumes, its poses come again from seq N+1
and its status is ``ok`` with ``lost_count`` 1 and the gap in ``last_gap_s``.
"""

from __future__ import annotations

from pathlib import Path

from support.robust import PoseChecker, RawStreamer, status
from support.service import ServiceProcess
from support.sessions import Collector, get_json_when_ready, open_session

LOSS_TIMEOUT_S = 0.3
RATE_HZ = 200.0


def _tracking(collector: Collector, state: str, start: int, timeout_s: float = 5.0) -> None:
    collector.wait_for_match(
        lambda r: r.json()["tracking"] == state, timeout_s, start=start, what=f"tracking {state}"
    )


def test_lost_tracker_stops_publishing_and_recovers(tmp_path: Path) -> None:
    args = ["--tracker", "vive1", "--tracker", "vive2", "--loss-timeout-s", str(LOSS_TIMEOUT_S)]
    with (
        ServiceProcess(tmp_path, args) as service,
        open_session("client", connect=[service.endpoint]) as session,
        Collector(session, "tracker/vive1/status") as status1,
    ):
        get_json_when_ready(session, "tracker/vive1/status")
        checker = PoseChecker(session, "tracker/*/homed", keep_seqs=True)
        one = RawStreamer(session, "vive1", rate_hz=RATE_HZ)
        two = RawStreamer(session, "vive2", rate_hz=RATE_HZ)
        try:
            one.set_pose((0.1, 0.2, 0.3))
            two.set_pose((-0.1, 0.0, 0.4))
            one.resume()
            two.resume()
            checker.wait_count(20, "vive1")
            checker.wait_count(20, "vive2")
            _tracking(status1, "ok", 0)

            mark = status1.mark()
            sent = one.pause()  # vive1 stops: seqs 0 … sent-1 were published
            _tracking(status1, "lost", mark)
            doc = status(session, "vive1")
            assert doc["tracking"] == "lost" and doc["lost_count"] == 1, doc
            assert doc["last_sample_age_s"] > LOSS_TIMEOUT_S, doc
            assert status(session, "vive2")["tracking"] == "ok"
            checker.wait_count(sent, "vive1")
            # vive2's stream is the clock: 0.5 s more of its poses, and still nothing of vive1.
            checker.wait_count(checker.count("vive2") + int(RATE_HZ / 2), "vive2")
            assert checker.seqs("vive1") == list(range(sent)), "a stale or repeated pose"
            assert status(session, "vive1")["tracking"] == "lost"

            mark = status1.mark()
            one.resume()  # positive control
            checker.wait_seq(sent, "vive1")
            _tracking(status1, "ok", mark)
            doc = status(session, "vive1")
            assert doc["tracking"] == "ok" and doc["lost_count"] == 1, doc
            assert doc["last_gap_s"] > LOSS_TIMEOUT_S, doc
            resumed = one.pause()
            checker.wait_count(resumed, "vive1")
            assert checker.seqs("vive1") == list(range(resumed))
            checker.assert_all_sound()
            assert status(session, "vive2")["lost_count"] == 0
        finally:
            one.close()
            two.close()
            checker.close()
