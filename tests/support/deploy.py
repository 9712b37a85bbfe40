"""Helpers for the deploy/security tests: a router subprocess and role-playing client sessions.

The router is a zenoh-python session in router mode run by ``router_main.py`` from one
of the committed configs in ``deploy/zenoh``; only the listener (and, for the secure config,
the dictionary path) are overridden, the way ``zenohd --cfg`` would.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from tracker_homing.io.zenoh_config import build_config

from .sessions import RouterProcess

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
ZENOH_DIR = DEPLOY / "zenoh"
SECURE_DIR = ZENOH_DIR / "secure"
CREDENTIALS = SECURE_DIR / "credentials.txt"

WAIT_S = 5.0
"""Upper bound of every wait in these tests, seconds (they normally take milliseconds)."""


@contextmanager
def router(
    config: Path, overrides: dict[str, Any] | None = None, scheme: str = "tcp"
) -> Iterator[RouterProcess]:
    """Run ``config`` as a router on a free port of 127.0.0.1 for the ``with`` block."""
    with RouterProcess(scheme=scheme, config_file=config, overrides=overrides) as proc:
        yield proc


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
