"""Helpers for the deploy/security tests: a router subprocess and role-playing client sessions.

The router is a zenoh-python session in router mode run by ``router_main.py`` from one
of the committed configs in ``deploy/zenoh``; only the listener (and, for the secure config,
the dictionary path) are overridden, the way ``zenohd --cfg`` would.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from tracker_homing.io.zenoh_config import build_config

from .sessions import free_port

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
ZENOH_DIR = DEPLOY / "zenoh"
SECURE_DIR = ZENOH_DIR / "secure"
ROUTER_MAIN = Path(__file__).with_name("router_main.py")
CREDENTIALS = SECURE_DIR / "credentials.txt"

WAIT_S = 5.0
"""Upper bound of every wait in these tests, seconds (they normally take milliseconds)."""


class RouterProcess:
    """A router subprocess listening on ``endpoint``; stop it with :meth:`stop`."""

    def __init__(self, config: Path, endpoint: str, overrides: dict[str, Any]) -> None:
        args = [sys.executable, str(ROUTER_MAIN), "--config", str(config), "--stop-on-stdin-eof"]
        settings: dict[str, Any] = {"listen/endpoints": [endpoint], **overrides}
        for path, value in settings.items():
            args += ["--set", f"{path}={json.dumps(value)}"]
        self.endpoint = endpoint
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        lines: queue.Queue[str] = queue.Queue()
        assert self.proc.stdout is not None
        stdout = self.proc.stdout

        def read_first_line() -> None:
            lines.put(stdout.readline())

        threading.Thread(target=read_first_line, daemon=True).start()
        try:
            first = lines.get(timeout=3 * WAIT_S)
        except queue.Empty:
            self.stop()
            raise RuntimeError("router did not report READY in time") from None
        if not first.startswith("ROUTER READY"):
            self.stop()
            raise RuntimeError(f"router failed to start: {first.strip()}")

    def stop(self) -> None:
        """Close stdin (the router then closes its session) and reap the process."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=WAIT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=WAIT_S)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


@contextmanager
def router(
    config: Path, overrides: dict[str, Any] | None = None, scheme: str = "tcp"
) -> Iterator[RouterProcess]:
    """Run ``config`` as a router on a free port of 127.0.0.1 for the ``with`` block."""
    proc = RouterProcess(config, f"{scheme}/127.0.0.1:{free_port()}", overrides or {})
    try:
        yield proc
    finally:
        proc.stop()


def secure_router_overrides() -> dict[str, Any]:
    """Overrides that make the secure router config runnable from the repository."""
    return {"transport/auth/usrpwd/dictionary_file": str(CREDENTIALS)}


def client_config(
    config_file: Path | None, endpoint: str, overrides: dict[str, Any] | None = None
) -> zenoh.Config:
    """Load a client config (or an empty one) and point it at ``endpoint``; fail fast.

    Built by the package's one builder; ``overrides`` map config paths to JSON values.
    """
    return build_config(
        "client",
        (),
        [endpoint],
        config_file,
        connect_timeout_s=0.0,
        extra=overrides,
    )


def open_role(role: str, endpoint: str, overrides: dict[str, Any] | None = None) -> zenoh.Session:
    """Open a client session with the credentials of ``deploy/zenoh/secure/<role>.json5``."""
    return zenoh.open(client_config(SECURE_DIR / f"{role}.json5", endpoint, overrides))


class Inbox:
    """Thread-safe record of payloads received by a callback, with waits on content."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.items: list[str] = []

    def add(self, item: str) -> None:
        with self._cond:
            self.items.append(item)
            self._cond.notify_all()

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Subscriber callback: record the payload as text."""
        self.add(sample.payload.to_string())

    def wait_for(self, item: str, timeout: float = WAIT_S) -> bool:
        """Wait until ``item`` has been received."""
        with self._cond:
            return self._cond.wait_for(lambda: item in self.items, timeout=timeout)

    def snapshot(self) -> list[str]:
        with self._cond:
            return list(self.items)


def get_replies(
    session: zenoh.Session, selector: str, timeout: float = 2.0
) -> list[tuple[bool, str]]:
    """Run a get and collect ``(ok, payload)`` for every reply (ok=False: error reply)."""
    out: list[tuple[bool, str]] = []
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is not None:
            out.append((True, reply.ok.payload.to_string()))
        else:
            out.append((False, reply.err.payload.to_string()))
    return out


def get_until_replied(
    session: zenoh.Session, selector: str, timeout: float = WAIT_S
) -> list[tuple[bool, str]]:
    """Repeat a get until it is answered (declarations take a moment to propagate)."""
    deadline = time.monotonic() + timeout
    while True:
        replies = get_replies(session, selector, timeout=1.0)
        if replies or time.monotonic() >= deadline:
            return replies
        time.sleep(0.02)
