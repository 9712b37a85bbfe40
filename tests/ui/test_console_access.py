"""The console's access rules (pure): which Host, which Origin, which token."""

from __future__ import annotations

import pytest

from tracker_homing.console.access import (
    Access,
    check_token,
    new_token,
    normalise_origin,
    query_token,
)

TOKEN = "5f" * 24


def _loopback(*origins: str, token: str | None = TOKEN) -> Access:
    return Access.build("127.0.0.1", 8080, list(origins), token)


@pytest.mark.parametrize(
    ("host", "allowed"),
    [
        ("127.0.0.1:8080", True),
        ("localhost:8080", True),
        ("LOCALHOST:8080", True),
        ("[::1]:8080", True),
        ("127.0.0.1:8081", False),  # another port
        ("127.0.0.1", False),  # port 80
        ("evil.example:8080", False),  # DNS rebinding
        ("192.168.1.10:8080", False),
        ("127.0.0.1:8080@evil.example", False),
        ("", False),
        (None, False),
    ],
)
def test_the_hosts_of_a_loopback_console(host: str | None, allowed: bool) -> None:
    assert _loopback().host_allowed(host) is allowed


def test_a_console_on_every_address_knows_its_names_and_addresses() -> None:
    access = Access.build("0.0.0.0", 8080, [], TOKEN, ("cell-pc", "cell-pc.lab.example"))
    for host in ("cell-pc:8080", "cell-pc.lab.example:8080", "192.168.1.10:8080", "[fe80::1]:8080"):
        assert access.host_allowed(host), host
    assert not access.host_allowed("evil.example:8080")
    assert not access.host_allowed("cell-pc:9090")


@pytest.mark.parametrize(
    ("origin", "host", "allowed"),
    [
        ("http://127.0.0.1:8080", "127.0.0.1:8080", True),
        ("http://localhost:8080", "localhost:8080", True),
        ("http://localhost:8080", "127.0.0.1:8080", False),  # not the origin of that page
        ("http://evil.example", "127.0.0.1:8080", False),
        ("null", "127.0.0.1:8080", False),
        ("https://127.0.0.1:8080", "127.0.0.1:8080", False),
        ("http://127.0.0.1:8081", "127.0.0.1:8080", False),
        ("http://evil.example:8080", "evil.example:8080", False),  # rebinding, same origin
        (None, "127.0.0.1:8080", False),
    ],
)
def test_only_the_consoles_own_origin(origin: str | None, host: str, allowed: bool) -> None:
    assert _loopback().origin_allowed(origin, host) is allowed


def test_allow_origin_adds_an_origin_and_its_host() -> None:
    access = _loopback("https://Console.Cell.Example/", "http://10.0.0.5:9000")
    assert access.origin_allowed("https://console.cell.example", "console.cell.example")
    assert access.host_allowed("console.cell.example:443")
    assert access.origin_allowed("http://10.0.0.5:9000", "127.0.0.1:8080")
    assert not access.origin_allowed("https://other.cell.example", "127.0.0.1:8080")
    for bad in ("console.cell.example", "ftp://x", "https://x/path", "https://x?q=1", "*"):
        with pytest.raises(ValueError, match="invalid --allow-origin"):
            _loopback(bad)


def test_origins_normalise() -> None:
    assert normalise_origin("HTTP://Example.org:80") == "http://example.org"
    assert normalise_origin("https://example.org:8443/") == "https://example.org:8443"
    assert normalise_origin("http://[::1]:8080") == "http://[::1]:8080"
    assert normalise_origin("null") is None
    assert normalise_origin("http://example.org:99999") is None


def test_the_token_and_its_cookie() -> None:
    access = _loopback()
    assert access.token_matches(TOKEN)
    assert not access.token_matches(TOKEN[:-1]) and not access.token_matches(None)
    assert not access.token_matches("")
    cookie = access.set_cookie()
    assert cookie.startswith(f"tracker_homing_console_8080={TOKEN};")
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    header = f"other=1; tracker_homing_console_8080={TOKEN}; tracker_homing_console_9090=x"
    assert access.cookie_token(header) == TOKEN
    assert access.cookie_token("tracker_homing_console_9090=x") is None
    assert access.cookie_token('"broken') is None and access.cookie_token(None) is None


def test_read_only_matches_no_token() -> None:
    access = _loopback(token=None)
    assert access.read_only and not access.token_matches(TOKEN)


def test_tokens_are_random_and_long_and_read_from_the_query() -> None:
    tokens = {new_token() for _ in range(100)}
    assert len(tokens) == 100 and all(len(t) == 48 for t in tokens)
    assert query_token(f"/?token={TOKEN}&x=1") == TOKEN
    assert query_token("/") is None and query_token("/?x=1") is None


def test_a_token_set_by_hand_is_long_and_plain() -> None:
    assert check_token("a-token-of-16-ch", "--token") == "a-token-of-16-ch"
    for bad in ("short", "x" * 257, "sixteen chars;;;", "has a space in it!", "é" * 20, ""):
        with pytest.raises(ValueError, match="16 to 256 characters"):
            check_token(bad, "--token")
