"""The console's test cell, shared by every UI test: router, simulator, console, browser."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from support.sessions import Collector, RouterProcess, open_session

from .browser import Browser
from .cell import Cell, key, start_console, start_sim


@pytest.fixture(scope="session")
def cell() -> Iterator[Cell]:
    """One router, simulator, console and page for the whole UI suite (each test serves)."""
    with RouterProcess() as router, open_session("client", connect=[router.endpoint]) as session:
        sim = start_sim(router)
        console, url = start_console(router)
        try:
            with (
                Browser() as page,
                Collector(session, key("homed")) as homed,
                Collector(session, key("status")) as statuses,
            ):
                page.open(url)
                yield Cell(router, session, sim, console, url, page, homed, statuses)
        finally:
            console.stop()
            sim.stop()
            print("console's log:\n" + console.log())
