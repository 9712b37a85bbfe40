"""The console under the secure deployment: an operator's credentials teach, a viewer's do not.

The committed secure configs (deploy/zenoh/secure) on a real router: the service with the
service's credentials, the simulator with a feed's, one console with an operator's and one
with a viewer's, each checked over Zenoh.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from support.deploy import SECURE_DIR, open_role, router, secure_router_overrides
from support.processes import LoggedProcess
from support.service import ServiceProcess
from support.sessions import free_port, get_json_when_ready

from .browser import Browser
from .cell import CLI, TRACKER, key, served_url

AVG_TIMEOUT_S = 1.0  # a denied command waits for its reply this long + the console's margin


def _console(role: str, endpoint: str) -> tuple[LoggedProcess, str]:
    port = free_port()
    config = str(SECURE_DIR / f"{role}.json5")
    console = LoggedProcess(
        [*CLI, "console", "--zenoh-config", config, "--connect", endpoint, "--port", str(port)]
    )
    return console, served_url(console)  # with the console's token: the page controls


def _status(session: Any) -> dict[str, Any]:
    replies = get_json_when_ready(session, key("status"))
    assert len(replies) == 1 and replies[0][0], replies
    doc: dict[str, Any] = replies[0][1]
    return doc


def test_operator_credentials_teach_and_a_viewers_do_not(tmp_path: Path) -> None:
    with router(SECURE_DIR / "router.json5", secure_router_overrides()) as secure:
        service_args = ["--zenoh-config", str(SECURE_DIR / "service.json5")]
        service_args += ["--connect", secure.endpoint, "--tracker", TRACKER]
        service_args += ["--avg-samples", "50", "--avg-timeout-s", str(AVG_TIMEOUT_S)]
        feed = ["--zenoh-config", str(SECURE_DIR / "feed.json5"), "--connect", secure.endpoint]
        sim = LoggedProcess([*CLI, "sim", "--tracker", TRACKER, "--mode", "client", *feed])
        operator, operator_url = _console("operator", secure.endpoint)
        viewer, viewer_url = _console("viewer", secure.endpoint)
        try:
            with (
                ServiceProcess(tmp_path, service_args, listen=False),
                open_role("operator", secure.endpoint) as session,
                Browser() as page,
            ):
                goto = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}}
                assert get_json_when_ready(session, key("sim/goto"), goto)[0][0]
                page.open(operator_url)
                page.wait_text("state", "Move the tracker to P1")
                page.click("Teach P1")
                page.wait_text("results", "P1 stored")
                assert _status(session)["teach_point_order"] == 1

                page.open(viewer_url)  # sees the tracker and its state, cannot command it
                page.wait_text("state", "Move the tracker to P2")
                page.click("Teach P2")
                page.wait_text("results", "no reply within")
                assert _status(session)["teach_point_order"] == 1
                assert _status(session)["last_error"] is None
        finally:
            for process in (operator, viewer, sim):
                process.stop()
