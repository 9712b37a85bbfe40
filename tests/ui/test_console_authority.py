"""Only the console's own pages, and only with its token, change a frame (SPEC 11, issue 18).

Every attack here goes over the wire as a hostile page would (``wire.py``: a real WebSocket
speaking viser's messages) against the real console process of the UI cell; what the
service did is checked over Zenoh, never through the console.
"""

from __future__ import annotations

import contextlib
import http.client
import sys
import urllib.parse
from pathlib import Path
from typing import Any

import pytest
import viser
import zenoh
from websockets.exceptions import InvalidStatus

from support.sessions import free_port, get_json_when_ready
from tracker_homing.console.access import Access
from tracker_homing.console.page import HandshakeGuard, guarded_serve

from .cell import Cell, key, origin_of, start_console
from .wire import WirePage, open_socket

CONTROLS = {
    "Teach P1",
    "Zero",
    "Cancel",
    "Load",
    "Fit",
    "Reset",
    "Pivot",
    "Verify P1",
    "Verify P2",
    "Verify P3",
}
GHOSTS = 300


def _port(url: str) -> int:
    port = urllib.parse.urlsplit(url).port
    assert port is not None, url
    return port


def _cookie(url: str, token: str | None = None) -> str:
    """The cookie a browser holds after opening ``url`` (the console's token in it)."""
    if token is None:  # (a console that printed none gets a cookie it cannot check)
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(url).query)
        token = query.get("token", ["no-token-printed"])[0]
    return f"tracker_homing_console_{_port(url)}={token}"


def _operator(cell: Cell) -> WirePage:
    return WirePage(open_socket(cell.url, origin_of(cell.url), _cookie(cell.url)))


def _stranger(cell: Cell) -> WirePage:
    return WirePage(open_socket(cell.url, origin_of(cell.url)))


def _http_status(url: str, headers: dict[str, str]) -> int:
    """The status of a GET on the console with these headers (Host among them)."""
    connection = http.client.HTTPConnection("127.0.0.1", _port(url), timeout=20)
    try:
        connection.putrequest("GET", "/", skip_host=True)
        for name, value in headers.items():
            connection.putheader(name, value)
        connection.endheaders()
        return connection.getresponse().status
    finally:
        connection.close()


def _wait_lines(cell: Cell, text: str, count: int, start: int) -> None:
    """Waits until the console has logged ``count`` lines with ``text`` from ``start`` on."""
    for _ in range(count):
        line = cell.console.wait_for_log(text, 20.0, start)
        start = cell.console.lines.index(line, start) + 1


def _status(session: zenoh.Session, tracker: str) -> dict[str, Any]:
    replies = get_json_when_ready(session, key("status", tracker))
    assert len(replies) == 1 and replies[0][0], replies
    doc: dict[str, Any] = replies[0][1]
    return doc


@pytest.mark.parametrize(
    "origin",
    [
        "http://evil.example",
        "null",  # a sandboxed frame or a file:// page
        "http://127.0.0.1:1",  # another port of this machine is another origin
        "https://127.0.0.1:{port}",
        None,  # browsers always send one: a WebSocket without it is no page of the console
    ],
)
def test_a_foreign_origin_gets_nothing_through(cell: Cell, origin: str | None) -> None:
    foreign = None if origin is None else origin.format(port=_port(cell.url))
    with pytest.raises(InvalidStatus) as refused:  # even with the token's cookie
        open_socket(cell.url, foreign, _cookie(cell.url)).close()
    assert refused.value.response.status_code == 403
    with _operator(cell) as page:  # the console's own origin gets through
        page.wait_text("connection", "connected to")


def test_a_foreign_host_gets_neither_the_page_nor_the_socket(cell: Cell) -> None:
    """DNS rebinding: a name of the attacker's that resolves to 127.0.0.1 is same-origin with
    the attacker's page, so only the Host header tells it apart."""
    port = _port(cell.url)
    upgrade = {
        "Upgrade": "websocket",
        "Connection": "Upgrade",
        "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version": "13",
        "Sec-WebSocket-Protocol": "viser-v1",
    }
    rebound = f"evil.example:{port}"
    assert _http_status(cell.url, {"Host": rebound}) == 403
    socket = {**upgrade, "Host": rebound, "Origin": f"http://{rebound}"}
    assert _http_status(cell.url, socket) == 403
    assert _http_status(cell.url, {"Host": f"127.0.0.1:{port}"}) == 200
    foreign = {"Host": f"127.0.0.1:{port}", "Origin": "http://evil.example"}
    assert _http_status(cell.url, foreign) == 403
    assert _http_status(cell.url, {"Host": f"localhost:{port}"}) == 200


def test_a_tokenless_page_cannot_change_anything(cell: Cell, tmp_path: Path) -> None:
    with cell.served(tmp_path):
        cell.home_over_zenoh()
        before = cell.status()
        guessed = _cookie(cell.url, token="0" * 48)
        with (
            _operator(cell) as operator,
            _stranger(cell) as stranger,
            WirePage(open_socket(cell.url, origin_of(cell.url), guessed)) as guesser,
        ):
            operator.wait_text("state", "Homing done")
            controls = {label: operator.button(label) for label in CONTROLS}
            mark = cell.console.log_mark()
            for page in (stranger, guesser):
                page.wait_text("state", "Homing done")  # it reads the state
                assert not set(page.buttons()) & CONTROLS, page.buttons()
                page.wait_text("access", "Read-only page")
                for uuid in controls.values():  # the operator's buttons, clicked from here
                    page.click(uuid)
                page.choose("vive1/../x")  # refused and logged after the clicks above
            _wait_lines(cell, "refused a selection from page", 2, mark)
        after = cell.status()
        assert (after["home_done"], after["zero_done"]) == (True, False), after
        assert after["last_result"] == before["last_result"], after
        assert "/cmd/" not in "\n".join(cell.console.lines[mark:])


def test_a_disabled_or_unconfirmed_action_is_refused(cell: Cell, tmp_path: Path) -> None:
    with cell.served(tmp_path), _operator(cell) as page:
        page.wait_text("state", "Move the tracker to P1")
        verify, cancel = page.button("Verify P1"), page.button("Cancel")
        page.wait(
            "Verify P1 and Cancel disabled",
            lambda: all(page.components[u]["props"]["disabled"] for u in (verify, cancel)),
        )
        mark = cell.console.log_mark()
        page.click(verify)  # not homed yet: shown disabled
        cell.console.wait_for_log("refused verify from page", 20.0, mark)
        page.click(cancel)  # nothing to cancel
        cell.console.wait_for_log("refused cancel from page", 20.0, mark)

        cell.home_over_zenoh()
        page.wait_text("state", "Homing done")
        mark = cell.console.log_mark()
        page.click(page.button("Reset"))  # asks; resets nothing by itself
        yes, no = page.button("Yes, reset"), page.button("No, keep it")
        page.click(no)
        page.wait("the confirmation to close", lambda: "Yes, reset" not in page.buttons())
        page.click(yes)  # the closed confirmation's button, sent anyway
        page.click(cancel)  # logged once the clicks before it were handled
        cell.console.wait_for_log("refused cancel from page", 20.0, mark)
        assert "/cmd/" not in "\n".join(cell.console.lines[mark:])
        status = cell.status()
        assert status["home_done"] and status["last_result"]["command"] == "teach", status


def test_two_pages_act_on_their_own_trackers(cell: Cell, tmp_path: Path) -> None:
    with (
        cell.served(tmp_path, "--tracker", "vive2"),  # one service, both trackers
        _operator(cell) as a,
        _operator(cell) as b,
    ):
        for page in (a, b):
            page.wait_listed(("vive1", "vive2"))
            page.wait_text("state", "Move the tracker to P1")  # vive1, the first
        a.choose("vive2")
        a.wait_text("state", "No samples from the tracker yet")
        b.wait_text("state", "Move the tracker to P1")  # b still shows vive1
        mark = cell.statuses.mark()
        b.click(b.button("Zero"))
        cell.wait_status("vive1 zeroed", lambda d: d["zero_done"], mark)
        untouched = _status(cell.session, "vive2")
        assert untouched["zero_done"] is False and untouched["last_error"] is None, untouched
        assert untouched["pending"] is None, untouched
        log = cell.console.log_mark()
        a.click(a.button("Zero"))  # a's click goes to the tracker a shows
        cell.console.wait_for_log("tracker/vive2/cmd/zero on vive2", 20.0, log)


def test_300_short_lived_trackers_do_not_blind_the_console(cell: Cell, tmp_path: Path) -> None:
    console, url = start_console(cell.router)
    try:
        liveliness = cell.session.liveliness()
        ghosts = [liveliness.declare_token(key("alive", f"ghost{n}")) for n in range(GHOSTS)]
        console.wait_for_log(f"ghost{GHOSTS - 1} served", 60.0)  # it sees every one of them
        for token in ghosts:
            token.undeclare()
        console.wait_for_log(f"ghost{GHOSTS - 1} no longer served", 60.0)
        with (
            cell.served(tmp_path),  # a real new tracker, after them
            WirePage(open_socket(url, origin_of(url), _cookie(url))) as page,
        ):
            page.wait_text("state", "Move the tracker to P1")
            assert page.options() == ("vive1",), page.options()  # the gone ones are not listed
    finally:
        console.stop()


def test_the_page_is_not_framed_by_others(cell: Cell) -> None:
    connection = http.client.HTTPConnection("127.0.0.1", _port(cell.url), timeout=20)
    try:
        connection.request("GET", "/")
        response = connection.getresponse()
        response.read()
    finally:
        connection.close()
    assert response.status == 200
    assert response.getheader("X-Frame-Options") == "DENY"
    assert "frame-ancestors 'none'" in str(response.getheader("Content-Security-Policy"))


def test_the_token_url_sets_the_cookie_and_a_wrong_one_does_not(cell: Cell) -> None:
    path = "/?" + urllib.parse.urlsplit(cell.url).query
    for query, cookie in ((path, True), ("/?token=" + "0" * 48, False)):
        connection = http.client.HTTPConnection("127.0.0.1", _port(cell.url), timeout=20)
        try:
            connection.request("GET", query)
            response = connection.getresponse()
            response.read()
        finally:
            connection.close()
        assert response.status == 303 and response.getheader("Location") == "/"
        set_cookie = response.getheader("Set-Cookie")
        if cookie:
            assert set_cookie is not None and _cookie(cell.url) in set_cookie, set_cookie
            assert "HttpOnly" in set_cookie and "SameSite=Strict" in set_cookie
        else:
            assert set_cookie is None, set_cookie


def test_a_read_only_console_gives_no_page_control(cell: Cell) -> None:
    console, url = start_console(cell.router, "--read-only")
    try:
        assert url == f"http://127.0.0.1:{_port(url)}/", url  # no token printed
        assert "(read-only)" in console.wait_for_log("console: serving")
        cookie = _cookie(url, token="anything")
        with WirePage(open_socket(url, origin_of(url), cookie)) as page:
            page.wait_text("access", "Read-only console")
            page.wait_text("connection", "connected to")
            assert not set(page.buttons()) & CONTROLS, page.buttons()
    finally:
        console.stop()


def test_a_token_file_sets_the_token_and_is_not_printed(cell: Cell, tmp_path: Path) -> None:
    token_file = tmp_path / "console.token"
    token_file.write_text("a-token-of-the-services-own\n", "utf-8")
    console, url = start_console(cell.router, "--token-file", str(token_file))
    try:
        assert "a-token-of-the-services-own" not in console.log()
        assert "?token=<" in url, url
        for token, controls in (("a-token-of-the-services-own", True), ("a-token", False)):
            cookie = _cookie(url, token=token)
            with WirePage(open_socket(url, origin_of(url), cookie)) as page:
                page.wait_text("connection", "connected to")
                if controls:
                    page.button("Zero")
                else:
                    page.wait_text("access", "Read-only page")
                    assert not set(page.buttons()) & CONTROLS, page.buttons()
    finally:
        console.stop()
    assert "a-token-of-the-services-own" not in console.log()


def test_an_allowed_origin_gets_through(cell: Cell) -> None:
    proxy = "https://console.cell.example"
    console, url = start_console(cell.router, "--allow-origin", proxy)
    try:
        with WirePage(open_socket(url, proxy, _cookie(url))) as page:
            page.button("Zero")
        with pytest.raises(InvalidStatus):
            open_socket(url, "https://other.cell.example", _cookie(url)).close()
    finally:
        console.stop()


def test_viser_serves_through_the_guarded_function() -> None:
    """The one place that reaches into viser: it must still start its server through
    websockets' ``serve`` (else the console refuses to run), and a refusal must reach the
    handshake, in this process too."""
    port = free_port()
    access = Access.build("127.0.0.1", port, [], "a-token-of-16-chars")
    guard = HandshakeGuard(access)
    with contextlib.redirect_stdout(sys.stderr), guarded_serve(guard) as used:
        server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        assert used, "viser no longer starts through websockets.asyncio.server.serve"
        url = f"http://127.0.0.1:{port}/"
        with pytest.raises(InvalidStatus):
            open_socket(url, "http://evil.example").close()
        assert guard.refused == 1
        open_socket(url, f"http://127.0.0.1:{port}").close()
    finally:
        with contextlib.redirect_stdout(sys.stderr):
            server.stop()
