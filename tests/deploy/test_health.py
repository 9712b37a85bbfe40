"""Health = the process serves its trackers; the Zenoh link is reported, not fatal.

A real `tracker-homing serve --health-file` in client mode behind a real router process;
`tracker-homing health` (the image's HEALTHCHECK) run as a subprocess against its file.
The router is stopped and restarted (healthy throughout, the link shown down then up),
the service is frozen with SIGSTOP (unhealthy: stale file, healthy again after SIGCONT),
SIGKILLed (unhealthy) and stopped cleanly (unhealthy: the file is gone).
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from support.processes import LoggedProcess
from support.service import ServiceProcess, run_cli
from support.sessions import RouterProcess, wait_until
from tracker_homing.io.health import Health, check_health

pytestmark = pytest.mark.timeout(180)
WAIT_S = 30.0
MAX_AGE_S = 2.0


def health_cli(path: Path, *extra: str) -> tuple[int, str]:
    """`tracker-homing health --file PATH`: (exit code, the one line it printed)."""
    code, out, err = run_cli("health", "--file", str(path), "--max-age-s", f"{MAX_AGE_S}", *extra)
    text = (str(out or "") + err).strip()
    assert len(text.splitlines()) == 1, text
    return code, text


def written(path: Path) -> Health | None:
    try:
        return Health.model_validate_json(path.read_bytes())
    except (OSError, ValueError):
        return None


def wait_written(path: Path, predicate: Callable[[Health], object], what: str) -> Health:
    """The first health document in ``path`` that satisfies ``predicate``."""

    def matching() -> Health | None:
        doc = written(path)
        return doc if doc is not None and predicate(doc) else None

    found = wait_until(matching, WAIT_S, what=what)
    assert found is not None
    return found


@pytest.fixture()
def router() -> Iterator[RouterProcess]:
    proc = RouterProcess().start()
    try:
        yield proc
    finally:
        proc.stop()


def client_service(folder: Path, router: RouterProcess, *trackers: str) -> ServiceProcess:
    args = ["--mode", "client", "--connect", router.endpoint]
    args += ["--health-file", str(folder / "health.json")]
    for tracker in trackers:
        args += ["--tracker", tracker]
    return ServiceProcess(folder, args, listen=False)


def test_router_down_is_reported_not_fatal(tmp_path: Path, router: RouterProcess) -> None:
    path = tmp_path / "health.json"
    with client_service(tmp_path, router, "vive1", "vive2") as service:
        assert service.proc is not None
        doc = wait_written(path, lambda h: h.zenoh.routers, "link up")
        assert doc.pid == service.proc.pid
        assert set(doc.trackers) == {"vive1", "vive2"}
        assert all(t.served and t.tracking == "never" for t in doc.trackers.values())
        code, line = health_cli(path, "--tracker", "vive1", "--tracker", "vive2")
        assert code == 0, line
        assert line.startswith("healthy: serving vive1") and "zenoh link up: 1 router" in line

        router.kill()
        wait_written(path, lambda h: not h.zenoh.routers, "link down")
        code, line = health_cli(path)
        assert code == 0, line  # still serving its trackers: healthy
        assert "zenoh link down" in line

        router.start()  # same port: the service reconnects by itself
        wait_written(path, lambda h: h.zenoh.routers, "link up again")
        code, line = health_cli(path)
        assert code == 0 and "zenoh link up" in line, line
        # the file is rewritten every second: a later write carries a later time
        first = wait_written(path, lambda h: True, "a write")
        wait_written(path, lambda h: h.time > first.time, "a later write")


def test_expected_tracker_not_served_is_unhealthy(tmp_path: Path, router: RouterProcess) -> None:
    path = tmp_path / "health.json"
    with client_service(tmp_path, router, "vive1"):
        wait_written(path, lambda h: True, "a write")
        code, line = health_cli(path, "--tracker", "vive9")
        assert code == 1
        assert line == "unhealthy: vive9 is not served by this service"


def test_hung_or_dead_service_is_unhealthy(tmp_path: Path, router: RouterProcess) -> None:
    path = tmp_path / "health.json"
    service = client_service(tmp_path, router, "vive1").start()
    try:
        assert service.proc is not None
        pid = service.proc.pid
        wait_written(path, lambda h: True, "a write")
        assert health_cli(path)[0] == 0

        os.kill(pid, signal.SIGSTOP)  # a hung process: alive, but it does nothing
        try:
            wait_until(lambda: not check_health(path, max_age_s=MAX_AGE_S)[0], WAIT_S)
            code, line = health_cli(path)
            assert code == 1
            assert "is stalled or has stopped" in line and f"pid {pid}" in line
        finally:
            os.kill(pid, signal.SIGCONT)
        wait_until(lambda: check_health(path, max_age_s=MAX_AGE_S)[0], WAIT_S, what="recovery")
        assert health_cli(path)[0] == 0

        service.kill()  # a crash leaves the last file behind, which goes stale
        assert path.exists()
        wait_until(lambda: not check_health(path, max_age_s=MAX_AGE_S)[0], WAIT_S)
        assert health_cli(path)[0] == 1

        service.start()  # the restarted service replaces the stale file at once
        assert health_cli(path)[0] == 0
    finally:
        assert service.stop() == 0
    # a clean stop removes the file: a stopped service is not healthy
    assert not path.exists()
    code, line = health_cli(path)
    assert code == 1 and line.startswith(f"unhealthy: no health file {path}")


def test_unwritable_health_file_fails_the_start(tmp_path: Path, router: RouterProcess) -> None:
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("a file where a folder should be")
    args = ["--mode", "client", "--connect", router.endpoint]
    args += ["--health-file", str(blocked / "health.json")]
    process = LoggedProcess(ServiceProcess(tmp_path, args, listen=False).command_line())
    line = process.wait_for_log("cannot serve", WAIT_S)
    assert process.proc.wait(WAIT_S) == 2  # a configuration error
    assert "not-a-folder" in line
    assert "Traceback" not in process.log()


def _health_doc(**changes: object) -> dict[str, object]:
    doc: dict[str, object] = {
        "format": "tracker-homing/health",
        "version": 1,
        "pid": 7,
        "time": 1000.0,
        "interval_s": 1.0,
        "trackers": {"vive1": {"served": True, "tracking": "ok", "home_done": True}},
        "zenoh": {"zid": "ab", "routers": ["cd"], "peers": []},
    }
    doc.update(changes)
    return doc


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"", "is not a health file: document: Invalid JSON"),
        (b"[1, 2]", "is not a health file: document: Input should be an object"),
        (json.dumps(_health_doc(format="other")).encode(), "is not a health file: format:"),
        (json.dumps(_health_doc(version=2)).encode(), "is not a health file: version:"),
        (json.dumps(_health_doc(time="soon")).encode(), "is not a health file: time:"),
        (b" " * (1 << 20) + b"{}", "is not a health file: larger than 1 MiB"),
        (json.dumps(_health_doc(trackers={})).encode(), "unhealthy: no tracker is served"),
        (
            json.dumps(
                _health_doc(trackers={"vive1": {"served": False, "error": "RuntimeError: x"}})
            ).encode(),
            "unhealthy: vive1 is not served: RuntimeError: x",
        ),
    ],
)
def test_check_refuses_what_is_not_a_fresh_health_file(
    tmp_path: Path, content: bytes, expected: str
) -> None:
    path = tmp_path / "health.json"
    path.write_bytes(content)
    healthy, line = check_health(path, max_age_s=5.0, now=1000.5)
    assert not healthy
    assert expected in line, line
    assert line.startswith("unhealthy: ") and "\n" not in line


@pytest.mark.parametrize(("now", "healthy"), [(1004.9, True), (1005.1, False), (994.0, False)])
def test_check_ages_the_file_by_its_own_time(tmp_path: Path, now: float, healthy: bool) -> None:
    path = tmp_path / "health.json"
    path.write_text(json.dumps(_health_doc()))
    os.utime(path, (time.time(), time.time()))  # the file's mtime plays no part
    ok, line = check_health(path, max_age_s=5.0, now=now)
    assert ok is healthy, line
    if healthy:
        assert line == (
            "healthy: serving vive1 (tracking ok, homed); zenoh link up: 1 router(s); "
            "pid 7, written 4.9 s ago"
        )
