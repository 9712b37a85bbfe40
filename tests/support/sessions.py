"""Zenoh test infrastructure: configs, sessions, a router subprocess, collectors, queries.

Everything is real Zenoh over tcp/127.0.0.1 with multicast scouting off. Waits are
event-based with explicit timeouts and fail with an AssertionError that says what
was awaited.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import zenoh

from tracker_homing.io.zenoh_config import WAIT_FOREVER, build_config
from tracker_homing.io.zenoh_config import Mode as Mode

from .processes import in_test_body, started

T = TypeVar("T")

TESTS_DIR = Path(__file__).resolve().parent
ROUTER_MAIN = TESTS_DIR / "router_main.py"
ROUTER_READY = "ROUTER READY"
ROUTER_FAILED = "ROUTER FAILED"

DEFAULT_CLIENT_CONNECT_TIMEOUT_MS = 5000


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    """``tcp/HOST:PORT``."""
    return f"tcp/{host}:{port}"


def zenoh_config(
    mode: Mode = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    connect_timeout_ms: int | None = None,
    gossip: bool | None = None,
    fast_retry: bool = True,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config for tests, from the package's one builder: multicast scouting off,
    exactly these endpoints.

    ``listen``/``connect`` replace the defaults (a peer no longer listens on a random
    port of every interface). A client fails to open after ``connect_timeout_ms``
    (default 5000) when no router answers; ``-1`` waits forever. Peers keep zenoh's
    default (open at once, connect in the background). ``fast_retry`` reconnects
    within ~1 s after a router restart. ``gossip`` None keeps zenoh's default
    (on for peers and routers). ``extra`` maps config paths to JSON values, applied last.
    """
    if connect_timeout_ms is None and mode == "client":
        connect_timeout_ms = DEFAULT_CLIENT_CONNECT_TIMEOUT_MS
    timeout_s = None
    if connect_timeout_ms is not None:
        timeout_s = WAIT_FOREVER if connect_timeout_ms < 0 else connect_timeout_ms / 1000
    settings: dict[str, Any] = {}
    if gossip is not None:
        settings["scouting/gossip/enabled"] = gossip
    settings.update(extra or {})
    return build_config(
        mode,
        listen,
        connect,
        connect_timeout_s=timeout_s,
        reconnect=fast_retry,
        extra=settings,
    )


@contextlib.contextmanager
def open_session(
    mode: Mode = "client",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    **kwargs: Any,
) -> Iterator[zenoh.Session]:
    """Open a session with :func:`zenoh_config` and always close it."""
    session = zenoh.open(zenoh_config(mode, listen, connect, **kwargs))
    try:
        yield session
    finally:
        session.close()


class SessionFactory(Protocol):
    """The ``zsession`` fixture: opens a session closed after the test."""

    def __call__(
        self,
        mode: Mode = "client",
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        **kwargs: Any,
    ) -> zenoh.Session: ...


def is_matching(publisher: zenoh.Publisher) -> bool:
    """``Publisher.matching_status`` is a MatchingStatus at runtime (the stub says bool)."""
    status: Any = publisher.matching_status
    return bool(status.matching)


def wait_until(
    predicate: Callable[[], T],
    timeout_s: float = 10.0,
    interval_s: float = 0.01,
    what: str = "condition",
) -> T:
    """Poll ``predicate`` until it returns a truthy value (returned) or fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)


# ---------------------------------------------------------------------- router process
class RouterProcess:
    """A Zenoh router in a separate Python process (``support/router_main.py``) on a fixed port.

    The port is kept across :meth:`restart`. Output (stdout and stderr, Rust logs
    included) is drained by a thread into :attr:`output` (last 2000 lines).
    """

    def __init__(
        self,
        port: int | None = None,
        *,
        host: str = "127.0.0.1",
        scheme: str = "tcp",
        config_file: str | Path | None = None,
        overrides: Mapping[str, Any] | None = None,
        ready_timeout_s: float = 20.0,
        stop_timeout_s: float = 5.0,
        env: Mapping[str, str] | None = None,
    ) -> None:
        self.port = port if port is not None else free_port(host)
        self.host = host
        self.scheme = scheme
        self.config_file = config_file
        self.overrides = dict(overrides or {})
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self._test_owned = in_test_body()  # a fixture's router stays the fixture's on restart
        self.env = dict(env) if env is not None else None
        self.output: collections.deque[str] = collections.deque(maxlen=2000)
        self.returncode: int | None = None
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()

    @property
    def endpoint(self) -> str:
        """``SCHEME/127.0.0.1:PORT`` (``tcp`` unless told otherwise, e.g. ``tls``)."""
        return f"{self.scheme}/{self.host}:{self.port}"

    @property
    def pid(self) -> int | None:
        """The router's process id while it runs."""
        return self._proc.pid if self._proc is not None else None

    def is_running(self) -> bool:
        """True while the process is alive."""
        return self._proc is not None and self._proc.poll() is None

    def command(self) -> list[str]:
        """The router's command line."""
        cmd = [sys.executable, str(ROUTER_MAIN), "--listen", self.endpoint, "--stop-on-stdin-eof"]
        if self.config_file is not None:
            cmd += ["--config", str(self.config_file)]
        for path, value in self.overrides.items():
            cmd += ["--set", f"{path}={json.dumps(value)}"]
        return cmd

    def start(self) -> RouterProcess:
        """Start the router and wait for its ready line (``ready_timeout_s``)."""
        if self.is_running():
            raise RuntimeError("router already running")
        self._ready.clear()
        self.returncode = None
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        proc = started(
            subprocess.Popen(
                self.command(),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                bufsize=1,
                env=env,
            ),
            owned=self._test_owned,
        )
        self._proc = proc
        self._reader = threading.Thread(target=self._drain, args=(proc,), daemon=True)
        self._reader.start()
        deadline = time.monotonic() + self.ready_timeout_s
        while not self._ready.wait(0.05):
            if proc.poll() is not None or time.monotonic() >= deadline:
                failed = proc.poll() is not None
                self.stop()
                reason = "exited" if failed else f"was not ready after {self.ready_timeout_s:g} s"
                raise RuntimeError(
                    f"router on {self.endpoint} {reason}; output:\n" + "\n".join(self.output)
                )
        return self

    def _drain(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            line = line.rstrip("\n")
            self.output.append(line)
            if line.startswith(ROUTER_READY):
                self._ready.set()

    def stop(self) -> int | None:
        """SIGTERM, then SIGKILL after ``stop_timeout_s``; returns the exit code."""
        proc, self._proc = self._proc, None
        if proc is None:
            return self.returncode
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(self.stop_timeout_s)
        self._finish(proc)
        return self.returncode

    def kill(self) -> int | None:
        """SIGKILL at once (an abrupt router loss)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return self.returncode
        if proc.poll() is None:
            proc.kill()
            proc.wait(self.stop_timeout_s)
        self._finish(proc)
        return self.returncode

    def _finish(self, proc: subprocess.Popen[str]) -> None:
        self.returncode = proc.returncode
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        if self._reader is not None:
            self._reader.join(self.stop_timeout_s)
            self._reader = None
        if proc.stdout is not None:
            proc.stdout.close()

    def restart(self) -> RouterProcess:
        """Stop and start again on the same port."""
        self.stop()
        return self.start()

    def __enter__(self) -> RouterProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---------------------------------------------------------------------- collector
@dataclass(frozen=True)
class Received:
    """One received sample: key, payload bytes, encoding and kind (``PUT``/``DELETE``)."""

    key: str
    payload: bytes
    encoding: str
    kind: str

    def json(self) -> Any:
        """The payload parsed as JSON."""
        return json.loads(self.payload)

    def text(self) -> str:
        """The payload as UTF-8 text."""
        return self.payload.decode("utf-8", errors="replace")


class Collector:
    """Subscribes to ``key`` and keeps the last ``capacity`` samples (a ring), thread-safe.

    The callback only enqueues. ``liveliness=True`` subscribes to liveliness tokens
    instead (``history=True``: tokens already present are reported). Counts run from
    creation or the last :meth:`clear`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        capacity: int = 100_000,
        liveliness: bool = False,
    ) -> None:
        self.key = key
        self._items: collections.deque[Received] = collections.deque(maxlen=capacity)
        self._total = 0
        self._cond = threading.Condition()
        if liveliness:
            self._sub = session.liveliness().declare_subscriber(key, self._on_sample, history=True)
        else:
            self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        kind = "DELETE" if sample.kind == zenoh.SampleKind.DELETE else "PUT"
        item = Received(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), kind)
        with self._cond:
            self._items.append(item)
            self._total += 1
            self._cond.notify_all()

    @property
    def count(self) -> int:
        """Samples received since creation or :meth:`clear` (including those the ring dropped)."""
        with self._cond:
            return self._total

    def items(self) -> list[Received]:
        """A snapshot of the samples kept."""
        with self._cond:
            return list(self._items)

    def values(self) -> list[Any]:
        """The kept payloads parsed as JSON."""
        return [item.json() for item in self.items()]

    def latest(self) -> Received | None:
        """The last sample, if any."""
        with self._cond:
            return self._items[-1] if self._items else None

    def mark(self) -> int:
        """The current count, to pass as ``start`` to :meth:`wait_for_match`."""
        return self.count

    def clear(self) -> None:
        """Forget everything received so far."""
        with self._cond:
            self._items.clear()
            self._total = 0

    def wait_for(self, count: int, timeout_s: float = 10.0) -> list[Received]:
        """Wait until ``count`` samples have arrived; return the kept samples."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._total >= count, timeout=timeout_s):
                raise AssertionError(
                    f"timed out after {timeout_s:g} s waiting for {count} samples on "
                    f"{self.key}: got {self._total}"
                )
            return list(self._items)

    def wait_for_match(
        self,
        predicate: Callable[[Received], bool],
        timeout_s: float = 10.0,
        *,
        start: int = 0,
        what: str = "a matching sample",
    ) -> Received:
        """Wait for the first sample (numbered from ``start``, see :meth:`mark`) that matches.

        ``predicate`` runs under the collector's lock: keep it quick.
        """
        deadline = time.monotonic() + timeout_s
        next_index = start
        with self._cond:
            while True:
                first_kept = self._total - len(self._items)
                skip = max(next_index, first_kept) - first_kept
                for i, item in enumerate(self._items):
                    if i >= skip and predicate(item):
                        return item
                next_index = self._total
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    raise AssertionError(
                        f"timed out after {timeout_s:g} s waiting for {what} on {self.key} "
                        f"({self._total} samples seen)"
                    )
                self._cond.wait(remaining)

    def close(self) -> None:
        """Undeclare the subscriber."""
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()

    def __enter__(self) -> Collector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------- queries
def _decode(payload: bytes) -> Any:
    try:
        return json.loads(payload)
    except ValueError:
        return payload.decode("utf-8", errors="replace")


def get_json(
    session: zenoh.Session,
    key: str,
    payload: Any = None,
    timeout_s: float = 5.0,
) -> list[tuple[bool, Any]]:
    """Query ``key`` (a selector, ``key?a=1`` allowed); return ``(ok, json)`` per reply.

    ``ok`` is False for an error reply (``reply_err``). ``payload`` bytes/str are sent
    as they are; anything else is sent as JSON (``application/json``). A reply that is
    not JSON comes back as its text. Returns when every queryable has answered or
    after ``timeout_s``.
    """
    kwargs: dict[str, Any] = {"timeout": timeout_s}
    if payload is not None:
        if isinstance(payload, bytes | str):
            kwargs["payload"] = payload
        else:
            kwargs["payload"] = json.dumps(payload)
            kwargs["encoding"] = zenoh.Encoding.APPLICATION_JSON
    out: list[tuple[bool, Any]] = []
    for reply in session.get(key, **kwargs):
        if reply.ok is not None:
            out.append((True, _decode(reply.ok.payload.to_bytes())))
        elif reply.err is not None:
            out.append((False, _decode(reply.err.payload.to_bytes())))
    return out


def get_json_when_ready(
    session: zenoh.Session,
    key: str,
    payload: Any = None,
    timeout_s: float = 10.0,
    query_timeout_s: float = 2.0,
) -> list[tuple[bool, Any]]:
    """Repeat :func:`get_json` until some reply comes (a queryable takes a moment to be known).

    Only for idempotent queries: a query may reach the queryable more than once.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        replies = get_json(session, key, payload, timeout_s=query_timeout_s)
        if replies:
            return replies
        if time.monotonic() >= deadline:
            raise AssertionError(f"no reply on {key} within {timeout_s:g} s")
        time.sleep(0.02)
