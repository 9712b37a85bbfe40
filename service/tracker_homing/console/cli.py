"""`tracker-homing console`: the operator console's options and process.

Serves the page on ``--host``/``--port`` (127.0.0.1:8080 by default) until SIGINT/SIGTERM;
the Zenoh session is a client of ``--connect`` (or of the ``--zenoh-config`` file, e.g. an
operator's credentials). Control needs the console's token: a random one per run, printed
once in the URL of the ready line (``--token``/``--token-file`` set it; ``--read-only``: none,
nobody controls). Logs go to stderr; stdout stays empty.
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
from typing import Any

import zenoh

from ..contract.exit_codes import ExitCode
from ..contract.keys import DEFAULT_PREFIX, check_prefix
from ..io.client import client_config
from ..io.settings import env_name
from ..io.zenoh_config import DEFAULT_ENDPOINT, WAIT_FOREVER, ZenohConfigError
from .access import Access, check_token, new_token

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
    parser.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="another origin whose pages may connect, e.g. https://cell-pc behind a reverse "
        "proxy (repeatable; default: only the console's own)",
    )
    authority = parser.add_mutually_exclusive_group()
    authority.add_argument(
        "--token", help="the token that lets a page control (default: a random one per run)"
    )
    authority.add_argument(
        "--token-file",
        type=Path,
        metavar="FILE",
        help="read the token from FILE (for services: it is not printed)",
    )
    authority.add_argument(
        "--read-only", action="store_true", help="no page may change anything, whatever token"
    )
    return parser


def console_token(args: argparse.Namespace) -> tuple[str | None, bool]:
    """(the token, whether to print it in the URL); (None, False) when read-only.

    ValueError with a sentence for a token too short or of other characters, or a token
    file that cannot be read.
    """
    if args.read_only:
        return None, False
    if args.token_file is not None:
        try:
            token = args.token_file.read_text("utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"cannot read the token file {args.token_file}: {exc}") from None
        return check_token(token, f"the token file {args.token_file}"), False
    if args.token is not None:
        return check_token(args.token, "--token"), False
    return new_token(), True


def _machine_names() -> tuple[str, ...]:
    """This machine's names, for a console listening on every address."""
    return tuple({socket.gethostname(), socket.getfqdn()} - {""})


def page_url(host: str, port: int, token: str | None, shown: bool) -> str:
    """The URL the ready line prints: with the token only when it was drawn for this run."""
    name = "127.0.0.1" if host in ("0.0.0.0", "") else f"[{host}]" if ":" in host else host
    base = f"http://{name}:{port}/"
    if token is None:
        return f"{base} (read-only)"
    return f"{base}?token={token}" if shown else f"{base}?token=<the token of --token/--token-file>"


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
        import viser  # noqa: F401  (the console extra)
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
            f"tracker-homing console: WARNING: the page listens on {args.host}: its token "
            "and traffic cross the network unencrypted (plain HTTP), and anyone who learns "
            "the token can teach, zero and reset the trackers",
            file=sys.stderr,
        )
    try:
        prefix = check_prefix(args.prefix)
        if not 0 < args.port < 65536:
            raise ValueError(f"invalid port {args.port}")
        token, shown = console_token(args)
        config = client_config(
            args.connect,
            WAIT_FOREVER,
            args.zenoh_config,
            reconnect=True,
            config_label=args.zenoh_config_source,
        )
        check_bindable(args.host, args.port)
        access = Access.build(args.host, args.port, args.allow_origin, token, _machine_names())
    except (ValueError, ZenohConfigError, zenoh.ZError, OSError) as exc:
        print(f"tracker-homing console: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    where = ", ".join(args.connect or ([str(args.zenoh_config)] if args.zenoh_config else []))
    link = ServiceLink(config, prefix, where or DEFAULT_ENDPOINT)
    try:
        server = _serve(args.host, args.port, access)
    except RuntimeError as exc:  # a viser the console cannot guard: never serve unguarded
        print(f"tracker-homing console: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    try:
        if server.get_port() != args.port:  # viser moves on when the port was taken meanwhile
            raise OSError(f"cannot serve the page on {args.host}:{args.port}: taken meanwhile")
        page = ConsolePage(server, link, access)
        link.start()
        url = page_url(args.host, args.port, token, shown)
        log.info("%s %s (prefix %s)", READY, url, prefix)
        run_page_loop(page, stop)
    except OSError as exc:
        print(f"tracker-homing console: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    finally:
        link.close()
        with contextlib.redirect_stdout(sys.stderr):
            server.stop()
    log.info("console: stopped")
    return ExitCode.OK


def _serve(host: str, port: int, access: Access) -> Any:
    """viser's server, guarded (:func:`.page.serve_console`), its banner kept off stdout."""
    from .page import serve_console

    with contextlib.redirect_stdout(sys.stderr):
        return serve_console(host, port, access)
