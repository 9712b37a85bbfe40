"""The page works offline (no request leaves 127.0.0.1) and shows the 3-D scene and the panel."""

from __future__ import annotations

import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from .browser import Browser, leaves_loopback, net_log_requests, page_requests, request_urls
from .cell import Cell, origin_of


def _rect(page: Browser, css: str) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) of the first element matching ``css``, in screenshot pixels."""
    box: dict[str, Any] = page.driver.execute_script(
        "const r = document.querySelector(arguments[0]).getBoundingClientRect();"
        "const s = window.devicePixelRatio;"
        "return {l: r.left * s, t: r.top * s, r: r.right * s, b: r.bottom * s};",
        css,
    )
    return int(box["l"]), int(box["t"]), int(box["r"]), int(box["b"])


def test_the_check_for_requests_would_see_a_cdn() -> None:
    assert leaves_loopback("https://cdn.jsdelivr.net/npm/three/build/three.module.js")
    assert leaves_loopback("wss://example.org/socket")
    assert leaves_loopback("blob:https://example.org/1234")
    assert not leaves_loopback("http://127.0.0.1:8080/")
    assert not leaves_loopback("ws://localhost:8080")
    assert not leaves_loopback("blob:http://127.0.0.1:8080/1234")
    assert not leaves_loopback("data:image/png;base64,AAAA")


def test_the_page_loads_with_no_request_leaving_loopback(cell: Cell, tmp_path: Path) -> None:
    net_log = tmp_path / "netlog.json"
    with cell.served(tmp_path):
        cell.home_over_zenoh()
        # a fresh profile: every request of the first load is logged, by CDP and the NetLog
        with Browser(net_log=net_log) as page:
            page.open(cell.url)
            page.wait_text("state", "Homing done")
            page.wait_text("numbers", "in F_c")
            urls = request_urls(page.performance_log())
            assert any(u.startswith(cell.url) for u in urls), urls  # the page itself
            assert [u for u in urls if leaves_loopback(u)] == []
            print(f"CDP: {len(urls)} requests logged, none to a host but 127.0.0.1")

            page.dismiss_notifications()
            picture = np.asarray(Image.open(page.screenshot(tmp_path / "page.png")).convert("RGB"))
            _assert_scene_and_panel(page, picture)
        requests = net_log_requests(net_log)
        page_url = origin_of(cell.url) + "/"  # where the token's URL redirects
        for_page = page_requests(requests, page_url)
        assert page_url in for_page, requests
        assert any(u.startswith("ws://127.0.0.1:") for u in for_page), requests  # from a worker
        assert [u for u in for_page if leaves_loopback(u)] == []
        own = {urllib.parse.urlsplit(r.url).hostname for r in requests if r.url not in for_page}
        print(
            f"NetLog: {len(for_page)} requests of the page, all to 127.0.0.1; Chromium's own "
            f"(resolved nowhere: --host-resolver-rules) named {sorted(h or '?' for h in own)}"
        )


def _assert_scene_and_panel(page: Browser, picture: NDArray[np.uint8]) -> None:
    """The 3-D canvas shows the red, green and blue axes; the panel shows text."""
    left, top, right, bottom = _rect(page, "canvas")
    scene = picture[top:bottom, left:right].astype(int)
    r, g, b = scene[..., 0], scene[..., 1], scene[..., 2]
    axes = {
        "x red": int(np.sum((r > 180) & (g < 90) & (b < 90))),
        "y green": int(np.sum((g > 150) & (r < 120) & (b < 120))),
        "z blue": int(np.sum((b > 150) & (r < 90) & (g < 90))),
    }
    print(f"pixels of the axes in the scene: {axes}")
    assert all(count > 50 for count in axes.values()), axes
    left, top, right, bottom = _rect(page, '[data-console="state"]')
    state = picture[top:bottom, left:right]
    assert np.mean(state.min(axis=2) < 100) > 0.01, "no text where the panel's state is"
