"""The router killed and restarted under a 1 kHz stream: the client-mode service resumes.

The service and the test's sessions are Zenoh clients of one router (a separate process,
SIGKILLed and started again on the same port). The service must publish homed poses of
samples sent after the router's return within 5 s of it being ready, on its own (no
restart, no command), and its ``status`` must show the gap: ``lost_count`` up by one,
``last_lost_at`` set, ``last_gap_s`` longer than the loss timeout and ``tracking`` ok.
"""

from __future__ import annotations

from pathlib import Path

from support.robust import status
from support.routed import RESUME_DEADLINE_S, RouterFigures, routed_stream, router_cycle
from support.sessions import RouterProcess

CYCLES = 2


def test_service_resumes_after_router_restart(router: RouterProcess, tmp_path: Path) -> None:
    figures = RouterFigures()
    with routed_stream(tmp_path, router) as run:
        assert status(run.session)["tracking"] == "ok"
        for _ in range(CYCLES):
            router_cycle(router, run.service, run.session, run.streamer, run.checker, figures)
        assert run.service.proc is not None and run.service.proc.poll() is None
    assert figures.cycles == CYCLES
    assert max(figures.resume_s) <= RESUME_DEADLINE_S
    print(
        "\nrouter restarts: down "
        + ", ".join(f"{s:.2f}" for s in figures.down_s)
        + " s; service publishing again "
        + ", ".join(f"{s:.2f}" for s in figures.resume_s)
        + " s after the router was ready ("
        + ", ".join(f"{s:.2f}" for s in figures.outage_s)
        + " s after the kill); reported gaps "
        + ", ".join(f"{s:.2f}" for s in figures.gaps_s)
        + " s"
    )
