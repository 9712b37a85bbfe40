"""``python -m tracker_homing.schemas [--check] OUTDIR [OUTDIR ...]``: write or check the schemas.

Exit 0 when written or up to date; with ``--check``, 1 (and the differences on stderr)
when a directory is not up to date.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import differences, rendered, write_schemas


def main(argv: list[str] | None = None) -> int:
    """Writes (or checks) the JSON Schema files in every OUTDIR."""
    parser = argparse.ArgumentParser(
        prog="python -m tracker_homing.schemas",
        description="Write the JSON Schemas (draft 2020-12) of the tracker-homing payloads.",
    )
    parser.add_argument("outdirs", nargs="+", type=Path, metavar="OUTDIR")
    parser.add_argument(
        "--check", action="store_true", help="compare with OUTDIR instead of writing; exit 1 if not"
    )
    args = parser.parse_args(argv)
    if args.check:
        files = rendered()
        problems = [p for outdir in args.outdirs for p in differences(outdir, files)]
        for problem in problems:
            print(problem, file=sys.stderr)
        if problems:
            print("run `make schemas` to regenerate them", file=sys.stderr)
        return 1 if problems else 0
    for outdir in args.outdirs:
        for path in write_schemas(outdir):
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
