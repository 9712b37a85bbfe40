"""Shared pytest fixtures: a Zenoh router subprocess and a session factory."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

import pytest
import zenoh

from zenoh_support import Mode, RouterProcess, SessionFactory, open_session


@pytest.fixture
def router() -> Iterator[RouterProcess]:
    """A Zenoh router (separate process) on a free port of 127.0.0.1, stopped after the test."""
    proc = RouterProcess()
    proc.start()
    try:
        yield proc
    finally:
        proc.stop()


@pytest.fixture
def zsession() -> Iterator[SessionFactory]:
    """Factory: ``zsession("client", connect=[router.endpoint])``; sessions close after the test."""
    with contextlib.ExitStack() as stack:

        def factory(
            mode: Mode = "client",
            *,
            listen: Sequence[str] = (),
            connect: Sequence[str] = (),
            **kwargs: Any,
        ) -> zenoh.Session:
            return stack.enter_context(open_session(mode, listen, connect, **kwargs))

        yield factory
