"""``python -m tracker_homing.io.schema_files [--check] OUTDIR ...``: write or check the schemas.

Exit 0 when written or up to date; with ``--check``, 1 (and the differences on stderr)
when a directory is not up to date.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..contract.json_schemas import SUFFIX, rendered


def write_schemas(outdir: Path) -> list[Path]:
    """Writes every schema into ``outdir`` (created) and removes stale ``*.schema.json``."""
    outdir.mkdir(parents=True, exist_ok=True)
    files = rendered()
    for stale in outdir.glob("*" + SUFFIX):
        if stale.name not in files:
            stale.unlink()
    written = []
    for name, text in files.items():
        path = outdir / name
        if not path.exists() or path.read_bytes() != text.encode():
            path.write_bytes(text.encode())
        written.append(path)
    return written


def differences(outdir: Path, files: dict[str, str] | None = None) -> list[str]:
    """What differs between ``outdir`` and freshly generated schemas (empty: up to date)."""
    expected = rendered() if files is None else files
    present = {p.name for p in outdir.glob("*" + SUFFIX)} if outdir.is_dir() else set()
    problems = [f"{outdir / name}: missing" for name in sorted(set(expected) - present)]
    problems += [f"{outdir / name}: not generated" for name in sorted(present - set(expected))]
    for name in sorted(set(expected) & present):
        if (outdir / name).read_bytes() != expected[name].encode():
            problems.append(f"{outdir / name}: differs from the models")
    return problems


def main(argv: list[str] | None = None) -> int:
    """Writes (or checks) the JSON Schema files in every OUTDIR."""
    parser = argparse.ArgumentParser(
        prog="python -m tracker_homing.io.schema_files",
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
