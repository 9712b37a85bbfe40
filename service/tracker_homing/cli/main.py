"""The `tracker-homing` command line: serve, client commands, watch, sim, mavlink-bridge.

Exit codes (:class:`~tracker_homing.contract.exit_codes.ExitCode`, the same for every command):
0 ok, 1 refused by the service, 2 usage or configuration error, 3 no reply / cannot reach
Zenoh / more than one service answered. A failure prints one line on stderr, never a
traceback. SIGINT and SIGTERM stop every command within a second, in every state: the
handlers are installed before anything heavy is imported.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from ..io.signals import stop_on_signals


def main(argv: Sequence[str] | None = None) -> NoReturn:
    """Entry point of the `tracker-homing` console script: runs and ends the process.

    Every session is closed and every output flushed by then; the process leaves with
    ``os._exit``, without the interpreter's teardown of zenoh and numpy (a tenth of a second
    that a loaded machine stretches), and safely even when a thread is still inside
    ``zenoh.open`` (a normal exit would abort when that thread returns).
    """
    code = run(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(code)


def run(argv: Sequence[str] | None = None) -> int:
    """Run one `tracker-homing` command in this process; returns its exit code."""
    stop = stop_on_signals()
    from ..contract.exit_codes import CommandFailed, ExitCode
    from ..io.settings import SettingsError
    from ..io.zenoh_config import ZenohConfigError
    from .arguments import connection_from_environment
    from .parser import Run, build_parser

    try:
        args = build_parser().parse_args(argv)
        if args.command != "serve" and hasattr(args, "connect"):  # serve reads its settings
            connection_from_environment(args, os.environ)
        if args.verbose and args.command != "serve":  # serve configures its own logging
            logging.basicConfig(level=logging.DEBUG, stream=sys.stderr, format="%(message)s")
        run: Run = args.run
        return int(run(args, stop))
    except SettingsError as exc:
        for line in exc.lines:
            print(f"tracker-homing: {line}", file=sys.stderr)
        return ExitCode.USAGE
    except ZenohConfigError as exc:
        print(f"tracker-homing: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    except CommandFailed as exc:
        print(f"tracker-homing: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    main()
