"""SIGKILL of the real service during real calibration saves, 50 times (contract §6).

One router, one raw stream and one ``zero`` put per sample for the whole test; the
service (client mode, ``--avg-samples 1``) is restarted for each round on whatever file
the last kill left, and killed after 1-3 logged saves plus a random 0-3 ms. Every raw
sample sits at its own position, so the file names the sample it was zeroed on and
:class:`robust_support.KillLoop` can check it exactly: it always loads, is never older
than the last save the service reported, is newer than the file of the round before,
and the restarted service serves it (status flags and the calibration query).
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from support.robust import KillLoop
from support.sessions import RouterProcess, open_session

KILLS = 50
SEED = 20251214


@pytest.mark.timeout(900)  # 50 service starts: ~2 min on a quiet 2-core machine, 3-5 loaded
def test_sigkill_during_saves_leaves_a_file_that_loads(
    router: RouterProcess, tmp_path: Path
) -> None:
    started = time.monotonic()
    with open_session("client", connect=[router.endpoint]) as session:
        loop = KillLoop(session, router.endpoint, tmp_path / "calibration", seed=SEED)
        try:
            for _ in range(KILLS):
                loop.round()
            loop.final_check()
        finally:
            loop.close()
    figures = loop.figures
    assert figures.kills == KILLS
    assert figures.saves_logged >= KILLS
    starts = sorted(figures.start_s)
    print(
        f"\n{figures.kills} SIGKILLs of the service in {time.monotonic() - started:.1f} s "
        f"({figures.saves_logged} saves logged; {figures.mid_save} kills left a temp file, "
        f"{figures.unreported_new} left a newer file than the last reported save); "
        f"start to first status reply: median {starts[len(starts) // 2]:.2f} s, "
        f"max {starts[-1]:.2f} s"
    )
