"""Zenoh session configurations of the service and of the command-line clients."""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

from .settings import DEFAULT_ENDPOINT

# Reconnect attempts every 0.2 s at first, backing off to 1 s at most.
RECONNECT = {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 1.5}


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    config.insert_json5(key, json.dumps(value))


def _from_file(path: Path) -> zenoh.Config:
    config: zenoh.Config = zenoh.Config.from_file(str(path))
    return config


def service_config(
    mode: str | None,
    listen: list[str],
    connect: list[str],
    config_file: Path | None = None,
) -> zenoh.Config:
    """The service's Zenoh config: ``config_file`` (or the embedded default), then options.

    Embedded default: peer mode listening on tcp/127.0.0.1:7447, multicast scouting
    off. In client mode the session waits for its router forever and reconnects.
    """
    if config_file is None:
        config: zenoh.Config = zenoh.Config()
        _insert(config, "scouting/multicast/enabled", False)
        mode = mode or "peer"
        listen = listen or ([DEFAULT_ENDPOINT] if mode != "client" else [])
    else:
        config = _from_file(config_file)
    if mode is not None:
        _insert(config, "mode", mode)
    if listen:
        _insert(config, "listen/endpoints", listen)
    if connect:
        _insert(config, "connect/endpoints", connect)
    effective_mode = json.loads(config.get_json("mode") or '"peer"')
    if effective_mode == "client":
        # wait for the router at start, and come back quickly once it returns
        _insert(config, "connect/timeout_ms", -1)
        _insert(config, "connect/exit_on_failure", False)
        _insert(config, "connect/retry", RECONNECT)
    return config


def client_config(
    connect: list[str] | None,
    timeout_s: float,
    config_file: Path | None = None,
    *,
    wait: bool = False,
) -> zenoh.Config:
    """A client-mode config for the CLI (``config_file`` first, e.g. for credentials).

    It fails to open after ``timeout_s`` without a router or peer, or waits for one
    when ``wait`` is set (long-running commands such as ``watch``).
    """
    config: zenoh.Config = zenoh.Config() if config_file is None else _from_file(config_file)
    _insert(config, "mode", "client")
    _insert(config, "scouting/multicast/enabled", False)
    if connect or config_file is None:
        _insert(config, "connect/endpoints", connect or [DEFAULT_ENDPOINT])
    _insert(config, "connect/timeout_ms", -1 if wait else max(1, int(timeout_s * 1000)))
    return config
