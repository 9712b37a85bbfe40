"""deploy/systemd: the unit is valid for systemd, and its ExecStart runs the service for real.

Without systemd as PID 1 the unit cannot be started here, so the test does what can be done:
``systemd-analyze verify`` and ``security --offline`` on the committed unit (in a scratch
root that has the unit's executable), and the unit's ExecStart command line, with the unit's
specifiers (%S, %t) and directories made the way systemd makes them and the env file's
settings, run as a real process next to a router: it serves, writes its health file and its
calibration where the unit says. Under strace, every socket family it opens must be one that
RestrictAddressFamilies allows, every system call one that SystemCallFilter allows, and every
file it writes must lie where ProtectSystem=strict lets it write.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

from support.deploy import DEPLOY
from support.processes import LoggedProcess
from support.service import run_cli
from support.sessions import RouterProcess, free_port, wait_until
from tracker_homing.io.health import check_health

SYSTEMD = DEPLOY / "systemd"
UNIT = SYSTEMD / "tracker-homing.service"
ENV_FILE = SYSTEMD / "tracker-homing.env"
ANALYZE = shutil.which("systemd-analyze")
STRACE = shutil.which("strace")
WAIT_S = 30.0
pytestmark = pytest.mark.timeout(240)


def unit_entries(text: str) -> dict[str, list[tuple[str, str]]]:
    """``{section: [(key, value), ...]}`` of a unit file (keys may repeat, ``\\`` continues)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] | None = None
    for line in re.sub(r"\\\n\s*", " ", text).splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        key, sep, value = line.partition("=")
        assert current is not None and sep, f"not a unit line: {line!r}"
        current.append((key.strip(), value.strip()))
    return sections


def service_values(key: str) -> list[str]:
    return [v for k, v in unit_entries(UNIT.read_text())["Service"] if k == key]


def env_file_settings() -> dict[str, str]:
    """The env file's variables. It keeps to lines that systemd reads verbatim (its
    env-file parser: a value that starts with a quote loses the quotes, a backslash escapes,
    trailing blanks go), so a plain KEY=VALUE split reads them exactly as systemd does."""
    settings = {}
    for line in ENV_FILE.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith(("#", ";")):
            continue
        key, sep, value = line.partition("=")
        assert sep and re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), line
        assert value and value[0] not in "'\"" and "\\" not in value, line
        assert value == value.strip(), line
        settings[key] = value
    return settings


def test_unit_declares_user_state_and_hardening() -> None:
    entries = unit_entries(UNIT.read_text())
    assert set(entries) == {"Unit", "Service", "Install"}
    service = dict(entries["Service"])
    assert service["DynamicUser"] == "yes"
    assert service["StateDirectory"] == "tracker-homing"
    assert service["RuntimeDirectory"] == "tracker-homing"
    for key, value in {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "PrivateDevices": "yes",
        "RestrictAddressFamilies": "AF_INET AF_INET6 AF_UNIX AF_NETLINK",
        "CapabilityBoundingSet": "",
    }.items():
        assert service[key] == value, key
    assert service["EnvironmentFile"] == "-/etc/tracker-homing/tracker-homing.env"
    exec_start = shlex.split(service["ExecStart"])
    assert exec_start[:2] == ["/opt/tracker-homing/bin/tracker-homing", "serve"]
    assert exec_start[exec_start.index("--calibration-path") + 1] == "%S/tracker-homing/{id}.json"
    assert exec_start[exec_start.index("--health-file") + 1] == "%t/tracker-homing/health.json"
    assert dict(entries["Install"])["WantedBy"] == "multi-user.target"


def test_env_file_holds_service_settings() -> None:
    from tracker_homing.io.settings import ServiceSettings

    settings = env_file_settings()
    fields = {f"TRACKER_HOMING_{name.upper()}" for name in ServiceSettings.model_fields}
    assert set(settings) <= fields
    # the service reads them: every value is valid for its setting
    parsed = ServiceSettings.model_validate(
        {key.removeprefix("TRACKER_HOMING_").lower(): _value(v) for key, v in settings.items()}
    )
    assert parsed.trackers == ["vive1"] and parsed.mode == "client"


def _value(text: str) -> object:
    return json.loads(text) if text.startswith("[") else text


@pytest.fixture()
def scratch_root(tmp_path: Path) -> Path:
    """A root for systemd-analyze: systemd's own units, the unit, its executable."""
    units = next(
        p for p in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system")) if p.is_dir()
    )
    root = tmp_path / "root"
    shutil.copytree(units, root / "usr/lib/systemd/system", symlinks=True)
    (root / "etc/systemd/system").mkdir(parents=True)
    shutil.copy2(UNIT, root / "etc/systemd/system" / UNIT.name)
    binary = root / "opt/tracker-homing/bin/tracker-homing"
    binary.parent.mkdir(parents=True)
    binary.write_text("#!/bin/sh\n")
    binary.chmod(0o755)
    return root


def analyze(root: Path, *args: str) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, *args, f"--root={root}", UNIT.name],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_finds_nothing(scratch_root: Path) -> None:
    done = analyze(scratch_root, "verify")
    assert (done.returncode, done.stderr) == (0, "")
    # the check is meaningful: a misspelt key is reported
    unit = scratch_root / "etc/systemd/system" / UNIT.name
    unit.write_text(unit.read_text().replace("ProtectHome=yes", "ProtectHom=yes"))
    assert "Unknown key 'ProtectHom'" in analyze(scratch_root, "verify").stderr


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")
def test_systemd_analyze_security_rates_it_ok(scratch_root: Path) -> None:
    done = analyze(scratch_root, "security", "--offline=yes", "--no-pager")
    match = re.search(r"Overall exposure level for \S+: ([\d.]+) (\w+)", done.stdout)
    assert match, done.stdout[-2000:] + done.stderr
    print(f"systemd-analyze security: exposure {match[1]} {match[2]}")
    assert match[2] in {"SAFE", "OK"}, done.stdout


# --- ExecStart for real ------------------------------------------------------------------


@dataclass
class Started:
    process: LoggedProcess
    state: Path
    health: Path
    router: RouterProcess


def exec_start_command(tmp_path: Path) -> tuple[list[str], Path, Path]:
    """ExecStart with %S and %t under ``tmp_path`` (directories made as systemd makes them)
    and the venv's console script in place of /opt/tracker-homing/bin/tracker-homing."""
    [line] = service_values("ExecStart")
    state_root, runtime_root = tmp_path / "var-lib", tmp_path / "run"
    for directory in (state_root / "tracker-homing", runtime_root / "tracker-homing"):
        directory.mkdir(parents=True)
    line = line.replace("%S", str(state_root)).replace("%t", str(runtime_root))
    assert "%" not in line, "a specifier this test does not know"
    args = shlex.split(line)
    assert args[0] == "/opt/tracker-homing/bin/tracker-homing"
    args[0] = str(Path(sys.executable).with_name("tracker-homing"))
    return args, state_root / "tracker-homing", runtime_root / "tracker-homing" / "health.json"


def start(tmp_path: Path, router: RouterProcess, prefix: list[str]) -> Started:
    args, state, health = exec_start_command(tmp_path)
    env = {k: v for k, v in os.environ.items() if not k.startswith("TRACKER_HOMING_")}
    env.update(env_file_settings())
    # only the addresses move: the router of this test, a free MAVLink port
    env["TRACKER_HOMING_CONNECT"] = json.dumps([router.endpoint])
    env["TRACKER_HOMING_MAVLINK_IN"] = f"udpin:127.0.0.1:{free_port()}"
    process = LoggedProcess([*prefix, *args], env=env, cwd=tmp_path)
    process.wait_for_log("serving vive1 under tracker/", WAIT_S)
    return Started(process, state, health, router)


@pytest.fixture()
def router() -> Iterator[RouterProcess]:
    proc = RouterProcess().start()
    try:
        yield proc
    finally:
        proc.stop()


def serve_and_stop(started: Started) -> None:
    """Healthy with the router, status through the router, then a clean SIGTERM stop."""
    wait_until(
        lambda: (
            check_health(started.health, max_age_s=5.0)[0]
            and "1 router" in check_health(started.health, max_age_s=5.0)[1]
        ),
        WAIT_S,
        what="healthy",
    )
    code, status, err = run_cli(
        "status", "--tracker", "vive1", "--connect", started.router.endpoint, "--timeout", "10"
    )
    assert code == 0, err
    assert status["calibration_path"] == str(started.state / "vive1.json")
    assert "mavlink_unrouted" in status  # the env file's MAVLink input is on
    pid = json.loads(started.health.read_text())["pid"]
    os.kill(pid, signal.SIGTERM)  # what systemctl stop sends to the service
    assert started.process.proc.wait(WAIT_S) == 0, started.process.log()
    assert not started.health.exists()


def test_exec_start_serves_with_the_env_file(tmp_path: Path, router: RouterProcess) -> None:
    started = start(tmp_path, router, [])
    try:
        serve_and_stop(started)
    finally:
        started.process.stop()


@cache
def syscall_group(name: str) -> frozenset[str]:
    """The system calls of a systemd ``@group``, nested groups expanded."""
    assert ANALYZE is not None
    done = subprocess.run(
        [ANALYZE, "syscall-filter", "--no-pager", name],
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    calls: set[str] = set()
    for line in done.stdout.splitlines()[1:]:
        item = line.strip()
        if not item or item.startswith("#"):
            continue
        calls |= syscall_group(item) if item.startswith("@") else {item}
    return frozenset(calls)


def allowed_syscalls() -> set[str]:
    """What the unit's SystemCallFilter lines allow (an allow list, then ~ deny lists)."""
    allowed: set[str] = set()
    for value in service_values("SystemCallFilter"):
        deny = value.startswith("~")
        names = value.removeprefix("~").split()
        calls = set().union(*(syscall_group(n) if n.startswith("@") else {n} for n in names))
        allowed = allowed - calls if deny else allowed | calls
    return allowed


WRITE_FLAGS = re.compile(r"O_WRONLY|O_RDWR|O_CREAT")


@pytest.mark.skipif(STRACE is None or ANALYZE is None, reason="needs strace and systemd-analyze")
def test_exec_start_stays_inside_the_units_sandbox(tmp_path: Path, router: RouterProcess) -> None:
    trace = tmp_path / "strace.txt"
    assert STRACE is not None
    started = start(tmp_path, router, [STRACE, "-f", "-qq", "-o", str(trace)])
    try:
        serve_and_stop(started)
    finally:
        started.process.stop()
    lines = trace.read_text().splitlines()
    calls = {m[1] for line in lines if (m := re.match(r"\d+\s+(\w+)\(", line))}
    families = {m[1] for line in lines if (m := re.search(r"\bsocket\((AF_\w+)", line))}
    allowed_families = set(service_values("RestrictAddressFamilies")[0].split())
    assert families and families <= allowed_families, families - allowed_families
    forbidden = calls - allowed_syscalls()
    assert not forbidden, f"system calls SystemCallFilter would kill the service for: {forbidden}"

    # ProtectSystem=strict: files are written only in the state and runtime directories;
    # PrivateTmp and PrivateDevices give a private writable /tmp and /dev/shm (zenoh's shared
    # memory files); a failed try of Python's bytecode cache is harmless
    writable = (str(started.state), str(started.health.parent), "/tmp/", "/dev/shm/", "/dev/null")
    written = set()
    for line in lines:
        match = re.search(r"\bopenat\(\w+, \"([^\"]+)\", ([^,)]+)", line)
        if match and WRITE_FLAGS.search(match[2]) and "__pycache__" not in match[1]:
            written.add(match[1])
    outside = {path for path in written if not path.startswith(writable)}
    assert not outside, f"writes outside the unit's writable paths: {outside}"
