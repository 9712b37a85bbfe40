"""A viser client without a browser: the messages a page sends, over a real WebSocket.

It is what a hostile page (or a careless script) can do: connect with any ``Origin`` and
cookie, read the GUI the console sends, and send any message a viser page may send, e.g. a
click on a button shown disabled. The wire format is viser's own (its message classes
serialise client messages; server windows are zstd-compressed msgpack), so this helper
follows the installed viser.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import viser
import zstandard
from viser import _messages
from websockets.sync.client import ClientConnection, connect

WAIT_S = 20.0
SUBPROTOCOL = f"viser-v{viser.__version__}"


def open_socket(
    url: str, origin: str | None, cookie: str | None = None, host: str | None = None
) -> ClientConnection:
    """A WebSocket to the console at ``url`` (``http://…``), as a page of ``origin`` would
    open it; raises websockets' InvalidStatus when the console refuses the handshake."""
    headers: dict[str, str] = {}
    if cookie is not None:
        headers["Cookie"] = cookie
    if host is not None:
        headers["Host"] = host
    return connect(
        url.split("?")[0].replace("http://", "ws://").rstrip("/"),
        origin=origin,  # type: ignore[arg-type]
        additional_headers=headers,
        subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
        open_timeout=WAIT_S,
        max_size=None,
        compression=None,
    )


def _decode(frame: bytes) -> list[dict[str, Any]]:
    inner = int.from_bytes(frame[0:8], "little")
    size = int.from_bytes(frame[8:16], "little")
    payload = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + size], inner)
    messages: list[dict[str, Any]] = msgspec.msgpack.decode(payload)["messages"]
    return messages


class WirePage:
    """One page over a raw WebSocket: the GUI it was sent, and messages it sends."""

    def __init__(self, socket: ClientConnection) -> None:
        self.socket = socket
        self._lock = threading.Condition()
        self.components: dict[str, dict[str, Any]] = {}  # uuid -> {"type", "props", "value"}
        self.closed = False
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()
        # viser counts a page as connected once it has sent its camera
        self.send(
            _messages.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(1.0, 1.0, 1.0),
                fov=1.0,
                near=0.01,
                far=100.0,
                image_height=600,
                image_width=800,
                look_at=(0.0, 0.0, 0.0),
                up_direction=(0.0, 0.0, 1.0),
            )
        )

    def close(self) -> None:
        self.socket.close()
        self._thread.join(WAIT_S)

    def __enter__(self) -> WirePage:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _receive(self) -> None:
        try:
            for frame in self.socket:
                assert isinstance(frame, bytes)
                with self._lock:
                    for message in _decode(frame):
                        self._apply(message)
                    self._lock.notify_all()
        except Exception:  # the console closed the socket: the page is gone
            pass
        with self._lock:
            self.closed = True
            self._lock.notify_all()

    def _apply(self, message: dict[str, Any]) -> None:
        kind = message["type"]
        if kind.startswith("Gui") and "props" in message and "uuid" in message:
            self.components[message["uuid"]] = {
                "type": kind,
                "props": dict(message["props"]),
                "value": message.get("value"),
            }
        elif kind == "GuiUpdateMessage" and message["uuid"] in self.components:
            component = self.components[message["uuid"]]
            for name, value in message["updates"].items():
                if name == "value":
                    component["value"] = value
                else:
                    component["props"][name] = value
        elif kind == "GuiRemoveMessage":
            self.components.pop(message["uuid"], None)

    def send(self, message: _messages.Message) -> None:
        self.socket.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    # --- reading the GUI ----------------------------------------------------------------

    def wait(self, what: str, predicate: Callable[[], Any], timeout_s: float = WAIT_S) -> Any:
        """The first truthy ``predicate()`` (called with the GUI locked) within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                found = predicate()
                if found:
                    return found
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.closed:
                    raise AssertionError(f"wire page: no {what} within {timeout_s:g} s")
                self._lock.wait(min(remaining, 0.2))

    def buttons(self) -> dict[str, str]:
        """label -> uuid of every button sent (call with the GUI locked, or from wait)."""
        return {
            c["props"]["label"]: uuid
            for uuid, c in self.components.items()
            if c["type"] == "GuiButtonMessage"
        }

    def button(self, label: str) -> str:
        """The uuid of the button ``label`` once it was sent."""
        uuid: str = self.wait(f"button {label!r}", lambda: self.buttons().get(label))
        return uuid

    def text(self, role: str) -> str:
        """The HTML of the ``data-console=role`` block ('' when not sent)."""
        with self._lock:
            for component in self.components.values():
                content = component["props"].get("content", "")
                if component["type"] == "GuiHtmlMessage" and f'data-console="{role}"' in content:
                    return str(content)
        return ""

    def wait_text(self, role: str, needle: str, timeout_s: float = WAIT_S) -> str:
        found: str = self.wait(
            f"{needle!r} in {role}", lambda: needle in (t := self.text(role)) and t, timeout_s
        )
        return found

    def selector(self) -> str:
        """The uuid of the tracker selector."""
        uuid: str = self.wait(
            "the tracker selector",
            lambda: next(
                (u for u, c in self.components.items() if c["type"] == "GuiDropdownMessage"),
                None,
            ),
        )
        return uuid

    def options(self) -> tuple[str, ...]:
        """The trackers the page's selector lists."""
        uuid = self.selector()
        with self._lock:
            return tuple(self.components[uuid]["props"]["options"])

    def wait_listed(self, trackers: tuple[str, ...]) -> None:
        """Waits until the selector lists exactly ``trackers``."""
        self.wait(f"the selector to list {trackers}", lambda: self.options() == trackers)

    # --- what a page sends --------------------------------------------------------------

    def click(self, uuid: str, **props: Any) -> None:
        """A click on the button ``uuid`` (``props`` are sent along, e.g. disabled=False)."""
        self.send(_messages.GuiUpdateMessage(uuid, {**props, "value": True}))

    def choose(self, tracker: str) -> None:
        """Selects ``tracker`` in the page's selector."""
        self.send(_messages.GuiUpdateMessage(self.selector(), {"value": tracker}))
