"""Pinned dependencies of the image: `make lock` writes them, `make test` checks them offline.

    python deploy/lock.py            # regenerate both locks with uv (needs PyPI)
    python deploy/lock.py --check    # exit 1 with one line per problem when they drifted

Two locks, both compiled by uv for the image's interpreter (CPython 3.11 on Linux) with
the hash of every file of each pinned version (so they install on any CPU):

- ``deploy/requirements.lock``: ``[project] dependencies`` of pyproject.toml, the runtime
  layer of the image;
- ``deploy/build-requirements.lock``: ``[build-system] requires``, the build backend that
  makes the wheel in the image's build stage.

Each lock records the sha256 of the list it was compiled from (``# input-sha256:``). The
check needs no network and is deterministic: the recorded hash equals the list's in
pyproject.toml now, every requirement of the list that applies to the image is pinned
with a version its specifier allows, and every pin carries hashes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from packaging.requirements import InvalidRequirement, Requirement
from packaging.utils import canonicalize_name

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib  # type: ignore[import-not-found,unused-ignore]

REPO = Path(__file__).resolve().parents[1]
TARGET_PYTHON = "3.11"
"""The image's Python (deploy/Dockerfile's PYTHON_IMAGE); the locks are compiled for it."""
TARGET_MARKERS = {
    "python_version": TARGET_PYTHON,
    "python_full_version": f"{TARGET_PYTHON}.0",
    "implementation_name": "cpython",
    "platform_python_implementation": "CPython",
    "sys_platform": "linux",
    "platform_system": "Linux",
    "os_name": "posix",
    "extra": "",
}
HASH_LINE = "# input-sha256: "


@dataclass(frozen=True)
class LockSpec:
    """One lock: which list of pyproject.toml it pins, and its file name under deploy/."""

    table: str
    key: str
    file_name: str
    title: str


LOCKS = (
    LockSpec("project", "dependencies", "requirements.lock", "runtime dependencies"),
    LockSpec("build-system", "requires", "build-requirements.lock", "build backend"),
)


def input_list(pyproject: Path, spec: LockSpec) -> list[str]:
    """The requirement strings of ``spec``'s list in ``pyproject``."""
    with pyproject.open("rb") as file:
        data = tomllib.load(file)
    requirements: list[str] = data[spec.table][spec.key]
    return requirements


def input_hash(requirements: list[str]) -> str:
    """sha256 of the list as the lock sees it: normalised, sorted, with the target Python."""
    normal = sorted(str(Requirement(text)) for text in requirements)
    doc = json.dumps({"python": TARGET_PYTHON, "platform": "linux", "requires": normal})
    return hashlib.sha256(doc.encode("utf-8")).hexdigest()


def header(spec: LockSpec, requirements: list[str]) -> str:
    return (
        f"# Pinned {spec.title} of the tracker-homing image (CPython {TARGET_PYTHON}, Linux,\n"
        f"# any CPU: every file's hash is kept), from pyproject.toml [{spec.table}] {spec.key}.\n"
        "# Do not edit: `make lock` regenerates it, `make test` checks it for drift.\n"
        f"{HASH_LINE}{input_hash(requirements)}\n"
    )


def compile_lock(pyproject: Path, spec: LockSpec) -> str:
    """The lock text for ``spec``: the header, then ``uv pip compile``'s output."""
    requirements = input_list(pyproject, spec)
    uv = [sys.executable, "-m", "uv", "pip", "compile", "--quiet", "--generate-hashes"]
    uv += ["--python-version", TARGET_PYTHON, "--python-platform", "linux"]
    uv += ["--custom-compile-command", "make lock"]
    if spec.table == "project":
        done = subprocess.run(
            [*uv, pyproject.name], cwd=pyproject.parent, capture_output=True, text=True
        )
    else:
        stdin = "".join(f"{text}\n" for text in requirements)
        done = subprocess.run([*uv, "-"], input=stdin, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"lock: uv pip compile failed for {spec.file_name}:\n{done.stderr}")
    return header(spec, requirements) + done.stdout


def pins(lock_text: str) -> dict[str, tuple[Requirement, int]]:
    """``{canonical name: (pinned requirement, number of hashes)}`` of a lock's entries."""
    out: dict[str, tuple[Requirement, int]] = {}
    for line in lock_text.replace("\\\n", " ").splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        text, *hashes = line.split(" --hash=")
        requirement = Requirement(text)
        out[canonicalize_name(requirement.name)] = (requirement, len(hashes))
    return out


def problems(pyproject: Path, lock_dir: Path) -> list[str]:
    """Every drift between pyproject.toml and the locks in ``lock_dir``, one line each."""
    found: list[str] = []
    for spec in LOCKS:
        lock = lock_dir / spec.file_name
        where = lock.name
        requirements = input_list(pyproject, spec)
        try:
            text = lock.read_text("utf-8")
            pinned = pins(text)
        except OSError as exc:
            found.append(f"{where}: cannot read it ({exc.strerror}): run `make lock`")
            continue
        except InvalidRequirement as exc:
            found.append(f"{where}: not a lock file ({exc}): run `make lock`")
            continue
        recorded = [
            line[len(HASH_LINE) :] for line in text.splitlines() if line.startswith(HASH_LINE)
        ]
        if recorded != [input_hash(requirements)]:
            found.append(
                f"{where}: pyproject.toml [{spec.table}] {spec.key} changed since the lock "
                "was made: run `make lock`"
            )
        for name, (requirement, hashes) in sorted(pinned.items()):
            if (
                len(requirement.specifier) != 1
                or next(iter(requirement.specifier)).operator != "=="
            ):
                found.append(f"{where}: {requirement} is not pinned with ==")
            if hashes == 0:
                found.append(f"{where}: {name} has no --hash")
        for text in requirements:
            wanted = Requirement(text)
            if wanted.marker is not None and not wanted.marker.evaluate(TARGET_MARKERS):
                continue
            entry = pinned.get(canonicalize_name(wanted.name))
            if entry is None:
                found.append(f"{where}: {wanted} is not pinned: run `make lock`")
                continue
            version = next(iter(entry[0].specifier)).version
            if not wanted.specifier.contains(version, prereleases=True):
                found.append(f"{where}: {wanted.name}=={version} does not satisfy {wanted}")
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="deploy/lock.py", description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="check only (offline)")
    parser.add_argument("--pyproject", type=Path, default=REPO / "pyproject.toml")
    parser.add_argument("--lock-dir", type=Path, default=REPO / "deploy")
    args = parser.parse_args(argv)
    if args.check:
        found = problems(args.pyproject, args.lock_dir)
        for line in found:
            print(f"lock: {line}", file=sys.stderr)
        return 1 if found else 0
    for spec in LOCKS:
        (args.lock_dir / spec.file_name).write_text(compile_lock(args.pyproject, spec), "utf-8")
        print(f"lock: wrote {args.lock_dir / spec.file_name}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
