"""Teaching through the page: three clicks home the tracker (checked over Zenoh)."""

from __future__ import annotations

import math
import re
from pathlib import Path

from .cell import P1, P2, P3, Cell, screenshot_folder


def test_teach_three_times_homes_the_tracker(cell: Cell, tmp_path: Path) -> None:
    page = cell.page
    with cell.served(tmp_path):
        page.wait_text("state", "Move the tracker to P1, the origin of the frame")
        for n, point in ((1, P1), (2, P2), (3, P3)):
            cell.goto(point)
            mark = cell.statuses.mark()
            page.click(f"Teach P{n}")
            status = cell.wait_status(
                f"P{n} stored", lambda d, n=n: d["teach_point_order"] == n, mark
            )
            if n < 3:
                page.wait_text("state", f"press Teach P{n + 1}")
        assert status["home_done"] is True and status["frame"] == "homed"
        result = cell.status()["last_result"]
        assert result["command"] == "teach" and result["point"] == 3
        quality = result["quality"]
        shown = page.wait_text("results", "homing done")
        # the quality figures, as the service computed them (mm, one decimal)
        assert f"|P1P2| {quality['p1_p2_m'] * 1000:.1f} mm" in shown, shown
        assert f"|P1P3| {quality['p1_p3_m'] * 1000:.1f} mm" in shown, shown
        assert f"angle {quality['angle_deg']:.1f}°" in shown, shown
        page.wait_text("state", "Homing done")
        page.wait_text("flags", "Home done ✓")
        # the live numbers are in F_c: the tracker at a probe point reads it (noise 0.3 mm)
        probe = (0.3, 0.2, 0.1)
        cell.goto(probe)
        page.wait(
            "the live numbers to show the probe point in F_c",
            lambda: (
                "in F_c" in (text := page.text("numbers"))
                and all(
                    abs(got - want * 1000.0) < 3.0
                    for got, want in zip(_position_mm(text), probe, strict=True)
                )
            ),
        )
        # live: the numbers follow the sensor's noise (the rate is a figure: the browser draws)
        rate = page.changes_per_second("numbers", 3.0)
        print(f"live numbers: {rate:.1f} updates per second in the page (sent at 20 Hz)")
        assert rate > 1.0, "the live numbers do not change"
        _document(cell, tmp_path)


def test_a_too_close_p2_shows_the_refusal(cell: Cell, tmp_path: Path) -> None:
    page = cell.page
    with cell.served(tmp_path):
        cell.goto(P1)
        mark = cell.statuses.mark()
        page.click("Teach P1")
        cell.wait_status("P1 stored", lambda d: d["teach_point_order"] == 1, mark)
        cell.goto((0.005, 0.0, 0.0))  # 5 mm from P1: too close
        mark = cell.statuses.mark()
        page.click("Teach P2")
        status = cell.wait_status("the refusal", lambda d: d["last_error"] is not None, mark)
        error = status["last_error"]
        assert error["error"] == "too_close" and status["teach_point_order"] == 1, status
        page.wait_text("results", error["message"])
        page.wait_text("state", "press Teach P2")  # the same point is taught again


def _position_mm(numbers: str) -> tuple[float, float, float]:
    """x, y, z [mm] of the numbers block (NaN when it shows none)."""
    match = re.search(r"x\s+(-?[\d.]+)\s+y\s+(-?[\d.]+)\s+z\s+(-?[\d.]+) mm", numbers)
    if match is None:
        return math.nan, math.nan, math.nan
    x, y, z = (float(v) for v in match.groups())
    return x, y, z


def _document(cell: Cell, tmp_path: Path) -> None:
    """The screenshot of a homed tracker (moved along an arc for its trail): in the test's
    folder, and in docs/ when asked."""
    cell.page.dismiss_notifications()
    for step in range(12):
        angle = math.radians(90.0 * step / 11)
        cell.goto((0.2 + 0.15 * math.cos(angle), 0.05 + 0.15 * math.sin(angle), 0.05))
    folder = screenshot_folder() or tmp_path
    cell.page.screenshot(folder / "console.png")
