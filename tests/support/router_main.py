"""A Zenoh router for tests: a zenoh-python session in router mode.

Usage: ``python tests/support/router_main.py --listen tcp/127.0.0.1:PORT [--listen ...]
[--config F.json5] [--set PATH=JSON]... [--stop-on-stdin-eof]``

Multicast scouting is off. Each ``--set`` (a JSON value) is applied after the
file, the way ``zenohd --cfg PATH:VALUE`` does, so committed configs stay production-shaped
while a test moves a listener to a free port. Prints ``ROUTER READY <zid>`` on stdout (flushed) once
the session is open, or ``ROUTER FAILED <error>`` and exits 1; serves until SIGTERM
or SIGINT (or, with ``--stop-on-stdin-eof``, until stdin closes), then closes the
session and exits 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading

import zenoh

from tracker_homing.io.signals import stop_on_signals
from tracker_homing.io.zenoh_config import build_config

READY = "ROUTER READY"
FAILED = "ROUTER FAILED"


def main(argv: list[str] | None = None) -> int:
    """Open the router session and serve until a signal arrives."""
    parser = argparse.ArgumentParser(description="Zenoh router for tests")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    parser.add_argument("--config", default=None, metavar="FILE")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="P=V")
    parser.add_argument(
        "--stop-on-stdin-eof",
        action="store_true",
        help="also stop when stdin closes (the parent test process died)",
    )
    args = parser.parse_args(argv)

    stop = stop_on_signals()
    if args.stop_on_stdin_eof:

        def watch_stdin() -> None:
            sys.stdin.read()
            stop.set()

        threading.Thread(target=watch_stdin, daemon=True).start()

    try:
        overrides = {}
        for item in args.overrides:
            path, _, value = item.partition("=")
            overrides[path] = json.loads(value)
        session = zenoh.open(build_config("router", args.listen, (), args.config, extra=overrides))
    except Exception as exc:
        print(f"{FAILED} {exc}", flush=True)
        return 1
    with session:
        print(f"{READY} {session.zid()} {' '.join(args.listen)}", flush=True)
        stop.wait()
    print("ROUTER STOPPED", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
