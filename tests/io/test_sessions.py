"""io/sessions: an open that zenoh refuses is reported with zenoh's reason, in time."""

from __future__ import annotations

import time

import pytest

from support.sessions import free_port, tcp_endpoint
from tracker_homing.io.client import client_config
from tracker_homing.io.sessions import OPEN_GRACE_S, NotOpened, open_interruptibly


def test_an_open_nobody_answers_fails_with_zenohs_reason_within_its_timeout() -> None:
    timeout_s = 1.0
    config = client_config([tcp_endpoint(free_port())], timeout_s)  # nobody listens there
    started = time.monotonic()
    with pytest.raises(NotOpened) as caught:
        open_interruptibly(config, timeout_s=timeout_s)
    took = time.monotonic() - started
    assert caught.value.kind == "failed" and caught.value.detail
    assert took < timeout_s + OPEN_GRACE_S + 2.0  # zenoh gave up first, as configured
