"""The wheel carries everything the container needs (no Docker needed for this test).

Like ``deploy/Dockerfile``: the build stage's files are copied into a clean build context
and a wheel is built from it; the wheel is installed into a fresh virtual environment that
holds nothing else but the distributions the wheel *declares* (its ``Requires-Dist``,
resolved recursively and linked from this test environment, so the test stays offline and
fast); then the image's ENTRYPOINT + CMD run from that environment with the committed
``deploy/zenoh/service.json5`` (container paths mapped into a temporary root, the router
endpoint given with ``--connect``) next to a router running the committed
``deploy/zenoh/router.json5``, and the image's HEALTHCHECK command must find the health file
that the service writes (the image's ``ENV`` paths mapped into the temporary root too).
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from email.parser import HeaderParser
from pathlib import Path
from typing import Any

import build
import jsonschema
import pytest
from packaging.requirements import Requirement

from support.deploy import ZENOH_DIR, router
from support.processes import LoggedProcess

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO / "deploy" / "Dockerfile"
SCHEMA_DIR = REPO / "schemas"
WAIT_S = 30.0

pytestmark = pytest.mark.timeout(240)


# --- reading the Dockerfile ------------------------------------------------------------


def dockerfile_instructions() -> list[str]:
    """The Dockerfile's instructions, continuation lines joined, comments dropped."""
    joined: list[str] = []
    current = ""
    for raw in DOCKERFILE.read_text("utf-8").splitlines():
        line = raw.strip()
        if not current and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            current += line[:-1].strip() + " "
            continue
        joined.append(current + line)
        current = ""
    return joined


def stages() -> list[list[str]]:
    """Instructions grouped by stage (each starts with its FROM)."""
    out: list[list[str]] = []
    for line in dockerfile_instructions():
        if line.startswith("FROM "):
            out.append([])
        if out:
            out[-1].append(line)
    return out


def stage_named(name: str) -> list[str]:
    """The instructions of the stage ``FROM ... AS name``."""
    [stage] = [s for s in stages() if s[0].split()[-2:] == ["AS", name]]
    return stage


def with_parents(stage: list[str]) -> list[str]:
    """The instructions of ``stage`` preceded by those of the stages it is built FROM."""
    parent = stage[0].split()[1]
    named = {s[0].split()[-1]: s for s in stages() if " AS " in s[0]}
    return [*with_parents(named[parent]), *stage] if parent in named else stage


def exec_form(prefix: str) -> list[str]:
    """The JSON array of the runtime stage's ENTRYPOINT or CMD."""
    [line] = [line for line in stages()[-1] if line.startswith(prefix + " ")]
    value: list[str] = json.loads(line.removeprefix(prefix))
    return value


def runtime_env() -> dict[str, str]:
    """The runtime stage's ENV settings (``ENV A=1 B=2``)."""
    env: dict[str, str] = {}
    for line in with_parents(stages()[-1]):
        if line.startswith("ENV "):
            for item in shlex.split(line.removeprefix("ENV ")):
                key, _, value = item.partition("=")
                env[key] = value
    return env


def copy_build_context(dest: Path) -> None:
    """Reproduce the build stage's COPY instructions (relative to its WORKDIR) into ``dest``."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    copies = [line.split()[1:] for line in stage_named("build") if line.startswith("COPY ")]
    assert copies, "the build stage copies the sources"
    for *sources, target in copies:
        for source in sources:
            src = REPO / source
            into = dest / target
            if target.endswith("/") or len(sources) > 1:
                into = into / Path(source).name
            if src.is_dir():
                shutil.copytree(src, into, ignore=ignore)
            else:
                into.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, into)


# --- building and installing -----------------------------------------------------------


def _backend_satisfied(requires: set[str]) -> bool:
    """True when this environment already has the build backend (then build offline)."""
    for text in requires:
        req = Requirement(text)
        try:
            version = importlib.metadata.version(req.name)
        except importlib.metadata.PackageNotFoundError:
            return False
        if not req.specifier.contains(version, prereleases=True):
            return False
    return True


def build_wheel(context: Path, outdir: Path) -> Path:
    """``python -m build --wheel`` of the context (isolated unless the backend is at hand)."""
    cmd = [sys.executable, "-m", "build", "--wheel", "--outdir", str(outdir)]
    if _backend_satisfied(build.ProjectBuilder(context).build_system_requires):
        cmd.append("--no-isolation")
    done = subprocess.run(
        [*cmd, str(context)], capture_output=True, text=True, timeout=180, check=False
    )
    assert done.returncode == 0, f"wheel build failed:\n{done.stdout[-3000:]}\n{done.stderr}"
    [wheel] = outdir.glob("tracker_homing-*.whl")
    return wheel


def wheel_requirements(wheel: Path) -> list[Requirement]:
    """The wheel's ``Requires-Dist`` entries that apply here (markers evaluated, no extras)."""
    with zipfile.ZipFile(wheel) as zf:
        [name] = [n for n in zf.namelist() if n.endswith(".dist-info/METADATA")]
        metadata = HeaderParser().parsestr(zf.read(name).decode("utf-8"))
    reqs = [Requirement(text) for text in metadata.get_all("Requires-Dist") or []]
    return [r for r in reqs if r.marker is None or r.marker.evaluate({"extra": ""})]


def dependency_closure(
    requirements: list[Requirement],
) -> dict[str, importlib.metadata.Distribution]:
    """Every distribution the requirements need, recursively, from this environment."""
    found: dict[str, importlib.metadata.Distribution] = {}
    todo = list(requirements)
    while todo:
        req = todo.pop()
        key = re.sub(r"[-_.]+", "-", req.name).lower()
        if key in found:
            continue
        dist = importlib.metadata.distribution(req.name)
        assert req.specifier.contains(dist.version, prereleases=True), (req, dist.version)
        found[key] = dist
        for text in dist.requires or []:
            sub = Requirement(text)
            if sub.marker is None or sub.marker.evaluate({"extra": ""}):
                todo.append(sub)
    return found


def link_distributions(dists: dict[str, importlib.metadata.Distribution], site: Path) -> None:
    """Symlink each distribution's top-level files (packages, modules, dist-info) into ``site``."""
    for dist in dists.values():
        tops = {f.parts[0] for f in dist.files or [] if f.parts and f.parts[0] not in ("..",)}
        for top in sorted(tops - {"__pycache__"}):
            src = Path(str(dist.locate_file(top)))
            link = site / top
            if src.exists() and not link.exists():
                link.symlink_to(src, target_is_directory=src.is_dir())


def clean_env(venv: Path) -> dict[str, str]:
    """The environment of the image: its ENV, the venv's bin first, no path leaks."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env.update(runtime_env())
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return env


def run(cmd: list[str], env: dict[str, str] | None = None, timeout: float = 120.0) -> str:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    assert done.returncode == 0, f"{cmd} failed ({done.returncode}):\n{done.stdout}{done.stderr}"
    return done.stdout


class Installed:
    """The fresh virtual environment with the wheel installed."""

    def __init__(self, root: Path, wheel: Path, venv: Path, site: Path) -> None:
        self.root = root
        self.wheel = wheel
        self.venv = venv
        self.site = site
        self.env = clean_env(venv)
        self.python = venv / "bin" / "python"

    def python_json(self, code: str) -> Any:
        """Run ``code`` in the venv (cwd outside the repository); its stdout as JSON."""
        out = subprocess.run(
            [str(self.python), "-c", code],
            capture_output=True,
            text=True,
            timeout=60,
            env=self.env,
            cwd=self.root,
        )
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    root = tmp_path_factory.mktemp("packaging")
    context = root / "context"
    copy_build_context(context)
    wheel = build_wheel(context, root / "dist")
    venv = root / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    py = str(venv / "bin" / "python")
    site = Path(
        run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).strip()
    )
    link_distributions(dependency_closure(wheel_requirements(wheel)), site)
    pip = [sys.executable, "-m", "pip", "--python", py]
    run([*pip, "install", "--no-deps", "--no-index", "--no-compile", str(wheel)])
    run([*pip, "check"])  # every declared dependency is present in a matching version
    return Installed(root, wheel, venv, site)


# --- the tests -------------------------------------------------------------------------


def test_wheel_contains_the_schemas_and_the_console_script(installed: Installed) -> None:
    with zipfile.ZipFile(installed.wheel) as zf:
        names = set(zf.namelist())
        entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
        assert "tracker-homing = tracker_homing.cli.main:main" in zf.read(entry_points).decode()
    for schema in SCHEMA_DIR.glob("*.schema.json"):
        assert f"tracker_homing/contract/schemas/{schema.name}" in names
    assert "tracker_homing/py.typed" in names
    assert "tracker_homing/io/schema_files.py" in names


def test_package_comes_from_the_wheel_alone(installed: Installed) -> None:
    info = installed.python_json(
        "import importlib.util, json, tracker_homing, zenoh, pydantic, numpy, orjson, pymavlink\n"
        "print(json.dumps({'file': tracker_homing.__file__,"
        " 'absent': [m for m in ('scipy', 'pytest', 'yaml', 'jsonschema', 'hypothesis')"
        " if importlib.util.find_spec(m) is None]}))"
    )
    package = Path(info["file"])
    assert package.is_relative_to(installed.site), package
    assert not package.is_symlink() and not package.parent.is_symlink()
    # only the declared dependencies are there: test-only packages are not
    assert info["absent"] == ["scipy", "pytest", "yaml", "jsonschema", "hypothesis"]


def test_installed_schemas_equal_the_committed_ones(installed: Installed) -> None:
    shipped = installed.site / "tracker_homing" / "contract" / "schemas"
    committed = sorted(p.name for p in SCHEMA_DIR.glob("*.schema.json"))
    assert sorted(p.name for p in shipped.glob("*.schema.json")) == committed
    for name in committed:
        assert (shipped / name).read_bytes() == (SCHEMA_DIR / name).read_bytes(), name
    # the generator runs from the installed package and finds its own copy up to date
    check = [str(installed.python), "-m", "tracker_homing.io.schema_files", "--check", str(shipped)]
    run(check, env=installed.env)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def in_root(root: Path, path: str) -> Path:
    """A container path under the temporary ``root``."""
    return root / path.lstrip("/")


def container_command(root: Path, router_endpoint: str) -> list[str]:
    """ENTRYPOINT + CMD with container paths under ``root`` and loopback endpoints."""
    for line in stages()[-1]:
        if line.startswith("COPY ") and "--from" not in line:
            source, target = line.split()[1:]
            in_root(root, target).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / source, in_root(root, target))
    args = []
    for arg in [*exec_form("ENTRYPOINT"), *exec_form("CMD")]:
        if arg.startswith("/"):
            arg = str(in_root(root, arg))
        elif arg.startswith("udpin:0.0.0.0:"):
            arg = f"udpin:127.0.0.1:{_free_udp_port()}"
        args.append(arg)
    return [*args, "--connect", router_endpoint]


def container_env(installed: Installed, root: Path) -> dict[str, str]:
    """The image's environment with its paths (the health file) under ``root``."""
    env = dict(installed.env)
    for key, value in runtime_env().items():
        if value.startswith("/"):
            env[key] = str(in_root(root, value))
            Path(env[key]).parent.mkdir(parents=True, exist_ok=True)
    return env


@pytest.fixture(scope="module")
def serving(installed: Installed) -> Iterator[tuple[LoggedProcess, str, Path]]:
    root = installed.root / "container"
    volume = root / "var" / "lib" / "tracker-homing"
    volume.mkdir(parents=True)
    with router(ZENOH_DIR / "router.json5") as proc:
        cmd = container_command(root, proc.endpoint)
        assert cmd[0] == "tracker-homing"  # found on PATH: the venv's console script
        cmd[0] = str(installed.venv / "bin" / "tracker-homing")
        service = LoggedProcess(cmd, env=container_env(installed, root), cwd=volume)
        try:
            service.wait_for_log(" under ", WAIT_S)
            yield service, proc.endpoint, root
        finally:
            assert service.stop(timeout_s=15) == 0, "\n".join(service.lines[-30:])


def _healthcheck(installed: Installed, root: Path) -> subprocess.CompletedProcess[str]:
    """The image's HEALTHCHECK command (exec form), its paths under ``root``."""
    [line] = [line for line in stages()[-1] if line.startswith("HEALTHCHECK ")]
    command: list[str] = json.loads(line.split(" CMD ", 1)[1])
    assert command[:3] == ["python", "-m", "tracker_homing.cli.health"]
    command = [str(in_root(root, arg)) if arg.startswith("/") else arg for arg in command]
    command[0] = str(installed.python)
    return subprocess.run(
        command, capture_output=True, text=True, timeout=60, env=installed.env, check=False
    )


def test_image_start_command_serves_from_the_venv(
    installed: Installed, serving: tuple[LoggedProcess, str, Path]
) -> None:
    service, endpoint, root = serving
    volume = in_root(root, "/var/lib/tracker-homing")
    # the image's HEALTHCHECK, as Docker runs it: the health file the service writes
    deadline = time.monotonic() + WAIT_S
    while (health := _healthcheck(installed, root)).returncode != 0:
        assert time.monotonic() < deadline, f"health check failed: {health.stderr}"
        time.sleep(0.2)
    assert health.stdout.startswith("healthy: serving vive1 ")
    assert "zenoh link up: 1 router(s)" in health.stdout
    status_cmd = [
        str(installed.venv / "bin" / "tracker-homing"),
        "status",
        "--tracker",
        "vive1",
        "--connect",
        endpoint,
        "--timeout",
        "5",
    ]
    status = json.loads(run(status_cmd, env=installed.env))
    assert status["tracker"] == "vive1"
    assert status["calibration_path"] == str(volume / "vive1.json")
    assert "mavlink_unrouted" in status  # the CMD's --mavlink-in is in effect
    shipped = installed.site / "tracker_homing" / "contract" / "schemas" / "status.schema.json"
    validator = jsonschema.Draft202012Validator(json.loads(shipped.read_text("utf-8")))
    errors = [error.message for error in validator.iter_errors(status)]
    assert not errors, errors
    # the service runs the image's CMD: client of the router, MAVLink input on
    assert any("serving vive1 under tracker/" in line for line in service.lines)
    assert any("MAVLink in on udpin:127.0.0.1:" in line for line in service.lines)
