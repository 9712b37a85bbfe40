"""Zero, Reset (with its confirmation) and Load through the page, checked over Zenoh."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import orjson

from .cell import Cell


def _resets(cell: Cell, start: int) -> set[str]:
    """The times of the resets recorded in the statuses published from ``start``."""
    items = cell.statuses.items()
    docs = [
        orjson.loads(r.payload) for r in items[max(0, len(items) - (cell.statuses.count - start)) :]
    ]
    return {
        d["last_result"]["at"]
        for d in docs
        if d["last_result"] is not None and d["last_result"]["command"] == "reset"
    }


def test_zero_reset_with_its_confirmation_and_load(cell: Cell, tmp_path: Path) -> None:
    page = cell.page
    with cell.served(tmp_path):
        cell.home_over_zenoh()
        page.wait_text("state", "Homing done")
        cell.goto((0.1, 0.1, 0.05))

        mark = cell.statuses.mark()
        page.click("Zero")
        zeroed = cell.wait_status("zero done", lambda d: d["zero_done"], mark)
        assert zeroed["home_done"] and zeroed["last_result"]["command"] == "zero", zeroed
        page.wait_text("flags", "Zero done ✓")
        page.wait_text("results", zeroed["last_result"]["message"])
        page.wait_text("numbers", "Output (zeroed)")

        mark = cell.statuses.mark()
        page.click("Reset")
        page.wait_text("confirm-reset", "Forget the homing and the zero of vive1")
        page.click("No, keep it")
        page.wait("the confirmation to close", lambda: not page.text("confirm-reset"))
        page.click("Reset")
        page.click("Yes, reset")
        reset = cell.wait_status("reset", lambda d: not d["home_done"], mark)
        assert reset["zero_done"] is False and reset["teach_point_order"] == 0, reset
        assert len(_resets(cell, mark)) == 1, "'No, keep it' reset the tracker"
        page.wait_text("state", "Move the tracker to P1")
        page.wait_text("flags", "Home done ✗")

        mark = cell.statuses.mark()
        page.click("Load")
        loaded: dict[str, Any] = cell.wait_status("loaded", lambda d: d["home_done"], mark)
        assert loaded["zero_done"] and loaded["last_result"]["command"] == "load", loaded
        page.wait_text("state", "Homing done")
        page.wait_text("flags", "Zero done ✓")
