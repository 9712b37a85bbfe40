"""SIGINT/SIGTERM as a ``threading.Event``: how every process of this package is asked to stop.

Long waits in the processes are ``stop.wait(...)`` loops or waits with short timeouts, so a
signal ends them within a fraction of a second whatever state they are in; nothing that a
signal must interrupt runs on the main thread.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stop_on_signals(
    stop: threading.Event | None = None,
    on_signal: Callable[[str], None] | None = None,
) -> threading.Event:
    """Set ``stop`` (a new Event by default) on SIGINT and SIGTERM, and return it.

    ``on_signal`` is called with the signal's name (``"SIGTERM"``) first, e.g. to log it.
    Handlers are installed only from the main thread; elsewhere the caller owns the event.
    """
    event = stop if stop is not None else threading.Event()
    if threading.current_thread() is not threading.main_thread():
        return event

    def handler(signum: int, _frame: FrameType | None) -> None:
        if on_signal is not None:
            on_signal(signal.Signals(signum).name)
        event.set()

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)
    return event
