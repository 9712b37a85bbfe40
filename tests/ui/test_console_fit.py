"""The console's Fit button fits the frame to points taught at known positions (§10)."""

from __future__ import annotations

from pathlib import Path

from support.sessions import get_json

from .cell import Cell, key


def test_fit_fits_the_points_taught_over_zenoh(cell: Cell, tmp_path: Path) -> None:
    page = cell.page
    with cell.served(tmp_path):
        for at in ((0.0, 0.0, 0.0), (0.4, 0.0, 0.0), (0.1, 0.3, 0.0)):
            cell.goto(at)
            selector = key("cmd/teach") + "?at=" + ",".join(str(v) for v in at)
            ((ok, doc),) = get_json(cell.session, selector, timeout_s=20.0)
            assert ok and doc["fit_point"] >= 1, doc
        mark = cell.statuses.mark()
        page.click("Fit")
        fitted = cell.wait_status("fitted", lambda d: d["home_done"], mark)
        assert fitted["last_result"]["command"] == "fit", fitted
        page.wait_text("results", "frame fitted to 3 points")
        page.wait_text("state", "Homing done")
