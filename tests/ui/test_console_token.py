"""The console's token as a person uses it, in headless Chromium: the printed URL teaches; the
URL without the token shows the tracker and offers no control (SPEC 11)."""

from __future__ import annotations

from pathlib import Path

from selenium.webdriver.common.by import By

from .browser import Browser
from .cell import P1, Cell, origin_of

CONTROLS = (
    "Teach P1",
    "Teach P2",
    "Zero",
    "Cancel",
    "Load",
    "Fit",
    "Reset",
    "Pivot",
    "Verify P1",
)


def _buttons(page: Browser) -> list[str]:
    """The labels of the buttons the page shows."""
    return [b.text.strip() for b in page.driver.find_elements(By.TAG_NAME, "button")]


def test_the_printed_url_teaches_and_the_bare_url_only_reads(cell: Cell, tmp_path: Path) -> None:
    assert "?token=" in cell.url  # as the console printed it
    with cell.served(tmp_path):
        with Browser() as person:
            person.open(cell.url)
            assert "token" not in person.driver.current_url  # it leaves the address bar
            person.wait_text("state", "Move the tracker to P1")
            assert person.text("access") == ""
            cell.goto(P1)
            mark = cell.statuses.mark()
            person.click("Teach P1")
            cell.wait_status("P1 stored", lambda d: d["teach_point_order"] == 1, mark)
            person.wait_text("results", "P1 stored", timeout_s=60.0)  # a busy machine: slow
        with Browser() as visitor:
            visitor.open(origin_of(cell.url) + "/")  # the same page, without the token
            visitor.wait_text("access", "Read-only page")
            visitor.wait_text("state", "Move the tracker to P2")  # it sees the state
            visitor.wait_text("flags", "P1 ✓")
            visitor.wait_text("numbers", "raw, in F_b")  # and the live pose
            visitor.wait_text("results", "P1 stored")
            shown = _buttons(visitor)
            assert not [label for label in CONTROLS if label in shown], shown
        assert cell.status()["teach_point_order"] == 1
