"""The service's health file, and the check that reads it (`tracker-homing health`).

Healthy means: this process serves its trackers. A thread of the service rewrites the
file every ``interval_s`` seconds (temp file + rename, so a reader never sees half a
file) with its pid, the time, each tracker's state taken from the tracker itself, and the
Zenoh link (routers and peers connected). A process that hangs or dies stops rewriting it,
so the file goes stale; a clean stop removes it. The Zenoh link is reported, never judged:
a client-mode service whose router is down still serves its trackers and gets back in by
itself when the router returns, and restarting it would not bring the router back.

The check reads a local file only (no Zenoh session), so it is cheap and needs no
credentials, which makes it fit for a container HEALTHCHECK or a systemd watchdog script.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

import orjson
from pydantic import BaseModel, ValidationError

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("tracker_homing")

MAX_HEALTH_FILE_BYTES = 1 << 20


class ServesStatus(Protocol):
    """A served tracker: its status document (contract §5, JSON) on demand."""

    def status(self) -> bytes: ...


class TrackerHealth(BaseModel):
    """One tracker: ``served`` when it answered for its state during this write."""

    served: bool
    tracking: str | None = None
    home_done: bool | None = None
    error: str | None = None


class ZenohLink(BaseModel):
    """The Zenoh ids of this session and of the routers and peers it is connected to."""

    zid: str
    routers: list[str]
    peers: list[str]


class Health(BaseModel):
    """The health file's document."""

    format: Literal["tracker-homing/health"] = "tracker-homing/health"
    version: Literal[1] = 1
    pid: int
    time: float
    """Unix time of this write [s]."""
    interval_s: float
    trackers: dict[str, TrackerHealth]
    zenoh: ZenohLink


def tracker_health(server: ServesStatus) -> TrackerHealth:
    """The tracker's health from its status; not served when it cannot give one."""
    try:
        status = orjson.loads(server.status())
    except Exception as exc:
        return TrackerHealth(served=False, error=f"{type(exc).__name__}: {exc}")
    return TrackerHealth(
        served=True, tracking=status.get("tracking"), home_done=status.get("home_done")
    )


class HealthFile:
    """Rewrites ``path`` every ``interval_s`` seconds until :meth:`close`, from a thread.

    The first write happens in the constructor, so an unwritable path fails the start
    (``OSError``) instead of showing up later as a stale file.
    """

    def __init__(
        self,
        path: Path,
        session: zenoh.Session,
        trackers: Mapping[str, ServesStatus],
        interval_s: float = 1.0,
    ) -> None:
        self.path = path
        self.interval_s = interval_s
        self._session = session
        self._trackers = trackers
        self._stop = threading.Event()
        self._tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        self.write()
        self._thread = threading.Thread(target=self._loop, name="health", daemon=True)
        self._thread.start()

    def document(self) -> Health:
        """The health of this process now."""
        info = self._session.info
        return Health(
            pid=os.getpid(),
            time=time.time(),
            interval_s=self.interval_s,
            trackers={tracker: tracker_health(s) for tracker, s in self._trackers.items()},
            zenoh=ZenohLink(
                zid=str(info.zid()),
                routers=[str(zid) for zid in info.routers_zid()],
                peers=[str(zid) for zid in info.peers_zid()],
            ),
        )

    def write(self) -> None:
        """Replace the file atomically (no fsync: it is rewritten every second anyway)."""
        self._tmp.write_text(self.document().model_dump_json(), "utf-8")
        os.replace(self._tmp, self.path)

    def _loop(self) -> None:
        failing = False
        while not self._stop.wait(self.interval_s):
            try:
                self.write()
            except Exception as exc:
                if not failing:  # once per failure streak, not every second
                    log.error("cannot write the health file %s: %s", self.path, exc)
                failing = True
            else:
                failing = False

    def close(self) -> None:
        """Stop rewriting and remove the file: a stopped service is not healthy."""
        self._stop.set()
        self._thread.join(timeout=2 * self.interval_s + 1.0)
        self.path.unlink(missing_ok=True)
        self._tmp.unlink(missing_ok=True)


def _link_text(link: ZenohLink) -> str:
    if not link.routers and not link.peers:
        return "zenoh link down: no router or peer connected (reported, not fatal)"
    parts = [f"{len(link.routers)} router(s)"] if link.routers else []
    parts += [f"{len(link.peers)} peer(s)"] if link.peers else []
    return f"zenoh link up: {', '.join(parts)}"


def _tracker_text(tracker: str, health: TrackerHealth) -> str:
    homed = "homed" if health.home_done else "not homed"
    return f"{tracker} (tracking {health.tracking}, {homed})"


def check_health(
    path: Path, *, max_age_s: float, expected: Sequence[str] = (), now: float | None = None
) -> tuple[bool, str]:
    """``(healthy, one line)`` for the health file at ``path``.

    Healthy: the file was written at most ``max_age_s`` seconds before ``now`` (unix
    time), every tracker in it is served, and it lists every tracker of ``expected``.
    """
    now = time.time() if now is None else now
    try:
        with path.open("rb") as file:
            data = file.read(MAX_HEALTH_FILE_BYTES + 1)
    except FileNotFoundError:
        return False, (
            f"unhealthy: no health file {path}: the service is not running, not serving yet "
            "(its Zenoh session is not open), or was started without --health-file"
        )
    except OSError as exc:
        return False, f"unhealthy: cannot read the health file {path}: {exc.strerror or exc}"
    if len(data) > MAX_HEALTH_FILE_BYTES:
        return False, f"unhealthy: {path} is not a health file: larger than 1 MiB"
    try:
        health = Health.model_validate_json(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "document"
        return False, f"unhealthy: {path} is not a health file: {where}: {first['msg']}"
    age = now - health.time
    if not -max_age_s <= age <= max_age_s:
        return False, (
            f"unhealthy: {path} was last written {age:.1f} s ago (max {max_age_s:g} s): "
            f"the service (pid {health.pid}) is stalled or has stopped; "
            f"{_link_text(health.zenoh)} when last written"
        )
    missing = [tracker for tracker in expected if tracker not in health.trackers]
    unserved = [tracker for tracker, t in health.trackers.items() if not t.served]
    if missing or unserved or not health.trackers:
        problems = [f"{t} is not served by this service" for t in missing]
        problems += [f"{t} is not served: {health.trackers[t].error}" for t in unserved]
        return False, f"unhealthy: {'; '.join(problems) or 'no tracker is served'}"
    served = ", ".join(_tracker_text(t, h) for t, h in health.trackers.items())
    return True, (
        f"healthy: serving {served}; {_link_text(health.zenoh)}; "
        f"pid {health.pid}, written {max(age, 0.0):.1f} s ago"
    )
