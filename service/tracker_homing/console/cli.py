"""`tracker-homing console`: the operator console's options and process.

Serves the page on ``--host``/``--port`` (127.0.0.1:8080 by default) until SIGINT/SIGTERM;
the Zenoh session is a client of ``--connect`` (or of the ``--zenoh-config`` file, e.g. an
operator's credentials). Logs go to stderr; stdout stays empty.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import logging
import socket
import sys
import threading
from pathlib import Path

import zenoh

from ..contract.exit_codes import ExitCode
from ..contract.keys import DEFAULT_PREFIX, check_prefix
from ..io.client import client_config
from ..io.settings import env_name
from ..io.zenoh_config import DEFAULT_ENDPOINT, WAIT_FOREVER, ZenohConfigError

READY = "console: serving"  # the line that tells the page is up (tests wait for it)
log = logging.getLogger("tracker_homing.console")


def add_console_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``tracker-homing console`` options."""
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh router or service to connect to (repeatable; default "
        f"{env_name('connect')}, else {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--prefix", default=DEFAULT_PREFIX, help=f"key prefix (default {DEFAULT_PREFIX})"
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="Zenoh JSON5 config (e.g. an operator's credentials; default "
        f"{env_name('zenoh_config')}); client mode is forced",
    )
    parser.set_defaults(connect_source="--connect", zenoh_config_source="--zenoh-config")
    parser.add_argument("--host", default="127.0.0.1", help="address of the page (127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="port of the page (8080)")
    return parser


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bindable(host: str, port: int) -> None:
    """OSError with a sentence when the page cannot listen on ``host``:``port``."""
    try:
        family, kind, proto, _name, address = socket.getaddrinfo(host, port, 0, socket.SOCK_STREAM)[
            0
        ]
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(address)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise OSError(f"cannot serve the page on {host}:{port}: {reason}") from None


def run_console(args: argparse.Namespace, stop: threading.Event) -> int:
    """Serves the console until ``stop`` is set (SIGINT/SIGTERM); exit 0, or 2 for bad options."""
    logging.basicConfig(
        level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(message)s",
    )
    logging.getLogger("websockets").setLevel(logging.WARNING)
    try:
        import viser
    except ImportError:
        print(
            "tracker-homing console: needs the console extra: "
            "pip install 'tracker-homing[console]'",
            file=sys.stderr,
        )
        return ExitCode.USAGE
    from .link import ServiceLink
    from .page import ConsolePage, run_page_loop

    if not is_loopback(args.host):
        print(
            f"tracker-homing console: WARNING: the page listens on {args.host}: anyone who "
            "can reach this machine on the network can teach, zero and reset the trackers",
            file=sys.stderr,
        )
    try:
        prefix = check_prefix(args.prefix)
        if not 0 < args.port < 65536:
            raise ValueError(f"invalid port {args.port}")
        config = client_config(
            args.connect,
            WAIT_FOREVER,
            args.zenoh_config,
            reconnect=True,
            config_label=args.zenoh_config_source,
        )
        check_bindable(args.host, args.port)
    except (ValueError, ZenohConfigError, zenoh.ZError, OSError) as exc:
        print(f"tracker-homing console: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    where = ", ".join(args.connect or ([str(args.zenoh_config)] if args.zenoh_config else []))
    link = ServiceLink(config, prefix, where or DEFAULT_ENDPOINT)
    with contextlib.redirect_stdout(sys.stderr):  # viser's banner
        server = viser.ViserServer(host=args.host, port=args.port, verbose=False)
    try:
        page = ConsolePage(server, link)
        port = server.get_port()  # viser moves on to the next port if it was taken meanwhile
        link.start()
        log.info("%s http://%s:%d/ (prefix %s)", READY, args.host, port, prefix)
        run_page_loop(page, stop)
    finally:
        link.close()
        with contextlib.redirect_stdout(sys.stderr):
            server.stop()
    log.info("console: stopped")
    return ExitCode.OK
