"""The page says what went wrong and recovers without a reload: service, tracker, router."""

from __future__ import annotations

import time
from pathlib import Path

from .cell import Cell

MARK_JS = "window.__consoleNotReloaded = 42;"
MARKED_JS = "return window.__consoleNotReloaded === 42;"
LOSS_S = 2.0  # the page shows a loss within this long (issue 14)


def test_killed_service_shows_within_2_s_and_recovers(cell: Cell, tmp_path: Path) -> None:
    page = cell.page
    service = cell.service_process(tmp_path)
    try:
        service.start()
        cell.wait_page_served()
        cell.home_over_zenoh()
        page.wait_text("state", "Homing done")
        page.driver.execute_script(MARK_JS)
        service.kill()
        killed = time.monotonic()
        page.wait_text("state", "No service is serving vive1", timeout_s=LOSS_S)
        print(f"the page showed the killed service after {time.monotonic() - killed:.2f} s")
        assert "Tracking: unknown" in page.text("tracking")
        for label in ("Teach P1", "Zero", "Load", "Reset", "Verify P1"):
            page.wait_enabled(label, False)
        service.start()  # loads the calibration file it saved
        started = time.monotonic()
        page.wait_text("state", "Homing done")
        page.wait_text("tracking", "Tracking ok")
        print(f"the page showed the restarted service {time.monotonic() - started:.2f} s later")
        page.wait_enabled("Teach P1", True)
        assert page.driver.execute_script(MARKED_JS), "the page was reloaded"
    finally:
        service.stop()


def test_lost_tracker_shows_and_recovers(cell: Cell, tmp_path: Path) -> None:
    page = cell.page
    with cell.served(tmp_path):
        page.driver.execute_script(MARK_JS)
        mark = cell.statuses.mark()
        with cell.sim_stopped():
            cell.wait_status("tracking lost", lambda d: d["tracking"] == "lost", mark)
            page.wait_text("tracking", "Tracking LOST")
            page.wait_text("state", "Tracking lost")
        page.wait_text("tracking", "Tracking ok")
        page.wait_text("state", "Move the tracker to P1")
        assert page.driver.execute_script(MARKED_JS), "the page was reloaded"


def test_router_restart_shows_and_recovers(cell: Cell, tmp_path: Path) -> None:
    page = cell.page
    with cell.served(tmp_path):
        cell.home_over_zenoh()
        page.wait_text("state", "Homing done")
        page.driver.execute_script(MARK_JS)
        cell.router.kill()
        killed = time.monotonic()
        page.wait_text("connection", "NO connection", timeout_s=LOSS_S)
        print(f"the page showed the router's loss after {time.monotonic() - killed:.2f} s")
        page.wait_text("state", "No service is serving vive1")
        cell.router.start()
        page.wait_text("connection", "connected to")
        page.wait_text("state", "Homing done")
        page.wait_text("tracking", "Tracking ok")
        print(f"the page recovered {time.monotonic() - killed:.2f} s after the router's loss")
        assert page.driver.execute_script(MARKED_JS), "the page was reloaded"
