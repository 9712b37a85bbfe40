"""Run a Zenoh router (a zenoh-python session) from a JSON5 config file, for tests.

Usage: ``python zenoh_router_proc.py CONFIG.json5 [--set PATH=JSON5]...``

Each ``--set`` is applied with ``Config.insert_json5`` after loading the file, the way
``zenohd --cfg PATH:VALUE`` does, so the committed configs stay production-shaped while a
test moves the listener to a free port or points ``dictionary_file`` at the repo copy.
Prints ``READY`` on stdout once the session is open (or ``FAILED <error>`` and exits 1),
then serves until stdin closes or SIGTERM/SIGINT arrives, closes the session and exits 0.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType

import zenoh


def main(argv: list[str] | None = None) -> int:
    """Open the router session and serve until told to stop."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("config")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args(argv)

    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    try:
        config = zenoh.Config.from_file(args.config)
        for item in args.overrides:
            path, _, value = item.partition("=")
            config.insert_json5(path, value)
        session = zenoh.open(config)
    except Exception as exc:
        print(f"FAILED {exc}", flush=True)
        return 1

    def watch_stdin() -> None:
        sys.stdin.read()
        stop.set()

    threading.Thread(target=watch_stdin, daemon=True).start()
    with session:
        print("READY", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
