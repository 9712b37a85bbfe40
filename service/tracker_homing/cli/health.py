"""`tracker-homing health`: is the service on this host serving? (reads its health file)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from ..io.health import check_health

EXIT_HEALTHY, EXIT_UNHEALTHY = 0, 1


def add_health_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``tracker-homing health``."""
    parser.description = (
        "Exit 0 when the health file that `serve --health-file FILE` rewrites every second "
        "is fresh and every tracker in it (and every --tracker) is served, 1 otherwise; "
        "print one line either way. The Zenoh link is shown, not judged."
    )
    parser.add_argument("--file", type=Path, required=True, help="the service's health file")
    parser.add_argument(
        "--tracker", action="append", default=[], metavar="ID", help="expect this tracker too"
    )
    parser.add_argument(
        "--max-age-s", type=float, default=5.0, metavar="S", help="stale after S s (default 5)"
    )


def run_health(args: argparse.Namespace) -> int:
    """Check the health file; the line goes to stdout when healthy, stderr when not."""
    healthy, line = check_health(args.file, max_age_s=args.max_age_s, expected=args.tracker)
    print(line, file=sys.stdout if healthy else sys.stderr)
    return EXIT_HEALTHY if healthy else EXIT_UNHEALTHY


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tracker_homing.cli.health``: `tracker-homing health` without loading the
    rest of the CLI (Zenoh, NumPy), which makes a container HEALTHCHECK three times faster."""
    parser = argparse.ArgumentParser(prog="tracker-homing health")
    add_health_arguments(parser)
    return run_health(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
