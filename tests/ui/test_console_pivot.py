"""The Pivot button (contract §10): it runs cmd/pivot on the tracker the page shows, checked over
Zenoh. The simulator carries no tool here, so the tip it turns about is its own origin."""

from __future__ import annotations

import math
from pathlib import Path

from support.sessions import get_json_when_ready

from .cell import Cell, key

PIVOT = ["--pivot-samples", "250"]  # 1 s windows at the simulator's 250 Hz


def test_the_pivot_button_refuses_a_still_tracker_and_finds_a_wobbling_one_s_tip(
    cell: Cell, tmp_path: Path
) -> None:
    page = cell.page
    with cell.served(tmp_path, *PIVOT):
        cell.goto((0.1, 0.1, 0.0))
        mark = cell.statuses.mark()
        page.click("Pivot")
        refused = cell.wait_status(
            "the pivot refused",
            lambda d: d["last_error"] is not None and d["last_error"]["command"] == "pivot",
            mark,
        )
        assert refused["last_error"]["error"] == "too_little_rotation", refused
        page.wait_text("results", "Pivot refused (too_little_rotation)")
        try:
            replies = get_json_when_ready(
                cell.session, key("sim/pivot"), {"tilt_deg": 30.0, "period_s": 0.5}
            )
            assert len(replies) == 1 and replies[0][0], replies
            mark = cell.statuses.mark()
            page.click("Pivot")
            done = cell.wait_status(
                "the pivot done",
                lambda d: d["last_result"] is not None and d["last_result"]["command"] == "pivot",
                mark,
            )
            tip = done["last_result"]["tip_offset_m"]
            assert math.dist((tip["x"], tip["y"], tip["z"]), (0.0, 0.0, 0.0)) < 1e-3, tip
            page.wait_text("results", "tool tip at")
        finally:
            cell.goto((0.1, 0.1, 0.0))  # the wobble ends with the next goto
