"""`tracker-homing serve`: its flags, derived from the settings model, and its start.

Every field of :class:`~tracker_homing.io.settings.ServiceSettings` is one flag: its name,
type, choices, default and bounds in ``--help`` all come from the field, so the flags, the
environment, the TOML file and the help cannot drift apart.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import threading
import types
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

from pydantic.fields import FieldInfo

from ..contract.exit_codes import CommandFailed, ExitCode
from ..io.settings import (
    CliOption,
    ServiceSettings,
    describe_default,
    describe_range,
    load_settings,
    option_flag,
    source_of,
)
from ..io.zenoh_config import ZenohConfigError, check_endpoint, service_config

_UNIT_METAVARS = {"m": "M", "mm": "MM", "deg": "DEG", "s": "S", "bytes": "N", "rate": "HZ"}


def _plain_type(annotation: Any) -> Any:
    """``X`` of ``X | None`` (and of ``Optional[X]``)."""
    if get_origin(annotation) in (Union, types.UnionType):
        args = [a for a in get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return annotation


def _metavar(name: str, field: FieldInfo, kind: Any) -> str:
    for meta in field.metadata:
        if isinstance(meta, CliOption):
            return meta.metavar
    if kind is Path:
        return "FILE"
    if kind is int:
        return "N"
    unit = name.rsplit("_", 1)[-1]
    return _UNIT_METAVARS.get(unit, name.upper())


def help_text(field: FieldInfo) -> str:
    """A setting's ``--help`` line: its description, default and range, from the model."""
    parts = [field.description or ""]
    default = describe_default(field)
    if default not in ("none", "[]"):
        parts.append(f"default {default}")
    bounds = describe_range(field)
    if bounds:
        parts.append(f"range {bounds}")
    return "; ".join(p for p in parts if p).replace("%", "%%")


def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config`` and one flag per settings field."""
    parser.add_argument("--config", type=Path, metavar="FILE.toml", help="settings file (TOML)")
    for name, field in ServiceSettings.model_fields.items():
        kind = _plain_type(field.annotation)
        options: dict[str, Any] = {"dest": name, "help": help_text(field)}
        if kind is bool:
            options["action"] = argparse.BooleanOptionalAction
        elif get_origin(kind) is list:
            options |= {"action": "append", "metavar": _metavar(name, field, kind)}
        elif get_origin(kind) is Literal:
            options["choices"] = get_args(kind)
        else:
            options["metavar"] = _metavar(name, field, kind)
        parser.add_argument(option_flag(name), **options)


def _check_listeners(endpoints: list[str]) -> None:
    """Fail (exit 2) when a ``tcp`` listen endpoint's port is already taken on this host."""
    for endpoint in endpoints:
        protocol, _, address = endpoint.partition("/")
        if protocol != "tcp":
            continue
        host, _, port_text = address.split("?")[0].split("#")[0].rpartition(":")
        host = host.strip("[]")
        if not (port_text.isascii() and port_text.isdigit()) or int(port_text) == 0:
            continue
        try:
            infos = socket.getaddrinfo(host, int(port_text), type=socket.SOCK_STREAM)
        except socket.gaierror:
            raise CommandFailed(
                f"--listen {endpoint}: cannot resolve {host!r}", ExitCode.USAGE
            ) from None
        family, _type, _proto, _name, sockaddr = infos[0]
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind(sockaddr)
            except OSError as exc:
                raise CommandFailed(
                    f"--listen {endpoint}: cannot listen there ({exc.strerror}); another "
                    "service or router may be using it: stop it or choose another --listen",
                    ExitCode.USAGE,
                ) from None


def run_serve(args: argparse.Namespace, stop: threading.Event) -> int:
    """Check the settings and the Zenoh config (exit 2 on a mistake), then serve until
    ``stop`` is set (SIGINT/SIGTERM); a signal at any moment of the start is kept by it."""
    from ..io.service import configure_logging, run_service

    overrides = {
        name: getattr(args, name)
        for name in ServiceSettings.model_fields
        if getattr(args, name) is not None
    }
    settings = load_settings(args.config, **overrides)
    config = service_config(
        settings.mode,
        settings.listen,
        settings.connect,
        settings.zenoh_config,
        config_label=source_of("zenoh_config", overrides, args.config),
    )
    listen = json.loads(config.get_json("listen/endpoints") or "[]")
    if isinstance(listen, list):
        for endpoint in listen:
            try:
                check_endpoint(str(endpoint))
            except ZenohConfigError as exc:
                raise CommandFailed(f"--zenoh-config: {exc}", ExitCode.USAGE) from None
        _check_listeners([str(e) for e in listen])
    if stop.is_set():  # a signal before this command installed its handler
        return ExitCode.OK
    configure_logging(logging.DEBUG if args.verbose else logging.INFO)
    logging.getLogger("tracker_homing").debug(
        "starting the service: opening a Zenoh session (%s mode)", settings.mode or "peer"
    )
    return run_service(settings, stop)
