"""A cell for the console's tests: router, simulator, console and browser as real processes.

Topology (the Docker deployment's): a Zenoh router on a free loopback port; the service
(`tracker-homing serve --mode client`, one per test, files in the test's folder), the
simulator (`tracker-homing sim --mode client`), the console (`tracker-homing console`) and
the test's own session are its clients; headless Chromium shows the console's page. The
test checks the service over Zenoh, never through the page.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import urllib.parse
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson
import zenoh

from support.processes import LoggedProcess
from support.service import ServiceProcess
from support.sessions import Collector, RouterProcess, free_port, get_json, get_json_when_ready

from .browser import Browser

PREFIX = "tracker"
TRACKER = "vive1"
CLI = [sys.executable, "-m", "tracker_homing.cli"]
AVG_SAMPLES = 50  # 0.2 s windows at the simulator's 250 Hz
SIM_SEED = 3
# the points taught (F_c, metres), as the README's worked session
P1, P2, P3 = (0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.2, 0.4, 0.0)
SCREENSHOTS_ENV = "TRACKER_HOMING_SCREENSHOTS"  # `make screenshots` sets it to docs/


def key(name: str, tracker: str = TRACKER) -> str:
    """``tracker/vive1/<name>``."""
    return f"{PREFIX}/{tracker}/{name}"


@dataclass
class Cell:
    """The running processes, the test's Zenoh session and the page."""

    router: RouterProcess
    session: zenoh.Session
    sim: LoggedProcess
    console: LoggedProcess
    url: str
    page: Browser
    homed: Collector
    statuses: Collector

    # --- the service ------------------------------------------------------------------

    def service_process(self, folder: Path, *extra: str) -> ServiceProcess:
        """`serve` as a client of the router (not started)."""
        args = ["--mode", "client", "--connect", self.router.endpoint, "--tracker", TRACKER]
        args += ["--avg-samples", str(AVG_SAMPLES), *extra]
        return ServiceProcess(folder, args, listen=False)

    @contextlib.contextmanager
    def served(self, folder: Path, *extra: str) -> Iterator[ServiceProcess]:
        """A fresh service for one test; the page shows it before the test starts."""
        service = self.service_process(folder, *extra)
        with service:
            self.wait_page_served()
            yield service

    def wait_page_served(self) -> None:
        """The page shows a served tracker with this service's status (no result yet)."""
        self.page.wait_text("connection", "connected to")
        self.page.wait(
            "the page to show the served tracker",
            lambda: (
                "No service" not in self.page.text("state")
                and "Tracking ok" in self.page.text("tracking")
            ),
        )
        self.page.wait_text("results", "No result yet")

    # --- Zenoh ------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The status, queried over Zenoh (one ok reply)."""
        replies = get_json_when_ready(self.session, key("status"))
        oks = [doc for ok, doc in replies if ok]
        assert len(oks) == 1, replies
        doc: dict[str, Any] = oks[0]
        return doc

    def command(self, name: str, timeout_s: float = 20.0) -> tuple[bool, Any]:
        """``get`` on ``cmd/<name>`` from the test's session: (ok, reply)."""
        replies = get_json(self.session, key(f"cmd/{name}"), timeout_s=timeout_s)
        assert len(replies) == 1, replies
        return replies[0]

    def wait_status(self, what: str, predicate: Any, start: int, timeout_s: float = 20.0) -> Any:
        """The first published status from ``start`` (a mark) that ``predicate`` accepts."""
        item = self.statuses.wait_for_match(
            lambda r: bool(predicate(orjson.loads(r.payload))), timeout_s, start=start, what=what
        )
        return orjson.loads(item.payload)

    def goto(self, position: Sequence[float]) -> int:
        """Moves the simulated tracker (F_c, metres); returns once the service has processed a
        sample of the new pose, so that the next window sees only it. Returns that seq."""
        pose = {"position": dict(zip("xyz", map(float, position), strict=True))}
        mark = self.homed.mark()
        replies = get_json_when_ready(self.session, key("sim/goto"), pose)
        assert len(replies) == 1 and replies[0][0], replies
        seq = int(replies[0][1]["seq"])
        self.homed.wait_for_match(
            lambda r: int(orjson.loads(r.payload)["seq"]) >= seq,
            15.0,
            start=mark,
            what=f"a homed pose from seq {seq}",
        )
        return seq

    def teach_over_zenoh(self, position: Sequence[float]) -> dict[str, Any]:
        """Moves there and teaches from the test's session (not through the page)."""
        self.goto(position)
        ok, doc = self.command("teach")
        assert ok, doc
        result: dict[str, Any] = doc
        return result

    def home_over_zenoh(self) -> list[dict[str, Any]]:
        """Teaches P1, P2, P3 from the test's session."""
        return [self.teach_over_zenoh(p) for p in (P1, P2, P3)]

    # --- processes --------------------------------------------------------------------

    @contextlib.contextmanager
    def sim_stopped(self) -> Iterator[None]:
        """The simulator SIGSTOPped (a tracker that stops sending), resumed on exit."""
        os.kill(self.sim.proc.pid, signal.SIGSTOP)
        try:
            yield
        finally:
            os.kill(self.sim.proc.pid, signal.SIGCONT)


def screenshot_folder() -> Path | None:
    """Where `make screenshots` wants the documentation's screenshots (None: not asked)."""
    folder = os.environ.get(SCREENSHOTS_ENV)
    return None if not folder else Path(folder)


def start_sim(router: RouterProcess) -> LoggedProcess:
    """`tracker-homing sim` for vive1 as a client of the router; returns once it publishes."""
    options = ["--tracker", TRACKER, "--mode", "client", "--connect", router.endpoint]
    sim = LoggedProcess([*CLI, "sim", *options, "--seed", str(SIM_SEED)])
    sim.wait_for_log("publishing", 20.0)
    return sim


def served_url(console: LoggedProcess) -> str:
    """The URL the console printed once serving (with its token when it drew one)."""
    match = console.wait_for_match(r"console: serving (\S+)", 30.0)
    return match.group(1)


def start_console(
    router: RouterProcess, *extra: str, port: int | None = None
) -> tuple[LoggedProcess, str]:
    """`tracker-homing console` on a free port; returns it and the URL it printed (with its
    token, as a person copies it) once served."""
    port = port or free_port()
    options = ["--connect", router.endpoint, "--port", str(port), *extra]
    console = LoggedProcess([*CLI, "console", *options])
    return console, served_url(console)


def origin_of(url: str) -> str:
    """``http://host:port`` of a URL."""
    parts = urllib.parse.urlsplit(url)
    return f"{parts.scheme}://{parts.netloc}"
