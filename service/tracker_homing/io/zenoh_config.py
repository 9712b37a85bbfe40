"""Zenoh session configurations: one builder for the service, the CLI, the simulator,
the demo and the tests, and the sentences that explain a Zenoh failure to a person.

Callers choose their policy (which endpoints by default, how long to wait for a peer);
:func:`build_config` only assembles it, and checks every endpoint and file first so that a
mistake becomes one clear sentence instead of a Rust error with a source path.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, MutableMapping, Sequence
from pathlib import Path
from typing import Any, Literal, get_args

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the service listens and the command line connects when told nothing else."""

Mode = Literal["peer", "client", "router"]
MODES: tuple[Mode, ...] = get_args(Mode)
WAIT_FOREVER = math.inf
"""``connect_timeout_s`` of a session that waits for its router or peer as long as it takes."""

RECONNECT = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 1.5}
"""Reconnect attempts every 0.1 s at first, backing off to 1 s at most."""

ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial")
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOST_PORT = re.compile(r"(?P<host>\[[0-9A-Fa-f:.%\w]+\]|[^\s:\[\]/?#]+):(?P<port>[0-9]{1,5})")
_CONFIG_SUFFIXES = (".json", ".json5", ".yaml", ".yml")
# " at /root/.cargo/git/checkouts/zenoh-.../orchestrator.rs:388." and the like
_RUST_LOCATION = re.compile(r"\s*\bat\s+\S+\.rs:\d+(?::\d+)?\.?")
# serde's 'Message { msg: "...", location: Some(Location { line: 1, column: 9 }) }'
_SERDE_MESSAGE = re.compile(
    r'Message \{ msg: "(?P<msg>.*?)", location: Some\(Location \{ line: (?P<line>\d+), '
    r"column: (?P<column>\d+) \}\) \}"
)


ZENOH_RUNTIME = "ZENOH_RUNTIME"
"""The environment variable Zenoh reads its thread pools' sizes from, once, when its first
session opens (a RON map such as ``(rx: (worker_threads: 8))``)."""
RX_WORKER_THREADS = 8
"""Zenoh receiving threads of the service (Zenoh's default: 2). When a peer that stopped
reading reaches the end of its lease, closing its TCP link blocks one of them for Zenoh's
hard-coded 10 s TCP linger; with 2, two frozen peers stop every raw sample for 10 s."""


class ZenohConfigError(ValueError):
    """A bad endpoint or Zenoh config file; the message is one sentence for a person."""


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error's text without Rust source locations (``orchestrator.rs:388``)."""
    text = _RUST_LOCATION.sub("", str(exc)).strip()
    text = _SERDE_MESSAGE.sub(r"\g<msg> (line \g<line>, column \g<column>)", text)
    return re.sub(r"\s+", " ", text).strip(" .[]") or type(exc).__name__


def check_endpoint(endpoint: str) -> str:
    """The endpoint itself when it reads ``PROTOCOL/ADDRESS``; ZenohConfigError otherwise.

    ``tcp``, ``udp``, ``tls``, ``quic`` and ``ws`` need ``HOST:PORT`` (port 0 … 65535).
    """
    protocol, slash, address = endpoint.partition("/")
    if not slash:
        raise ZenohConfigError(
            f"endpoint {endpoint!r} names no protocol; use tcp/HOST:PORT (e.g. {DEFAULT_ENDPOINT})"
        )
    if protocol not in ENDPOINT_PROTOCOLS:
        raise ZenohConfigError(
            f"endpoint {endpoint!r} has an unknown protocol {protocol!r}; use one of "
            f"{', '.join(ENDPOINT_PROTOCOLS)} (e.g. {DEFAULT_ENDPOINT})"
        )
    if protocol in _HOST_PORT_PROTOCOLS:
        locator = re.split(r"[?#]", address, maxsplit=1)[0]
        match = _HOST_PORT.fullmatch(locator)
        if match is None or int(match["port"]) > 65535:
            raise ZenohConfigError(
                f"endpoint {endpoint!r}: use {protocol}/HOST:PORT with a port 0 … 65535 "
                f"(e.g. {DEFAULT_ENDPOINT})"
            )
    return endpoint


def _check_endpoints(endpoints: Sequence[str], option: str) -> None:
    for endpoint in endpoints:
        try:
            check_endpoint(endpoint)
        except ZenohConfigError as exc:
            raise ZenohConfigError(f"{option}: {exc}") from None


def _load_file(path: Path, label: str) -> zenoh.Config:
    if not path.exists():
        raise ZenohConfigError(f"{label} {path}: no such file")
    if not path.is_file():
        raise ZenohConfigError(f"{label} {path}: not a file")
    if path.suffix not in _CONFIG_SUFFIXES:
        raise ZenohConfigError(
            f"{label} {path}: name a Zenoh config file ending in {', '.join(_CONFIG_SUFFIXES)}"
        )
    try:
        config: zenoh.Config = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ZenohConfigError(
            f"{label} {path}: not a valid Zenoh config ({zenoh_error_text(exc)})"
        ) from None
    return config


def _insert(config: zenoh.Config, key: str, value: object, source: str) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"{source}: {key} = {value!r}: {zenoh_error_text(exc)}") from None


def build_config(
    mode: Mode | None = None,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    *,
    connect_timeout_s: float | None = None,
    reconnect: bool = False,
    multicast_scouting: bool | None = False,
    extra: Mapping[str, Any] | None = None,
    config_label: str = "--zenoh-config",
) -> zenoh.Config:
    """The one Zenoh config builder.

    Without ``config_file`` the config has exactly ``listen`` and ``connect`` (a peer then
    listens nowhere else); with one, the file's endpoints stay unless these are given.
    ``mode`` overrides the file's. ``connect_timeout_s``: how long opening waits for a
    router or peer (:data:`WAIT_FOREVER`: as long as it takes; None: Zenoh's default).
    ``reconnect``: keep retrying connect endpoints (every 0.1 s backing off to 1 s) instead
    of failing. ``multicast_scouting`` None keeps the file's. ``extra`` maps config paths to
    JSON values, applied last. ZenohConfigError (one sentence) for a bad endpoint or file;
    ``config_label`` names where ``config_file`` came from in it (a flag, a variable).
    """
    _check_endpoints(listen, "--listen")
    _check_endpoints(connect, "--connect")
    source = "Zenoh config"
    if config_file is None:
        config: zenoh.Config = zenoh.Config()
    else:
        config = _load_file(Path(config_file), config_label)
        source = f"{config_label} {config_file}"
    settings: dict[str, Any] = {}
    if multicast_scouting is not None:
        settings["scouting/multicast/enabled"] = multicast_scouting
    if mode is not None:
        settings["mode"] = mode
    if listen or config_file is None:
        settings["listen/endpoints"] = list(listen)
    if connect or config_file is None:
        settings["connect/endpoints"] = list(connect)
    if connect_timeout_s is not None:
        settings["connect/timeout_ms"] = (
            -1 if math.isinf(connect_timeout_s) else max(0, round(connect_timeout_s * 1000))
        )
    if reconnect:
        settings["connect/exit_on_failure"] = False
        settings["connect/retry"] = RECONNECT
    settings.update(extra or {})
    for key, value in settings.items():
        _insert(config, key, value, source)
    return config


def set_service_runtime(environ: MutableMapping[str, str]) -> str | None:
    """Gives the Zenoh sessions of this process RX_WORKER_THREADS receiving threads, by
    setting ``ZENOH_RUNTIME`` in ``environ`` (the process's environment) before the first
    session opens. A ``ZENOH_RUNTIME`` already there is the user's and is kept as it is.
    Returns the value in force when one was set (None: Zenoh's defaults)."""
    if ZENOH_RUNTIME not in environ:
        environ[ZENOH_RUNTIME] = f"(rx: (worker_threads: {RX_WORKER_THREADS}))"
    return environ[ZENOH_RUNTIME] or None


def service_config(
    mode: Mode | None,
    listen: Sequence[str],
    connect: Sequence[str],
    config_file: Path | None = None,
    config_label: str = "--zenoh-config",
) -> zenoh.Config:
    """The service's policy: ``config_file`` (or the embedded default), then the options.

    Embedded default: peer mode listening on tcp/127.0.0.1:7447, multicast scouting off.
    The session waits for its connect endpoints as long as it takes and reconnects to them
    (a client-mode service needs its router; peers open at once either way). It never
    connects to an endpoint it listens on itself (``TRACKER_HOMING_CONNECT`` exported for the
    client commands in the shell that starts the service, say).
    """
    if config_file is None:
        mode = mode or "peer"
        listen = listen or ([DEFAULT_ENDPOINT] if mode != "client" else [])
    connect = [endpoint for endpoint in connect if endpoint not in listen]
    return build_config(
        mode,
        listen,
        connect,
        config_file,
        connect_timeout_s=WAIT_FOREVER,
        reconnect=True,
        multicast_scouting=False if config_file is None else None,
        config_label=config_label,
    )
