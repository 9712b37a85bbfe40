"""`make bench` with the operator console open on the service under test (a figure, no test).

Runs ``bench/bench_service.py`` in this process with one change: every service hub also
connects to a Zenoh router whose client is ``tracker-homing console``, with headless
Chromium on its page. The console selects the first tracker (t0) and subscribes to its
homed poses through the router, as any client would; after each case this prints the
highest rate the page showed for t0. Compare the figures with a plain
``make bench BENCH_ARGS=--quick`` (console closed).

Usage: ``PYTHONPATH=tests:bench .venv/bin/python tests/ui/bench_console.py [--no-browser]
--quick`` (``--no-browser``: the console subscribed, no page open).
"""

from __future__ import annotations

import contextlib
import re
import sys
import threading
from typing import Any

import bench_service
from support.sessions import RouterProcess
from ui.browser import Browser
from ui.cell import start_console

RATE = re.compile(r"Tracking ok · (\d+) Hz")


def main(argv: list[str]) -> int:
    """Runs the benchmark with the console open; returns its exit code."""
    browser = "--no-browser" not in argv
    argv = [a for a in argv if a != "--no-browser"]
    with RouterProcess() as router:
        console, url = start_console(router)
        try:
            with contextlib.ExitStack() as stack:
                page = stack.enter_context(Browser()) if browser else None
                if page is not None:
                    page.open(url)
                serve = bench_service.service_command

                def service_command() -> list[str]:
                    return [*serve(), "--connect", router.endpoint]

                run_case = bench_service.run_case

                def watched_case(hub: Any, case: Any, *args: Any, **kwargs: Any) -> Any:
                    if hub.name != "service" or page is None:
                        return run_case(hub, case, *args, **kwargs)
                    with _highest_rate(page) as rates:
                        result = run_case(hub, case, *args, **kwargs)
                    print(f"  console open: page showed t0 at up to {max(rates, default=0)} Hz")
                    return result

                bench_service.service_command = service_command
                bench_service.run_case = watched_case
                code: int = bench_service.main(argv)
                return code
        finally:
            console.stop()


class _highest_rate:
    """Samples the page's tracking line (5 times a second) while a case runs."""

    def __init__(self, page: Browser) -> None:
        self.page = page
        self.rates: list[int] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(0.2):
            found = RATE.search(self.page.text("tracking"))
            if found:
                self.rates.append(int(found.group(1)))

    def __enter__(self) -> list[int]:
        self.thread.start()
        return self.rates

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5.0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
