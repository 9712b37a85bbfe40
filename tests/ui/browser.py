"""Headless Chromium (Debian's) driven by Selenium, with the console page's locators.

viser renders React components: buttons are ``<button>`` elements whose text is their
label, and the console's text blocks carry ``data-console=<role>`` (state, flags,
tracking, progress, results, numbers, connection, reference). Every wait is a
WebDriverWait with a timeout; nothing sleeps.
"""

from __future__ import annotations

import json
import tempfile
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from selenium import webdriver
from selenium.common.exceptions import StaleElementReferenceException, TimeoutException
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webelement import WebElement
from selenium.webdriver.support.wait import WebDriverWait

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    # Chromium's own background requests (update checks, accounts, autofill, the start page)
    # must not leave the machine either: no host name resolves but the loopback's
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE localhost, EXCLUDE 127.0.0.1",
)
WINDOW = (1500, 1200)
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]", "::1")
# schemes that never leave the browser (inline data, the page's own blobs, Chromium's pages)
LOCAL_SCHEMES = ("data", "blob", "chrome", "about", "chrome-extension", "devtools")
WAIT_S = 20.0
CHANGES_JS = """
const [selector, duration, done] = arguments;
let last = null, changes = -1;
const read = () => {
  const block = document.querySelector(selector);
  const text = block ? block.innerText : null;
  if (text !== last) { changes += 1; last = text; }
};
read();
const timer = setInterval(read, 5);
setTimeout(() => { clearInterval(timer); done(changes); }, duration);
"""


def request_urls(performance_log: list[dict[str, Any]]) -> list[str]:
    """Every URL the browser requested or opened a WebSocket to (CDP network events)."""
    urls: list[str] = []
    for entry in performance_log:
        message = json.loads(entry["message"])["message"]
        params = message.get("params", {})
        if message.get("method") == "Network.requestWillBeSent":
            urls.append(params["request"]["url"])
        elif message.get("method") == "Network.webSocketCreated":
            urls.append(params["url"])
    return urls


@dataclass(frozen=True)
class NetRequest:
    """One URL request of a Chromium NetLog."""

    url: str
    initiator: str  # the origin that asked for it; "not an origin" for navigations, Chromium's
    kind: str  # "main frame" for a navigation


def net_log_requests(path: Path) -> list[NetRequest]:
    """Every URL request in a Chromium NetLog file (every process: the page's workers too,
    whose WebSocket the page's CDP log misses)."""
    log = json.loads(path.read_text("utf-8"))
    start_job = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    return [
        NetRequest(
            str(event["params"]["url"]),
            str(event["params"].get("initiator", "")),
            str(event["params"].get("request_type", "")),
        )
        for event in log["events"]
        if event["type"] == start_job and "url" in event.get("params", {})
    ]


def page_requests(requests: list[NetRequest], url: str) -> list[str]:
    """The URLs the page at ``url`` asked for: its navigation and what its origin initiated."""
    origin = url.rstrip("/")
    return [
        r.url
        for r in requests
        if r.initiator == origin or (r.kind == "main frame" and r.url.startswith(origin))
    ]


def leaves_loopback(url: str) -> bool:
    """True when fetching ``url`` would reach a host other than this machine's loopback."""
    parsed = urllib.parse.urlsplit(url)
    if parsed.scheme == "blob":  # blob:http://127.0.0.1:PORT/uuid: the origin that made it
        return leaves_loopback(url[len("blob:") :])
    if parsed.scheme in LOCAL_SCHEMES:
        return False
    return parsed.hostname not in LOOPBACK_HOSTS


class Browser:
    """One headless Chromium with a fresh profile, for one page."""

    def __init__(self, net_log: Path | None = None) -> None:
        """``net_log``: Chromium writes its NetLog there (every process's network events)."""
        self._profile = tempfile.TemporaryDirectory(prefix="chromium-")
        options = webdriver.ChromeOptions()
        options.binary_location = CHROMIUM
        for flag in CHROMIUM_FLAGS:
            options.add_argument(flag)
        options.add_argument(f"--user-data-dir={self._profile.name}")
        if net_log is not None:
            options.add_argument(f"--log-net-log={net_log}")
        options.add_argument(f"--window-size={WINDOW[0]},{WINDOW[1]}")
        options.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
        self.driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)

    def close(self) -> None:
        """Quits Chromium and removes its profile."""
        try:
            self.driver.quit()
        finally:
            self._profile.cleanup()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- waiting ----------------------------------------------------------------------

    def wait(self, what: str, predicate: Callable[[], Any], timeout_s: float = WAIT_S) -> Any:
        """The first truthy ``predicate()`` within ``timeout_s``; fails saying ``what``."""

        def attempt(_driver: Any) -> Any:
            try:
                return predicate()
            except StaleElementReferenceException:  # React replaced the node: look again
                return False

        try:
            return WebDriverWait(self.driver, timeout_s, poll_frequency=0.05).until(attempt)
        except TimeoutException:
            raise AssertionError(
                f"page: timed out after {timeout_s:g} s waiting for {what}; the panel says:\n"
                + self.panel_text()
            ) from None

    def performance_log(self) -> list[dict[str, Any]]:
        """The CDP events since the last call (Chromium's performance log)."""
        entries: list[dict[str, Any]] = self.driver.get_log("performance")  # type: ignore[no-untyped-call]
        return entries

    # --- the console page -------------------------------------------------------------

    def open(self, url: str) -> None:
        """Loads the page and waits until the panel and the 3-D canvas are there."""
        self.driver.get(url)
        self.wait("the panel", lambda: self.blocks("connection"))
        self.wait("the 3-D canvas", lambda: self.driver.find_elements(By.TAG_NAME, "canvas"))

    def blocks(self, role: str) -> list[WebElement]:
        """The console's text blocks of ``role`` (``data-console=role``)."""
        return self.driver.find_elements(By.CSS_SELECTOR, f'[data-console="{role}"]')

    def text(self, role: str) -> str:
        """The text of the rendered ``role`` block ('' when absent or hidden).

        One script reads it: the page redraws its blocks up to 20 times a second, so an
        element found in one round trip may be gone (stale) by the next.
        """
        text: str = self.driver.execute_script(
            "const shown = [...document.querySelectorAll(arguments[0])]"
            "  .filter(e => e.offsetParent !== null);"
            "return shown.length ? shown[0].innerText : '';",
            f'[data-console="{role}"]',
        )
        return text

    def panel_text(self) -> str:
        """The whole page's visible text (for failure messages)."""
        try:
            text: str = self.driver.execute_script("return document.body.innerText")
        except Exception as exc:  # the page itself is broken: say so in the message
            return f"<no page text: {exc}>"
        return text

    def wait_text(self, role: str, needle: str, timeout_s: float = WAIT_S) -> str:
        """The ``role`` block's text once it contains ``needle`` (case-insensitive)."""
        found: list[str] = []

        def contains() -> bool:
            found[:] = [self.text(role)]
            return needle.lower() in found[0].lower()

        self.wait(f"{needle!r} in {role}", contains, timeout_s)
        return found[0]

    def changes_per_second(self, role: str, seconds: float) -> float:
        """How often the ``role`` block's text changed, watched in the page for ``seconds``."""
        changes: int = self.driver.execute_async_script(
            CHANGES_JS, f'[data-console="{role}"]', int(seconds * 1000)
        )
        return changes / seconds

    def button(self, label: str) -> WebElement:
        """The (single) button whose text is ``label``."""
        buttons = self.driver.find_elements(By.XPATH, f"//button[normalize-space()='{label}']")
        shown = [b for b in buttons if b.is_displayed()]
        assert len(shown) == 1, f"{len(shown)} buttons labelled {label!r}"
        return shown[0]

    def click(self, label: str, timeout_s: float = WAIT_S) -> None:
        """Clicks the button ``label`` once it is shown and enabled."""

        def enabled() -> WebElement | None:
            buttons = self.driver.find_elements(By.XPATH, f"//button[normalize-space()='{label}']")
            usable = [b for b in buttons if b.is_displayed() and b.is_enabled()]
            return usable[0] if len(usable) == 1 else None

        button: WebElement = self.wait(f"an enabled button {label!r}", enabled, timeout_s)
        button.click()

    def wait_enabled(self, label: str, enabled: bool, timeout_s: float = WAIT_S) -> None:
        """Waits until the button ``label`` is (or is not) enabled."""
        state = "enabled" if enabled else "disabled"
        self.wait(
            f"button {label!r} {state}",
            lambda: self.button(label).is_enabled() == enabled,
            timeout_s,
        )

    def dismiss_notifications(self) -> None:
        """Closes viser's notifications (e.g. "Software WebGL rendering detected")."""
        buttons = self.driver.find_elements(By.CSS_SELECTOR, ".mantine-Notification-closeButton")
        for close in buttons:
            if close.is_displayed():
                close.click()
        self.wait(
            "the notifications to close",
            lambda: (
                not [
                    n
                    for n in self.driver.find_elements(
                        By.CSS_SELECTOR, ".mantine-Notification-root"
                    )
                    if n.is_displayed()
                ]
            ),
        )

    def screenshot(self, path: Path) -> Path:
        """Saves a PNG of the window."""
        path.parent.mkdir(parents=True, exist_ok=True)
        assert self.driver.save_screenshot(str(path)), f"no screenshot at {path}"
        return path
