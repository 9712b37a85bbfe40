"""Who may open the console and who may change a frame through it (SPEC 11), pure rules.

Every HTTP request and WebSocket handshake is judged here before the page or any message
is served: its ``Host`` must name the console (DNS rebinding), its ``Origin`` must be the
console's own origin or one named by ``--allow-origin`` (a WebSocket without an ``Origin`` is
refused: browsers always send one), and only a request that presents the console's token
(``?token=`` once, then the cookie it sets) may control: any other page only reads.
Tokens are compared in constant time. No I/O here: :mod:`.page` applies these rules to
viser's handshakes.
"""

from __future__ import annotations

import hmac
import ipaddress
import re
import secrets
import urllib.parse
from dataclasses import dataclass
from http.cookies import CookieError, SimpleCookie

TOKEN_BYTES = 24  # 48 hex digits, as Jupyter's
# a token set by hand: long enough not to be guessed, and safe in a URL and a cookie
TOKEN_PATTERN = re.compile(r"[A-Za-z0-9._~-]{16,256}")
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
DEFAULT_PORTS = {"http": 80, "https": 443}


def new_token() -> str:
    """A random token (48 hex digits) for one run of the console."""
    return secrets.token_hex(TOKEN_BYTES)


def check_token(token: str, where: str) -> str:
    """``token`` when it is usable (16 to 256 of ``A-Z a-z 0-9 . _ ~ -``), else ValueError."""
    if TOKEN_PATTERN.fullmatch(token) is None:
        raise ValueError(
            f"{where}: a token is 16 to 256 characters of A-Z, a-z, 0-9 and . _ ~ - "
            "(e.g. the output of: openssl rand -hex 24)"
        )
    return token


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def _is_loopback(name: str) -> bool:
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def _host_and_port(netloc: str, default_port: int | None) -> tuple[str, int] | None:
    """``name[:port]`` (``[v6]:port`` too) as (lower-case name, port), or None when malformed."""
    try:
        parts = urllib.parse.urlsplit("//" + netloc)
        port = parts.port
    except ValueError:
        return None
    name = parts.hostname
    if not name or parts.username is not None or parts.path or parts.query or parts.fragment:
        return None
    port = default_port if port is None else port
    return None if port is None else (name.lower(), port)


def normalise_origin(origin: str) -> str | None:
    """``scheme://host[:port]`` (lower case, the scheme's default port dropped), or None."""
    try:
        parts = urllib.parse.urlsplit(origin.strip())
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in DEFAULT_PORTS or not parts.hostname or parts.path not in ("", "/"):
        return None
    if parts.query or parts.fragment or parts.username is not None:
        return None
    name = parts.hostname.lower()
    shown = f"[{name}]" if ":" in name else name
    if port is not None and port != DEFAULT_PORTS[parts.scheme]:
        shown += f":{port}"
    return f"{parts.scheme}://{shown}"


@dataclass(frozen=True)
class Access:
    """The console's rules: the names it answers to, extra origins, and its token.

    ``token`` None: no page may control (``--read-only``).
    """

    port: int
    names: frozenset[str]  # host names (lower case) that reach the console on ``port``
    any_address: bool  # bound to every address: any IP literal on ``port`` names it too
    origins: frozenset[str]  # normalised ``--allow-origin`` values
    origin_hosts: frozenset[tuple[str, int]]  # their (host, port), accepted as ``Host`` too
    token: str | None

    @classmethod
    def build(
        cls,
        host: str,
        port: int,
        allow_origins: list[str],
        token: str | None,
        machine_names: tuple[str, ...] = (),
    ) -> Access:
        """The rules of a console on ``host``:``port``; ValueError for a bad ``--allow-origin``.

        ``machine_names``: the machine's own names (hostname, FQDN), accepted when the
        console listens on every address.
        """
        origins, origin_hosts = set(), set()
        for origin in allow_origins:
            normal = normalise_origin(origin)
            if normal is None:
                raise ValueError(f"invalid --allow-origin {origin!r} (want e.g. https://cell-pc)")
            origins.add(normal)
            scheme, _, netloc = normal.partition("://")
            found = _host_and_port(netloc, DEFAULT_PORTS[scheme])
            if found is not None:
                origin_hosts.add(found)
        bound = host.strip("[]").lower()
        any_address = bound in WILDCARD_HOSTS
        names = {bound} if not any_address else {*LOOPBACK_NAMES, *map(str.lower, machine_names)}
        if _is_loopback(bound):
            names |= set(LOOPBACK_NAMES)
        return cls(
            port, frozenset(names), any_address, frozenset(origins), frozenset(origin_hosts), token
        )

    @property
    def read_only(self) -> bool:
        return self.token is None

    @property
    def cookie_name(self) -> str:
        """The cookie that carries the token (cookies ignore ports: one name per port)."""
        return f"tracker_homing_console_{self.port}"

    def host_allowed(self, host: str | None) -> bool:
        """Whether a ``Host`` header names this console (or a host of ``--allow-origin``)."""
        if host is None:
            return False
        found = _host_and_port(host, 80)
        if found is None:
            return False
        name, port = found
        if port == self.port and (name in self.names or (self.any_address and _is_ip(name))):
            return True
        return found in self.origin_hosts

    def origin_allowed(self, origin: str | None, host: str | None) -> bool:
        """Whether ``Origin`` is the console's own (``http://`` + the Host asked for, which
        must itself be allowed) or one named by ``--allow-origin``."""
        if origin is None or host is None:
            return False
        normal = normalise_origin(origin)
        if normal is None:
            return False
        if normal in self.origins:
            return True
        return self.host_allowed(host) and normal == normalise_origin(f"http://{host}")

    def token_matches(self, presented: str | None) -> bool:
        """Whether ``presented`` is the console's token (constant time; never when read-only)."""
        if self.token is None or presented is None:
            return False
        return hmac.compare_digest(presented.encode(), self.token.encode())

    def cookie_token(self, cookie_header: str | None) -> str | None:
        """The token in a ``Cookie`` header, or None."""
        if not cookie_header:
            return None
        jar: SimpleCookie = SimpleCookie()
        try:
            jar.load(cookie_header)
        except CookieError:
            return None
        morsel = jar.get(self.cookie_name)
        return None if morsel is None else morsel.value

    def set_cookie(self) -> str:
        """The ``Set-Cookie`` value that hands the token to the browser's later requests."""
        assert self.token is not None
        return f"{self.cookie_name}={self.token}; HttpOnly; SameSite=Strict; Path=/"


def query_token(path: str) -> str | None:
    """The ``token`` parameter of a request's path (``/?token=…``), or None."""
    _path, _, query = path.partition("?")
    values = urllib.parse.parse_qs(query).get("token")
    return values[0] if values else None
