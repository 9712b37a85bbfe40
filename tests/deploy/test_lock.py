"""The image's dependency locks match pyproject.toml (offline, deterministic).

``deploy/lock.py --check`` runs as a subprocess on the committed files (it must pass), and on
copies in which pyproject.toml or a lock was changed the way a careless edit would (each
must fail with a line that says what drifted and what to do).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from support.deploy import DEPLOY, REPO

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib  # type: ignore[import-not-found,unused-ignore]

LOCK_SCRIPT = DEPLOY / "lock.py"
LOCKS = ("requirements.lock", "build-requirements.lock")


def check(pyproject: Path = REPO / "pyproject.toml", lock_dir: Path = DEPLOY) -> tuple[int, str]:
    done = subprocess.run(
        [sys.executable, str(LOCK_SCRIPT), "--check", "--pyproject", str(pyproject),
         "--lock-dir", str(lock_dir)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.stdout == ""
    return done.returncode, done.stderr


@pytest.fixture()
def copies(tmp_path: Path) -> tuple[Path, Path]:
    """pyproject.toml and the locks, copied to edit."""
    shutil.copy2(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    for name in LOCKS:
        shutil.copy2(DEPLOY / name, tmp_path / name)
    return tmp_path / "pyproject.toml", tmp_path


def _pins(text: str) -> dict[str, str]:
    """``{name: version}`` read independently of deploy/lock.py: ``name==version \\`` lines."""
    found = re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)", text, re.MULTILINE)
    return {canonicalize_name(name): version for name, version in found}


def test_committed_locks_match_pyproject() -> None:
    assert check() == (0, "")


def test_every_runtime_requirement_is_pinned_with_hashes() -> None:
    text = (DEPLOY / "requirements.lock").read_text()
    pins = _pins(text)
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    for spec in project["dependencies"]:
        req = Requirement(spec)
        if req.marker is not None and not req.marker.evaluate({"python_version": "3.11"}):
            assert canonicalize_name(req.name) not in pins  # tomli: Python 3.10 only
            continue
        assert req.specifier.contains(pins[canonicalize_name(req.name)]), spec
    assert pins["eclipse-zenoh"] == "1.10.2"  # the router image's version
    entries = text.replace("\\\n", " ").split("\n")
    pinned_lines = [line for line in entries if re.match(r"^[A-Za-z0-9]", line)]
    assert len(pinned_lines) == len(pins)
    assert all(" --hash=sha256:" in line for line in pinned_lines)


def test_changed_dependency_list_is_drift(copies: tuple[Path, Path]) -> None:
    pyproject, lock_dir = copies
    text = pyproject.read_text()
    pyproject.write_text(text.replace('"orjson>=3.10",', '"orjson>=3.10",\n    "rich>=13",'))
    code, err = check(pyproject, lock_dir)
    assert code == 1
    assert err.splitlines() == [
        "lock: requirements.lock: pyproject.toml [project] dependencies changed since the lock "
        "was made: run `make lock`",
        "lock: requirements.lock: rich>=13 is not pinned: run `make lock`",
    ]


def test_unsatisfied_specifier_is_drift(copies: tuple[Path, Path]) -> None:
    pyproject, lock_dir = copies
    text = pyproject.read_text()
    pyproject.write_text(text.replace('"numpy>=1.26",', '"numpy>=99",'))
    code, err = check(pyproject, lock_dir)
    assert code == 1
    version = _pins((DEPLOY / "requirements.lock").read_text())["numpy"]
    assert f"lock: requirements.lock: numpy=={version} does not satisfy numpy>=99" in err


def test_build_backend_change_is_drift(copies: tuple[Path, Path]) -> None:
    pyproject, lock_dir = copies
    text = pyproject.read_text()
    pyproject.write_text(text.replace('requires = ["setuptools>=77"]', 'requires = ["flit_core"]'))
    code, err = check(pyproject, lock_dir)
    assert code == 1
    assert "lock: build-requirements.lock: pyproject.toml [build-system] requires changed" in err
    assert "flit-core is not pinned" in err or "flit_core is not pinned" in err


def test_edited_lock_is_caught(copies: tuple[Path, Path]) -> None:
    _, lock_dir = copies
    lock = lock_dir / "requirements.lock"
    text = lock.read_text()
    # an entry loosened by hand, and one stripped of its hashes
    text = re.sub(r"^orjson==", "orjson>=", text, flags=re.MULTILINE)
    text = re.sub(r"(?m)^(pymavlink==[^\s]+) \\\n(    --hash=\S+(?: \\)?\n)+", r"\1\n", text)
    lock.write_text(text)
    code, err = check(REPO / "pyproject.toml", lock_dir)
    assert code == 1
    assert "orjson>=" in err and "is not pinned with ==" in err
    assert "pymavlink has no --hash" in err


def test_missing_lock_says_what_to_do(copies: tuple[Path, Path]) -> None:
    pyproject, lock_dir = copies
    (lock_dir / "build-requirements.lock").unlink()
    code, err = check(pyproject, lock_dir)
    assert code == 1
    assert err.startswith("lock: build-requirements.lock: cannot read it")
    assert err.rstrip().endswith("run `make lock`")
