"""The folders are the architecture, and `make test` holds them to it (import-linter).

The contracts in pyproject.toml say that each layer imports only the layers below it (cli,
console, sim, io, wire, core, contract) and that the wire, the core and the contract import
nothing that does I/O, runs threads or reads clocks. They hold on the real tree, and they are
not vacuous: a copy of the package in which a core or wire module imports zenoh, threading or
time, or a lower layer imports a higher one, breaks them.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGE = REPO / "service" / "tracker_homing"
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    """lint-imports on the package under ``root`` with the project's own contracts."""
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(REPO / "pyproject.toml"), "--no-cache"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
        check=False,
    )


def test_the_tree_keeps_its_contracts() -> None:
    done = _lint(REPO / "service")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "2 kept, 0 broken" in done.stdout, done.stdout


@pytest.mark.parametrize(
    ("module", "line", "broken"),
    [
        ("core/rotations.py", "import zenoh", "do no I/O"),
        ("contract/keys.py", "import time", "do no I/O"),
        ("wire/raw_json.py", "import socket", "do no I/O"),
        ("wire/pose_json.py", "import threading", "do no I/O"),
        ("wire/requests.py", "import time", "do no I/O"),
        ("contract/params.py", "from ..core import rotations", "Layers"),
        ("core/geometry.py", "from ..io import settings", "Layers"),
        ("core/tracker.py", "from ..wire import pose_json", "Layers"),
        ("wire/mavlink_codec.py", "from ..io import settings", "Layers"),
    ],
)
def test_a_planted_import_breaks_them(module: str, line: str, broken: str, tmp_path: Path) -> None:
    copy = tmp_path / "tracker_homing"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    target = copy / module
    target.write_text(target.read_text() + f"\n{line}  # planted by the test\n")
    done = _lint(tmp_path)
    assert done.returncode != 0, done.stdout
    assert f"{broken}" in done.stdout and "BROKEN" in done.stdout, done.stdout
