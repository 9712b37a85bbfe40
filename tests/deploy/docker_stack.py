"""`make test-docker`: the image and the compose stack on a real Docker engine.

Not part of `make test`: pytest does not collect this file by itself, the target names it.
It skips, saying why, when no Docker engine or no Compose v2 is reachable. The tests run in
order on one stack (compose project ``tracker-homing-test``, host ports chosen free):

1. the image builds cold (the engine's build cache pruned, ``compose build``: only
   ``service`` builds, ``sim`` runs its image); a one-line source change rebuilds with
   every layer but the project's reused; a base-image digest that does not match is refused;
2. the open stack with the simulator: ports published on 127.0.0.1 only, no anonymous
   volume; three points taught from the host CLI (the simulated tracker moved between
   teaches with a raw Zenoh get on ``tracker/vive1/sim/goto``), the homed pose checked against
   where the simulator was sent; the calibration on the volume survives ``down``/``up`` and is
   loaded (``home_done``); REST answers on 127.0.0.1;
3. health: healthy while the router is down (the health line says the link is down),
   unhealthy while the service process is frozen, restarted and healthy after it is killed;
4. the secure overlay: healthy without credentials, a viewer cannot teach, an operator can,
   a wrong password cannot connect, a second service for vive1 exits 2;
5. ``down -v`` leaves no container, volume or network of the project.

The figures (image size, cold build, rebuild) are printed at the end.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
import zenoh

from support.deploy import DEPLOY, REPO, SECURE_DIR, client_config
from support.service import run_cli
from support.sessions import free_port, wait_until

pytestmark = pytest.mark.timeout(900)
PROJECT = "tracker-homing-test"
IMAGE = "tracker-homing:0.1.0"
REBUILT = "tracker-homing:rebuild-test"
HEALTH_FILE = "/run/tracker-homing/health.json"
OPEN = ["-f", str(DEPLOY / "compose.yaml")]
SECURE = [*OPEN, "-f", str(DEPLOY / "compose.secure.yaml")]
WAIT_S = 240.0
FIGURES: dict[str, str] = {}
T = TypeVar("T")


def _engine_problem() -> str | None:
    if shutil.which("docker") is None:
        return "no docker CLI on PATH"
    for cmd in (["docker", "info"], ["docker", "compose", "version"]):
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
        except subprocess.TimeoutExpired:
            return f"`{' '.join(cmd)}` did not answer within 60 s"
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["no output"])[-1]
            return f"`{' '.join(cmd)}` failed: {last}"
    return None


_PROBLEM = _engine_problem()
if _PROBLEM is not None:
    pytest.skip(
        f"no Docker engine with Compose v2 reachable ({_PROBLEM}); start one (or set "
        "DOCKER_HOST) to run `make test-docker`",
        allow_module_level=True,
    )

ZENOH_PORT, REST_PORT, MAVLINK_PORT = free_port(), free_port(), free_port()
ENDPOINT = f"tcp/127.0.0.1:{ZENOH_PORT}"
PORT_ENV = {
    "ZENOH_PUBLISH": f"127.0.0.1:{ZENOH_PORT}",
    "REST_PUBLISH": f"127.0.0.1:{REST_PORT}",
    "MAVLINK_PUBLISH": f"127.0.0.1:{MAVLINK_PORT}",
}


def wait_for(predicate: Callable[[], T | None], what: str, timeout_s: float = WAIT_S) -> T:
    """The first value of ``predicate`` that is not None (polled every second)."""
    value = wait_until(predicate, timeout_s, interval_s=1.0, what=what)
    assert value is not None
    return value


def run(cmd: list[str], timeout: float = 600.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, **PORT_ENV}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


def docker(*args: str, timeout: float = 600.0) -> str:
    """``docker ARGS`` (the stack's host ports in its environment); its stdout."""
    done = run(["docker", *args], timeout)
    assert done.returncode == 0, f"docker {' '.join(args)} failed:\n{done.stdout}{done.stderr}"
    return done.stdout


def compose(*args: str, files: list[str] = OPEN, timeout: float = 600.0) -> str:
    return docker("compose", "-p", PROJECT, *files, "--profile", "sim", *args, timeout=timeout)


def exec_in_service(*cmd: str) -> subprocess.CompletedProcess[str]:
    return run(["docker", "compose", "-p", PROJECT, *OPEN, "exec", "-T", "service", *cmd], 60)


def container_id(service: str) -> str:
    return compose("ps", "-q", service).strip()


def inspect(ref: str, template: str = "{{json .}}") -> Any:
    return json.loads(docker("inspect", "--format", template, ref))


def _unix(stamp: str) -> float:
    """Unix time of a Docker timestamp such as 2026-12-15T14:09:41.123456789Z."""
    head, _, fraction = stamp.rstrip("Z").partition(".")
    return datetime.fromisoformat(head + "+00:00").timestamp() + float(f"0.{fraction or 0}")


def checks_since(after: float) -> tuple[str, list[dict[str, Any]]]:
    """The service's health status now, and the checks Docker started after ``after``."""
    health = inspect(container_id("service"), "{{json .State.Health}}") or {}
    fresh = [e for e in health.get("Log") or [] if _unix(e["Start"]) > after]
    return health.get("Status", "none"), fresh


def wait_health(status: str, after: float) -> list[dict[str, Any]]:
    """Wait until Docker calls the service ``status`` after a check started after ``after``
    (unix time); those checks (``ExitCode``, ``Output``)."""

    def judged() -> list[dict[str, Any]] | None:
        now, fresh = checks_since(after)
        return fresh if fresh and now == status else None

    return wait_for(judged, f"Docker: {status}")


def health_line() -> tuple[int, str]:
    """The image's health command run in the service container: (exit code, its line)."""
    done = exec_in_service("tracker-homing", "health", "--file", HEALTH_FILE)
    return done.returncode, (done.stdout + done.stderr).strip()


def host_cli(*args: str, config: Path | None = None) -> tuple[int, Any, str]:
    """A `tracker-homing` client command on the host, to the router's published port."""
    extra = ["--tracker", "vive1", "--connect", ENDPOINT]
    extra += ["--zenoh-config", str(config)] if config else []
    return run_cli(*args, *extra, timeout_s=90.0)


def wait_status(
    predicate: Callable[[dict[str, Any]], bool], config: Path | None = None
) -> dict[str, Any]:
    def current() -> dict[str, Any] | None:
        code, doc, _ = host_cli("status", "--timeout", "3", config=config)
        return doc if code == 0 and predicate(doc) else None

    return wait_for(current, "status")


# --- 1. the image ------------------------------------------------------------------------


@pytest.fixture(scope="module", autouse=True)
def cold_build() -> Iterator[None]:
    """A cold build through compose; the stack and its volume are removed afterwards."""
    compose("down", "-v", "--remove-orphans")
    run(["docker", "image", "rm", "-f", IMAGE, REBUILT])
    docker("builder", "prune", "--all", "--force")  # cold: no build cache at all
    start = time.monotonic()
    compose("build", timeout=1800)
    FIGURES["cold build (no build cache, compose build)"] = f"{time.monotonic() - start:.1f} s"
    FIGURES["image size"] = f"{int(inspect(IMAGE, '{{.Size}}')) / 1e6:.0f} MB"
    try:
        yield
    finally:
        run(["docker", "compose", "-p", PROJECT, *SECURE, "--profile", "sim", "down", "-v"])
        print("\nFIGURES (make test-docker)")
        for name, value in FIGURES.items():
            print(f"  {name}: {value}")


def test_only_service_builds_the_image() -> None:
    config = json.loads(compose("config", "--format", "json"))
    services = config["services"]
    assert {name for name, svc in services.items() if "build" in svc} == {"service"}
    assert services["sim"]["image"] == services["service"]["image"] == IMAGE
    assert services["sim"]["pull_policy"] == "never"


def _copy_context(dest: Path) -> None:
    """The files deploy/Dockerfile.dockerignore lets into the build context."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, dest / name)
    shutil.copytree(REPO / "service", dest / "service", ignore=ignore)
    shutil.copytree(REPO / "deploy", dest / "deploy", ignore=ignore)


def _buildkit_steps(log: str) -> dict[str, str]:
    """``{RUN command: "CACHED" | "DONE"}`` from a ``--progress plain`` build log."""
    names: dict[str, str] = {}
    results: dict[str, str] = {}
    for line in log.splitlines():
        if match := re.match(r"#(\d+) \[[^\]]+\] RUN (?:--mount=\S+ +)?(.*)", line):
            names[match[1]] = " ".join(match[2].split())
        elif (match := re.match(r"#(\d+) (CACHED|DONE)\b", line)) and match[1] in names:
            results[names[match[1]]] = match[2]
    return {
        prefix: state
        for command, state in results.items()
        for prefix in (
            "pip install --require-hashes --only-binary :all: --no-deps",
            "pip install --no-index --no-deps /wheels/tracker_homing-",
        )
        if command.startswith(prefix)
    }


def test_one_line_change_reuses_the_dependency_layer(tmp_path: Path) -> None:
    _copy_context(tmp_path)
    init = tmp_path / "service" / "tracker_homing" / "__init__.py"
    init.write_text(init.read_text() + "# one more line\n")
    dockerfile = str(tmp_path / "deploy" / "Dockerfile")
    start = time.monotonic()
    done = run(["docker", "build", "--progress", "plain", "-f", dockerfile, "-t", REBUILT,
                str(tmp_path)])  # fmt: skip
    FIGURES["rebuild after a one-line source change"] = f"{time.monotonic() - start:.1f} s"
    assert done.returncode == 0, done.stderr
    try:
        before = inspect(IMAGE, "{{json .RootFS.Layers}}")
        after = inspect(REBUILT, "{{json .RootFS.Layers}}")
        # one layer differs, the project's wheel; the dependency layer is the very same one
        assert len(before) == len(after)
        changed = [i for i, (a, b) in enumerate(zip(before, after, strict=True)) if a != b]
        assert len(changed) == 1, changed
        steps = _buildkit_steps(done.stderr)
        assert steps["pip install --require-hashes --only-binary :all: --no-deps"] == "CACHED"
        assert steps["pip install --no-index --no-deps /wheels/tracker_homing-"] == "DONE"
        history = docker("history", "--no-trunc", "--format", "{{.Size}}\t{{.CreatedBy}}", REBUILT)
        [deps] = [line for line in history.splitlines() if "--require-hashes --only" in line]
        [project] = [line for line in history.splitlines() if "--no-index --no-deps" in line]
        FIGURES["dependency layer (reused)"] = deps.split("\t")[0]
        FIGURES["project layer (rebuilt)"] = project.split("\t")[0]
        FIGURES["layers reused"] = f"{len(before) - 1} of {len(before)}"
    finally:
        run(["docker", "image", "rm", "-f", REBUILT])

    wrong = "sha256:" + "0" * 64
    done = run(["docker", "build", "--build-arg", f"PYTHON_DIGEST={wrong}", "-f", dockerfile,
                "-t", REBUILT, str(tmp_path)], timeout=300)  # fmt: skip
    assert done.returncode != 0, "a digest the base image does not have must fail the build"
    assert wrong in done.stderr


# --- 2. the open stack -------------------------------------------------------------------


def _published(service: str) -> dict[str, list[dict[str, str]]]:
    ports: dict[str, list[dict[str, str]]] = inspect(
        container_id(service), "{{json .NetworkSettings.Ports}}"
    )
    return {port: binds for port, binds in ports.items() if binds}


def test_stack_comes_up_loopback_only_without_anonymous_volumes() -> None:
    volumes_before = set(docker("volume", "ls", "-q").split())
    started = time.time()
    compose("up", "-d")
    wait_health("healthy", started)
    assert _published("router") == {
        "7447/tcp": [{"HostIp": "127.0.0.1", "HostPort": str(ZENOH_PORT)}],
        "8000/tcp": [{"HostIp": "127.0.0.1", "HostPort": str(REST_PORT)}],
    }
    assert _published("service") == {
        "14550/udp": [{"HostIp": "127.0.0.1", "HostPort": str(MAVLINK_PORT)}]
    }
    # a one-off container of the image makes no volume either
    one_off = run(["docker", "compose", "-p", PROJECT, *OPEN, "run", "--rm", "--no-deps",
                   "sim", "--help"], 120)  # fmt: skip
    assert one_off.returncode == 0, one_off.stderr
    created = set(docker("volume", "ls", "-q").split()) - volumes_before
    assert created == {f"{PROJECT}_calibration"}
    mounts = {
        svc: [m["Type"] for m in inspect(container_id(svc), "{{json .Mounts}}")]
        for svc in ("service", "sim")
    }
    assert sorted(mounts["service"]) == ["bind", "volume"]
    assert mounts["sim"] == []


def test_ports_open_by_setting_the_publish_variables() -> None:
    env = {**os.environ, "ZENOH_PUBLISH": "0.0.0.0:7447", "MAVLINK_PUBLISH": "192.0.2.7:14550"}
    done = subprocess.run(
        ["docker", "compose", "-p", PROJECT, *OPEN, "config", "--format", "json"],
        capture_output=True, text=True, timeout=60, env=env, check=True,
    )  # fmt: skip
    services = json.loads(done.stdout)["services"]
    router = {p["target"]: (p["host_ip"], p["published"]) for p in services["router"]["ports"]}
    assert router == {7447: ("0.0.0.0", "7447"), 8000: ("127.0.0.1", "8000")}
    [mavlink] = services["service"]["ports"]
    assert (mavlink["host_ip"], mavlink["published"], mavlink["protocol"]) == (
        "192.0.2.7",
        "14550",
        "udp",
    )


class Homed:
    """The homed poses of vive1 as the host sees them, and the simulator's goto."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.poses: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber("tracker/vive1/homed", self._on_pose)

    def _on_pose(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.poses.append(json.loads(sample.payload.to_bytes()))
            self._cond.notify_all()

    def goto(self, x: float, y: float, z: float) -> list[dict[str, Any]]:
        """Send the simulator to (x, y, z) in F_c; the 50 poses after 20 that may be in flight."""
        body = json.dumps({"position": {"x": x, "y": y, "z": z}})
        replies = list(self.session.get("tracker/vive1/sim/goto", payload=body, timeout=10))
        assert [r.ok is not None for r in replies] == [True], "one ok reply from the sim"
        with self._cond:
            first = len(self.poses) + 20
            assert self._cond.wait_for(lambda: len(self.poses) >= first + 50, timeout=30)
            return self.poses[first : first + 50]


@pytest.fixture()
def homed() -> Iterator[Homed]:
    with zenoh.open(client_config(None, ENDPOINT)) as session:
        yield Homed(session)


def test_teach_three_points_from_the_host(homed: Homed) -> None:
    wait_status(lambda doc: doc["tracking"] == "ok")
    assert host_cli("reset")[0] == 0
    for point, target in enumerate([(0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.2, 0.3, 0.0)], 1):
        homed.goto(*target)
        code, reply, err = host_cli("teach", "--timeout", "30")
        assert code == 0, err
        assert reply["point"] == point
    assert wait_status(lambda doc: True)["home_done"] is True
    # the pose comes out in the taught frame: where the simulator was sent
    poses = homed.goto(0.1, 0.2, 0.05)
    assert all(p["frame"] == "homed" for p in poses)
    mean = np.mean([[p["position"][a] for a in "xyz"] for p in poses], axis=0)
    assert np.linalg.norm(mean - [0.1, 0.2, 0.05]) < 1e-3, mean

    rest = json.loads(_http("/tracker/vive1/status"))
    assert [answer["value"]["home_done"] for answer in rest] == [True]


def _http(path: str) -> bytes:
    with urllib.request.urlopen(f"http://127.0.0.1:{REST_PORT}{path}", timeout=30) as answer:
        body: bytes = answer.read()
        return body


def test_calibration_survives_down_and_up() -> None:
    on_volume = json.loads(exec_in_service("cat", "/var/lib/tracker-homing/vive1.json").stdout)
    assert on_volume["tracker"] == "vive1" and on_volume["homing"] is not None
    compose("down")  # keeps the volume
    started = time.time()
    compose("up", "-d")
    wait_health("healthy", started)
    status = wait_status(lambda doc: doc["tracking"] == "ok")
    assert status["home_done"] is True
    code, served, _ = host_cli("calibration")
    assert code == 0
    assert served == on_volume


# --- 3. health ---------------------------------------------------------------------------


def test_router_down_is_reported_not_fatal() -> None:
    compose("stop", "router")
    wait_for(lambda: "zenoh link down" in health_line()[1] or None, "link down", 60)
    down_at = time.time()
    code, line = health_line()
    assert code == 0, line

    def passed_with_link_down() -> dict[str, Any] | None:
        status, fresh = checks_since(down_at)
        passed = [e for e in fresh if e["ExitCode"] == 0 and "zenoh link down" in e["Output"]]
        return passed[-1] if passed and status == "healthy" else None

    wait_for(passed_with_link_down, "a passed check with the link down")
    compose("start", "router")
    wait_for(lambda: "zenoh link up" in health_line()[1] or None, "link up", 60)
    wait_status(lambda doc: doc["tracking"] == "ok")


def test_frozen_service_is_unhealthy_killed_one_restarts() -> None:
    pid = json.loads(exec_in_service("cat", HEALTH_FILE).stdout)["pid"]
    assert exec_in_service("sh", "-c", f"kill -STOP {pid}").returncode == 0
    try:
        checks = wait_health("unhealthy", time.time() + 5.0)
        assert any("is stalled or has stopped" in e["Output"] for e in checks), checks
    finally:
        exec_in_service("sh", "-c", f"kill -CONT {pid}")
    wait_health("healthy", time.time())

    restarts = inspect(container_id("service"), "{{.RestartCount}}")
    exec_in_service("sh", "-c", f"kill -KILL {pid}")
    wait_for(
        lambda: inspect(container_id("service"), "{{.RestartCount}}") == restarts + 1 or None,
        "restart",
    )
    wait_health("healthy", time.time())
    assert wait_status(lambda doc: doc["tracking"] == "ok")["home_done"] is True


# --- 4. the secure overlay ---------------------------------------------------------------


def test_secure_overlay_roles(tmp_path: Path) -> None:
    started = time.time()
    compose("up", "-d", files=SECURE)
    wait_health("healthy", started)  # the health check needs no credentials
    viewer, operator = SECURE_DIR / "viewer.json5", SECURE_DIR / "operator.json5"
    wait_status(lambda doc: doc["tracking"] == "ok", config=viewer)

    code, _, err = host_cli("status", "--timeout", "5")
    assert code != 0 and "cannot reach" in err, "no credentials: cannot connect"
    wrong = tmp_path / "wrong.json5"
    wrong.write_text(viewer.read_text().replace("EXAMPLE-ONLY-viewer-pw", "not-the-password"))
    code, _, err = host_cli("status", "--timeout", "5", config=wrong)
    assert code != 0 and "cannot reach" in err, "wrong password: cannot connect"

    before = wait_status(lambda doc: True, config=viewer)
    code, _, err = host_cli("teach", "--timeout", "5", config=viewer)
    assert code != 0 and "no reply" in err, "a viewer's teach is dropped by the router"
    after = wait_status(lambda doc: True, config=viewer)
    assert after["pending"] is None and after["last_result"] == before["last_result"]
    assert after["teach_point_order"] == before["teach_point_order"] == 3
    code, reply, err = host_cli("teach", "--timeout", "30", config=operator)
    assert code == 0, err
    assert reply["point"] == 1


def test_secure_overlay_second_service_exits_2() -> None:
    """One service per tracker under the secure ACL: a second `serve` for vive1 (a one-off
    container of the same service, its secure config, the same router) stops at start."""
    second = run(
        ["docker", "compose", "-p", PROJECT, *SECURE, "run", "--rm", "--no-deps", "-T",
         "service"],
        180,
    )  # fmt: skip
    assert second.returncode == 2, second.stdout + second.stderr
    assert "tracker/vive1 is already served by Zenoh id" in second.stderr, second.stderr
    code, status, err = host_cli("status", "--timeout", "5", config=SECURE_DIR / "viewer.json5")
    assert code == 0, err  # one service answers: the first one, still serving
    assert status["tracker"] == "vive1"


# --- 5. nothing left ---------------------------------------------------------------------


def test_down_v_leaves_nothing() -> None:
    compose("down", "-v", files=SECURE)
    label = f"label=com.docker.compose.project={PROJECT}"
    assert docker("ps", "-aq", "--filter", label).split() == []
    assert docker("volume", "ls", "-q", "--filter", label).split() == []
    assert docker("network", "ls", "-q", "--filter", label).split() == []
