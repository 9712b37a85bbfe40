"""Cancel during an averaging and Verify P1/P2/P3 through the page, checked over Zenoh.

They need the service's ``cmd/cancel`` and ``cmd/verify`` (SPEC 4, 5 and 9).
"""

from __future__ import annotations

import re
from pathlib import Path

from .browser import Browser
from .cell import P1, P2, P3, Cell

LONG = ["--avg-samples", "5000", "--avg-timeout-s", "120"]  # a 20 s window at 250 Hz


def test_cancel_ends_the_averaging(cell: Cell, tmp_path: Path) -> None:
    page = cell.page
    with cell.served(tmp_path, *LONG):
        cell.goto(P1)
        page.wait_enabled("Cancel", False)  # nothing to cancel yet
        mark = cell.statuses.mark()
        page.click("Teach P1")
        pending = cell.wait_status("the averaging", lambda d: d["pending"] is not None, mark)
        assert pending["pending"]["command"] == "teach" and pending["pending"]["target"] == 5000
        page.wait_text("progress", "of 5000 samples")
        page.wait(  # the bar moves while samples come in
            "samples collected",
            lambda: "teach P1: 0 of" not in page.text("progress") and page.text("progress"),
        )
        mark = cell.statuses.mark()
        page.click("Cancel")
        ended = cell.wait_status("the end of the averaging", lambda d: d["pending"] is None, mark)
        assert ended["last_error"] is not None, ended
        assert ended["last_error"]["error"] == "cancelled", ended
        assert ended["teach_point_order"] == 0 and not ended["home_done"], ended
        page.wait_text("results", "cancelled")
        page.wait_text("state", "Move the tracker to P1")
        page.wait("the progress bar to go", lambda: not page.text("progress"))


def test_verify_each_point_shows_its_deviation(cell: Cell, tmp_path: Path) -> None:
    page = cell.page
    with cell.served(tmp_path):
        cell.home_over_zenoh()
        page.wait_text("state", "Homing done")
        for n, point in ((1, P1), (2, P2), (3, P3)):
            cell.goto(point)
            mark = cell.statuses.mark()
            page.click(f"Verify P{n}")
            status = cell.wait_status(  # the first verify result recorded after the click
                f"verify P{n}",
                lambda d, n=n: (r := d["verify"]) is not None and r.get("point") == n,
                mark,
            )
            result = status["verify"]
            # 50 samples of 0.3 mm noise against a point averaged the same way: well under 2 mm
            assert result["within_tolerance"] is True and result["deviation_mm"] < 1.0, result
            assert result.get("point", n) == n, result
            assert status["home_done"] and status["teach_point_order"] == 3, status
            page.wait_text("results", f"deviation {result['deviation_mm']:.2f} mm")
        moved = (P2[0] + 0.004, P2[1], P2[2])  # 4 mm along +X_c: outside the 2 mm tolerance
        cell.goto(moved)
        mark = cell.statuses.mark()
        page.click("Verify P2")
        status = cell.wait_status(
            "verify P2 moved",
            lambda d: (
                (r := d["verify"]) is not None
                and r["command"] == "verify"
                and r.get("within_tolerance") is False
            ),
            mark,
        )
        result = status["verify"]
        assert abs(result["deviation_mm"] - 4.0) < 1.0, result
        assert abs(result["deviation_c_mm"]["x"] - 4.0) < 1.0, result
        page.wait_text("results", "OUTSIDE")
        outside, within = (_row_colour(page, words) for words in ("OUTSIDE", "within"))
        print(f"verify rows: OUTSIDE in {outside}, within in {within}")
        assert outside != within, "a verify OUTSIDE its tolerance looks like one within it"
        red, green, _blue = outside
        assert red > green, f"a verify OUTSIDE its tolerance shown in {outside} (green: success)"


def _row_colour(page: Browser, words: str) -> tuple[int, int, int]:
    """The text colour (r, g, b) of the first result row that contains ``words``."""
    colour: str = page.driver.execute_script(
        "const rows = [...document.querySelectorAll('[data-console=\"results\"] div')]"
        "  .filter(r => r.innerText.includes(arguments[0]));"
        "return rows.length ? getComputedStyle(rows[0]).color : '';",
        words,
    )
    found = re.fullmatch(r"rgba?\((\d+), (\d+), (\d+)(?:, [\d.]+)?\)", colour)
    assert found is not None, f"no result row with {words!r} ({colour!r})"
    red, green, blue = (int(v) for v in found.groups())
    return red, green, blue
