"""The console's page on viser: the 3-D scene and the panel of the tracker a page shows.

Each browser page (viser client) has its own view: its tracker selector, panel and scene
(:class:`PageView`). Everything a view shows is drawn by :meth:`ConsolePage.tick`, called by
the console's main loop (20 Hz) from what :class:`~.link.ServiceLink` heard; button
callbacks (viser's threads) only hand a command to the link, whose reply arrives later.

Authority (SPEC 11): :func:`serve_console` starts viser with every HTTP request and
WebSocket handshake judged by :class:`~.access.Access` first (Host, Origin, token). Only a
page whose handshake carried the token gets buttons; and every click is checked against
what that page was last drawn with (its tracker, which buttons were enabled, a reset's
confirmation), never against what the browser says: a viser client may send any message,
including updates to a button's ``disabled``.

Scene: all geometry lives under the node ``/fb``, in F_b coordinates [m]. Before homing
``/fb`` is the world; once homed ``/fb`` carries F_b's pose in F_c, so the world is the
taught frame F_c and the view follows it.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import html
import http
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import viser
import viser.uplot
import websockets.asyncio.server
from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from ..contract.payloads import RecordedTeachPoint, Status
from ..core.rotations import FloatArray
from .access import Access, query_token
from .link import AVERAGING_COMMANDS, ServiceLink, TrackerSnapshot
from .poses import Pose, Taught, base_pose, frame_b_in_c, frame_c_in_b, unzeroed, vector, wxyz
from .words import (
    flags_line,
    newest_result,
    next_teach_point,
    numbers_lines,
    pose_numbers,
    reference_line,
    state_sentence,
    tracking_line,
)

log = logging.getLogger("tracker_homing.console")

NO_TRACKER = "(no tracker yet)"
PLOT_SECONDS = 10.0
PLOT_PERIOD_S = 0.1  # the plot is redrawn at 10 Hz, the numbers at every tick
TRAIL_SECONDS = 2.0
STATUS_POLL_S = 0.25  # while averaging: the status says how many samples are in
SILENCE_S = 1.0
REDRAW_STEP_M, REDRAW_TURN_DEG = (
    0.001,
    0.5,
)  # the scene follows moves larger than these  # no pose for this long: the page says so
RATE_WINDOW_S = 1.0
RATE_SHOWN_S = 0.5
POINT_COLOURS = ((230, 160, 0), (200, 40, 40), (40, 150, 40))
OK_COLOUR, BAD_COLOUR, NOTE_COLOUR, WARN_COLOUR = "#1a7f37", "#c62828", "#555", "#b25e00"
TONE_COLOURS = {"ok": OK_COLOUR, "warning": WARN_COLOUR, "error": BAD_COLOUR}
REFUSALS_LOGGED = 64  # distinct refused origins/hosts logged; later ones are only counted
PAGE_HEADERS = (  # the page may not be framed by another site (clickjacking)
    ("X-Frame-Options", "DENY"),
    ("Content-Security-Policy", "frame-ancestors 'none'"),
)
# the handshake's verdict, read by the client's connect callback: a ContextVar because
# websockets runs a connection's handshake and its handler in one task, whose context
# viser's tasks for that connection copy. Unset (a path this module does not know): no control
MAY_CONTROL: contextvars.ContextVar[bool] = contextvars.ContextVar("may_control", default=False)
IDENTITY_WXYZ = (1.0, 0.0, 0.0, 0.0)


def _set_value(handle: Any, value: Any) -> None:
    """``handle.value = value`` (viser's setter is not next to its getter, which mypy refuses)."""
    handle.value = value


def _lines(role: str, rows: list[tuple[str, str]], style: str = "") -> str:
    """Escaped rows of (text, colour) in one block, found by ``data-console=role``."""
    body = "".join(
        f'<div style="color:{colour}">{html.escape(text)}</div>' for text, colour in rows
    )
    return f'<div data-console="{role}" style="padding:2px 12px;{style}">{body}</div>'


class _Text:
    """A block of text in the panel (``data-console=role`` in the page)."""

    def __init__(self, gui: Any, role: str, style: str = "", *, visible: bool = True) -> None:
        self.role, self.style = role, style
        self.handle = gui.add_html(_lines(role, [], style), visible=visible)

    def show(self, text: str, colour: str = "inherit") -> None:
        self.rows([(text, colour)])

    def rows(self, rows: list[tuple[str, str]]) -> None:
        self.handle.content = _lines(self.role, rows, self.style)

    def set_visible(self, visible: bool) -> None:
        self.handle.visible = visible


class HandshakeGuard:
    """Judges every HTTP request and WebSocket handshake before viser serves it (SPEC 11).

    Refused (403, nothing served, no message read): a ``Host`` that does not name the
    console, an ``Origin`` that is not its own or one of ``--allow-origin``, a WebSocket
    without an ``Origin``. ``/?token=<the token>`` sets the token's cookie and redirects to
    ``/``; a WebSocket whose cookie holds the token may control (:data:`MAY_CONTROL`).
    """

    def __init__(self, access: Access) -> None:
        self.access = access
        self._logged: set[tuple[str, str]] = set()
        self.refused = 0

    def __call__(self, connection: ServerConnection, request: Request) -> Response | None:
        host, origin = request.headers.get("Host"), request.headers.get("Origin")
        websocket = request.headers.get("Upgrade", "").lower() == "websocket"
        if not self.access.host_allowed(host):
            return self._refuse(connection, "host", str(host))
        if (websocket or origin is not None) and not self.access.origin_allowed(origin, host):
            return self._refuse(connection, "origin", str(origin))
        if websocket:
            presented = self.access.cookie_token(request.headers.get("Cookie"))
            MAY_CONTROL.set(self.access.token_matches(presented))
            return None
        presented = query_token(request.path)
        if presented is None:
            return None
        headers = Headers([("Location", "/"), ("Cache-Control", "no-store")])
        if self.access.token_matches(presented):
            headers["Set-Cookie"] = self.access.set_cookie()
        else:
            log.warning("console: a page was opened with a wrong token: it only reads")
        return Response(http.HTTPStatus.SEE_OTHER, "See Other", headers, b"")

    def _refuse(self, connection: ServerConnection, what: str, value: str) -> Response:
        self.refused += 1
        if len(self._logged) < REFUSALS_LOGGED and (what, value) not in self._logged:
            self._logged.add((what, value))
            log.warning(
                "console: refused a request from %s %.200r (not this console's)", what, value
            )
        return connection.respond(http.HTTPStatus.FORBIDDEN, f"{what} not allowed\n")


@contextlib.contextmanager
def guarded_serve(guard: HandshakeGuard) -> Iterator[list[bool]]:
    """While viser starts, its ``websockets.asyncio.server.serve`` runs ``guard`` before its
    own ``process_request`` (viser 1.x offers no hook of its own); the list says whether it
    was used. The one place that reaches into how viser serves: tests/ui checks it."""
    serve = websockets.asyncio.server.serve
    used: list[bool] = []

    def guarded(*args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        def process(connection: ServerConnection, request: Request) -> Response | None:
            verdict = guard(connection, request)
            if verdict is not None:
                return verdict
            response: Response | None = (
                None if process_request is None else process_request(connection, request)
            )
            if response is not None:
                for name, value in PAGE_HEADERS:
                    response.headers[name] = value
            return response

        used.append(True)
        return serve(*args, process_request=process, **kwargs)

    websockets.asyncio.server.serve = guarded  # type: ignore[misc,assignment]
    try:
        yield used
    finally:
        websockets.asyncio.server.serve = serve  # type: ignore[misc]


def serve_console(host: str, port: int, access: Access) -> viser.ViserServer:
    """viser's server on ``host``:``port`` with every request judged by ``access`` first.

    RuntimeError (after stopping it) when viser did not serve through the guarded function:
    the console never runs unguarded.
    """
    with guarded_serve(HandshakeGuard(access)) as used:
        server = viser.ViserServer(host=host, port=port, verbose=False)
    if not used:
        server.stop()
        raise RuntimeError(
            "this viser version does not serve through websockets.asyncio.server.serve: "
            "the console cannot check origins and tokens"
        )
    return server


class ConsolePage:
    """Every page's view, redrawn from the link's snapshots."""

    def __init__(self, server: viser.ViserServer, link: ServiceLink, access: Access) -> None:
        self.server = server
        self.link = link
        self.access = access
        self._lock = threading.Lock()
        self._arrived: list[tuple[viser.ClientHandle, bool]] = []
        self._left: set[int] = set()
        self._views: dict[int, PageView] = {}
        self._failures: set[str] = set()
        server.gui.configure_theme(
            control_layout="fixed", control_width="large", show_share_button=False
        )
        server.gui.set_panel_label("tracker-homing console")
        server.scene.set_up_direction("+z")
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    async def _on_connect(self, client: viser.ClientHandle) -> None:
        # async: runs on viser's event loop, in the context of the client's handshake
        may_control = MAY_CONTROL.get() and not self.access.read_only
        with self._lock:
            self._arrived.append((client, may_control))

    async def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._left.add(client.client_id)

    def views(self) -> list[PageView]:
        """The pages open now."""
        with self._lock:
            return list(self._views.values())

    def tick(self, now: float) -> None:
        """Builds the views of new pages, drops those of closed ones, redraws every view;
        never raises (a bad payload must not stop the page)."""
        with self._lock:
            arrived, self._arrived = self._arrived, []
            left, self._left = self._left, set()
        for client, may_control in arrived:
            if client.client_id not in left:
                self._guard(functools.partial(self._add_view, client, may_control))
        with self._lock:
            for client_id in left:
                self._views.pop(client_id, None)
            views = list(self._views.values())
        trackers = self.link.trackers()
        snapshots: dict[str, TrackerSnapshot] = {}

        def snapshot(tracker: str) -> TrackerSnapshot:
            if tracker not in snapshots:  # once per tick: it takes the pose out of the ring
                snapshots[tracker] = self.link.snapshot(tracker)
            return snapshots[tracker]

        watched: set[str] = set()
        for view in views:
            self._guard(functools.partial(view.tick, now, trackers, snapshot, watched))
        self.link.watch_poses(watched)

    def _add_view(self, client: viser.ClientHandle, may_control: bool) -> None:
        view = PageView(client, self.link, may_control, self.access.read_only)
        with self._lock:
            self._views[client.client_id] = view
        log.info(
            "console: page %d opened (%s)",
            client.client_id,
            "control" if may_control else "read-only",
        )

    def _guard(self, step: Callable[[], None]) -> None:
        try:
            step()
        except Exception as exc:
            if repr(exc) not in self._failures:  # each distinct failure once, not 20 times a second
                self._failures.add(repr(exc))
                log.exception("console: page update failed")


class _Controls:
    """The buttons of a page that may control (none on a read-only page)."""

    def __init__(self, view: PageView, gui: Any) -> None:
        self.teach = gui.add_button("Teach P1", color="blue", hint="average a window here")
        self.teach.on_click(lambda _e: view.click("teach"))
        self.zero = gui.add_button("Zero", color="teal", hint="the current pose reads zero")
        self.zero.on_click(lambda _e: view.click("zero"))
        self.cancel = gui.add_button("Cancel", color="orange", hint="end the averaging")
        self.cancel.on_click(lambda _e: view.click("cancel"))
        self.load = gui.add_button("Load", color="gray", hint="the calibration file's frame")
        self.load.on_click(lambda _e: view.click("load"))
        self.fit = gui.add_button(
            "Fit", color="violet", hint="fit the frame to the points taught with teach --at"
        )
        self.fit.on_click(lambda _e: view.click("fit"))
        self.reset = gui.add_button("Reset", color="red", hint="forget homing and zero")
        self.reset.on_click(lambda _e: view.ask_reset())
        self.pivot = gui.add_button(
            "Pivot", color="violet", hint="find the tool tip: turn the tracker about it"
        )
        self.pivot.on_click(lambda _e: view.click("pivot"))
        self.verify = []
        for point in (1, 2, 3):
            button = gui.add_button(f"Verify P{point}", color="indigo", hint=f"held at P{point}")
            button.on_click(_verify_callback(view, point))
            self.verify.append(button)


def _verify_callback(view: PageView, point: int) -> Callable[[viser.GuiEvent[Any]], None]:
    return lambda _event: view.click("verify", f"point={point}")


class PageView:
    """One page's tracker, panel and scene (a viser client's own GUI and scene).

    ``allowed`` is what the page was last drawn with, (tracker, actions enabled): a click
    runs only when its action is in it, for that tracker, and the page's selector still
    shows it. A reset runs only after this page's "Yes, reset" for that tracker.
    """

    def __init__(
        self, client: viser.ClientHandle, link: ServiceLink, may_control: bool, read_only: bool
    ) -> None:
        self.client = client
        self.link = link
        self.may_control = may_control
        self._lock = threading.Lock()
        self._selected: str | None = None
        self._wanted: str | None = None  # chosen in the page, applied by the next tick
        self._options: tuple[str, ...] = (NO_TRACKER,)
        self._allowed: tuple[str | None, frozenset[str]] = (None, frozenset())
        self._confirming: tuple[str, Any] | None = None  # (tracker, modal) of a reset asked
        self._counts: deque[tuple[float, int]] = deque()
        self._plot: deque[tuple[float, float, float, float]] = deque()
        self._trail: deque[tuple[float, FloatArray]] = deque()  # (monotonic s, p_b)
        self._drawn: Pose | None = None  # the tracker's pose as the scene shows it
        self._sequence: dict[int, FloatArray] = {}  # P1/P2 stored in the sequence under way
        self._last_plot = 0.0
        self._last_poll = 0.0
        self._rate_at, self._rate_shown = 0.0, 0.0
        self._aim_key: tuple[Any, ...] | None = None
        self._frame_key: tuple[Any, ...] | None = None
        self._build_gui(read_only)
        self._build_scene()
        self._aim_camera(np.zeros(3), np.array([1.2, -1.6, 1.0]))

    # --- building ---------------------------------------------------------------------

    def _build_gui(self, read_only: bool) -> None:
        gui = self.client.gui
        self.connection = _Text(gui, "connection")
        self.access = _Text(gui, "access", visible=not self.may_control)
        if read_only:
            self.access.show("Read-only console (--read-only): it cannot change anything.")
        elif not self.may_control:
            self.access.show(
                "Read-only page: to teach, zero or reset, open the link with the token "
                "that the console printed when it started.",
                NOTE_COLOUR,
            )
        self.selector = gui.add_dropdown("Tracker", (NO_TRACKER,), initial_value=NO_TRACKER)
        self.selector.on_update(self._on_selector)
        self.state = _Text(gui, "state", "font-size:1.05em;font-weight:600")
        self.flags = _Text(gui, "flags")
        self.tracking = _Text(gui, "tracking")
        self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
        self.progress_text = _Text(gui, "progress", visible=False)
        self.controls = _Controls(self, gui) if self.may_control else None
        self.results = _Text(gui, "results")
        self.reference = _Text(gui, "reference", visible=False)
        self.numbers = _Text(gui, "numbers", "font-family:monospace;white-space:pre")
        self.plot = gui.add_uplot(
            data=(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0)),
            series=(
                viser.uplot.Series(label="t [s]"),
                viser.uplot.Series(label="x", stroke="red", width=1.5),
                viser.uplot.Series(label="y", stroke="green", width=1.5),
                viser.uplot.Series(label="z", stroke="blue", width=1.5),
            ),
            title="position [mm], last 10 s",
            scales={"x": viser.uplot.Scale(time=False, auto=False, range=(-PLOT_SECONDS, 0.0))},
            aspect=2.5,
        )

    def _build_scene(self) -> None:
        scene = self.client.scene
        self.grid = scene.add_grid(
            "/grid", width=2.0, height=2.0, cell_size=0.1, section_size=0.5, visible=False
        )
        self.root = scene.add_frame("/fb", show_axes=False)
        scene.add_frame("/fb/axes", axes_length=0.12, axes_radius=0.003)
        scene.add_label("/fb/axes/label", "F_b", position=(0.0, 0.0, -0.02))
        self.frame_c = scene.add_frame("/fb/fc", axes_length=0.25, axes_radius=0.006, visible=False)
        scene.add_label("/fb/fc/label", "F_c", position=(-0.05, -0.05, 0.0))
        self.markers = []
        self.marker_labels = []
        for n, colour in zip((1, 2, 3), POINT_COLOURS, strict=True):
            marker = scene.add_icosphere(f"/fb/p{n}", radius=0.012, color=colour, visible=False)
            label = scene.add_label(f"/fb/p{n}/label", f"P{n}", position=(0.0, 0.0, 0.02))
            self.markers.append(marker)
            self.marker_labels.append(label)
        self.tracker_frame = scene.add_frame(
            "/fb/tracker", axes_length=0.06, axes_radius=0.004, visible=False
        )
        self.tracker_label = scene.add_label("/fb/tracker/label", "", position=(0.0, 0.0, 0.07))
        self.trail = scene.add_line_segments(
            "/fb/trail", np.zeros((1, 2, 3)), (90, 90, 200), thickness=0.005, visible=False
        )
        self.ref_frame = scene.add_frame(
            "/fb/ref",
            axes_length=0.05,
            axes_radius=0.003,
            origin_color=(120, 120, 120),
            visible=False,
        )
        self.ref_label = scene.add_label("/fb/ref/label", "", position=(0.0, 0.0, 0.03))

    # --- events (viser's threads) -----------------------------------------------------

    async def _on_selector(self, event: viser.GuiEvent[Any]) -> None:
        """viser awaits a coroutine callback on its event loop right after it stored the page's
        value, so the value read here is the page's: a thread-pool callback could read it after
        the tick thread wrote the shown tracker back over it, and lose the choice."""
        self._choose(str(event.target.value))

    def _choose(self, tracker: str) -> None:
        """The page's selector changed: applied at the next tick, if the page offers it."""
        with self._lock:
            if tracker in self._options and tracker != NO_TRACKER:
                self._wanted = tracker
                return
            shown = self._selected
        log.warning(
            "console: refused a selection from page %d: %.100r is not in its list",
            self.client.client_id,
            tracker,
        )
        if shown is not None:
            _set_value(self.selector, shown)

    def _check(self, action: str) -> tuple[str | None, str]:
        """(the tracker, '') when the page allows ``action`` now, else (None, the reason);
        call with the lock held."""
        tracker, allowed = self._allowed
        if self.controls is None:
            return None, "the page has no control (no token)"
        if tracker is None or tracker != self._selected or self.selector.value != tracker:
            return None, f"the page does not show {tracker} now"
        if action not in allowed:
            return None, f"{action} is not enabled on the page now"
        return tracker, ""

    def click(self, action: str, parameters: str = "") -> None:
        """A button of the page: its command on the tracker the page shows, if allowed."""
        with self._lock:
            tracker, reason = self._check(action)
        if tracker is None:
            self._refused(action, reason)
            return
        self.link.command(tracker, action, parameters)

    def ask_reset(self) -> None:
        """Reset: this page asks for a confirmation first (the only way to a reset)."""
        with self._lock:
            tracker, reason = self._check("reset")
            previous, self._confirming = self._confirming, None
        if previous is not None:
            previous[1].close()
        if tracker is None:
            self._refused("reset", reason)
            return
        gui = self.client.gui
        with gui.add_modal(f"Reset {tracker}?") as modal:
            _Text(gui, "confirm-reset").show(
                f"Forget the homing and the zero of {tracker} in memory? Poses come out "
                "raw until it is taught again. The calibration file is kept: Load brings "
                "it back."
            )
            yes = gui.add_button("Yes, reset", color="red")
            no = gui.add_button("No, keep it", color="gray")
        with self._lock:
            self._confirming = (tracker, modal)
        yes.on_click(lambda _e: self._reset_confirmed(modal))
        no.on_click(lambda _e: self._reset_kept(modal))

    def _reset_confirmed(self, modal: Any) -> None:
        with self._lock:
            asked, self._confirming = self._confirming, None
            tracker, reason = self._check("reset")
            if asked is None or asked[1] is not modal:
                tracker, reason = None, "no reset was asked on the page"
            elif tracker != asked[0]:
                tracker, reason = None, f"the reset was asked for {asked[0]}"
        modal.close()
        if tracker is None:
            self._refused("reset", reason)
            return
        self.link.command(tracker, "reset")

    def _reset_kept(self, modal: Any) -> None:
        with self._lock:
            if self._confirming is not None and self._confirming[1] is modal:
                self._confirming = None
        modal.close()

    def _refused(self, action: str, reason: str) -> None:
        log.warning("console: refused %s from page %d: %s", action, self.client.client_id, reason)

    # --- drawing (the console's main loop) --------------------------------------------

    def tick(
        self,
        now: float,
        trackers: list[str],
        snapshot: Callable[[str], TrackerSnapshot],
        watched: set[str],
    ) -> None:
        """Redraws the view; adds to ``watched`` the trackers whose poses it needs."""
        state, sentence = self.link.connection()
        colour = OK_COLOUR if state == "connected" else BAD_COLOUR
        self.connection.show(sentence, colour)
        self._update_list(trackers)
        if self._selected is None:
            self.state.show("Waiting for a service to announce a tracker…")
            self._allow(None, frozenset())
            return
        snap = snapshot(self._selected)
        status = snap.status
        reference = None if status is None or status.reference is None else status.reference
        ref_snap = None if reference is None else snapshot(reference.tracker)
        live = snap.alive and state == "connected"
        pending = status.pending if status is not None and live else None
        if pending is not None and now - self._last_poll >= STATUS_POLL_S:
            self._last_poll = now
            self.link.refresh_status(self._selected)
        self._draw_panel(snap, status if live else None, live, now)
        self._draw_scene(snap, ref_snap, now)
        self.reference.set_visible(reference is not None)
        if reference is not None and status is not None:
            self.reference.show(reference_line(reference, status.parameters))
        watched.add(self._selected)
        if reference is not None:
            watched.add(reference.tracker)

    def _update_list(self, trackers: list[str]) -> None:
        """The selector lists the trackers served now, and the page's own (served or not)."""
        selected = self._selected
        shown = trackers if selected is None or selected in trackers else [*trackers, selected]
        if not shown:
            return
        with self._lock:
            wanted, self._wanted = self._wanted, None
            changed = tuple(shown) != self._options
            self._options = tuple(shown)
        if changed:
            self.selector.options = tuple(shown)
        if selected is None:
            self._select(shown[0])
        elif wanted is not None and wanted in shown:
            self._select(wanted)
        # Only a change of the tracker shown is written to the selector: a value the page sent
        # is the page's choice until _choose took it or refused it (and wrote the shown one back).
        if self._selected != selected:
            _set_value(self.selector, self._selected)

    def _select(self, tracker: str) -> None:
        if tracker == self._selected:
            return
        with self._lock:
            self._selected = tracker
        self._counts.clear()
        self._plot.clear()
        self._trail.clear()
        self._drawn = None
        self._sequence.clear()
        self._aim_key = None
        self.link.refresh(tracker)

    def _allow(self, tracker: str | None, actions: frozenset[str]) -> None:
        with self._lock:
            self._allowed = (tracker, actions)

    def _draw_panel(
        self, snap: TrackerSnapshot, status: Status | None, live: bool, now: float
    ) -> None:
        sentence = state_sentence(snap.tracker, status, snap.alive)
        if live and snap.running in AVERAGING_COMMANDS and (status is None or not status.pending):
            sentence = f"{snap.running.capitalize()} sent: waiting for the averaging to start…"
        if snap.problem is not None:  # a payload this console cannot read: say so, loudly
            self.state.show(f"Cannot read the service: {snap.problem}", BAD_COLOUR)
        else:
            self.state.show(sentence)
        self.flags.show("" if status is None else flags_line(status))
        rate = self._rate(snap, now)
        if now - self._rate_at >= RATE_SHOWN_S:  # the rate's text changes twice a second
            self._rate_at, self._rate_shown = now, rate
        quiet_s = None if snap.pose_at is None else now - snap.pose_at
        silence = None if quiet_s is None or quiet_s < SILENCE_S else quiet_s
        tracking = tracking_line(status, self._rate_shown, silence) if live else "Tracking: unknown"
        if snap.pose_at is None and live and (status is None or status.tracking == "ok"):
            tracking = "No pose received yet"
        bad = tracking.startswith(("Tracking LOST", "No pose")) or not live
        self.tracking.show(tracking, BAD_COLOUR if bad else OK_COLOUR)
        pending = None if status is None else status.pending
        self.progress.visible = pending is not None
        self.progress_text.set_visible(pending is not None)
        if pending is not None:
            _set_value(self.progress, min(100.0, 100.0 * pending.collected / pending.target))
            what = (
                pending.command if pending.point is None else f"{pending.command} P{pending.point}"
            )
            self.progress_text.show(f"{what}: {pending.collected} of {pending.target} samples")
        self._draw_controls(snap, status, live)
        rows = [(o.text, TONE_COLOURS.get(o.tone, BAD_COLOUR)) for o in snap.outcomes]
        self.results.rows(rows or [("No result yet.", NOTE_COLOUR)])

    def _draw_controls(self, snap: TrackerSnapshot, status: Status | None, live: bool) -> None:
        """The buttons' states, and the same as the actions a click may run."""
        pending = None if status is None else status.pending
        busy = pending is not None or snap.running in AVERAGING_COMMANDS
        ready = live and status is not None
        enabled = {
            "teach": ready and not busy,
            "zero": ready and not busy,
            "pivot": ready and not busy,
            "load": ready and not busy,
            "fit": ready and not busy,
            "reset": ready,
            "cancel": live and pending is not None,
            "verify": ready and not busy and status is not None and status.home_done,
        }
        allowed = frozenset(a for a, on in enabled.items() if on)
        if self.controls is None:
            self._allow(snap.tracker, frozenset())
            return
        controls = self.controls
        controls.teach.label = f"Teach P{next_teach_point(status)}"
        for action, button in (
            ("teach", controls.teach),
            ("zero", controls.zero),
            ("pivot", controls.pivot),
            ("load", controls.load),
            ("fit", controls.fit),
            ("reset", controls.reset),
            ("cancel", controls.cancel),
        ):
            button.disabled = action not in allowed
        for button in controls.verify:
            button.disabled = "verify" not in allowed
        self._allow(snap.tracker, allowed)

    def _rate(self, snap: TrackerSnapshot, now: float) -> float:
        """Poses per second over the last second, from the poses' seq (one per raw sample)."""
        seq = None if snap.pose is None else snap.pose.seq
        if seq is None or (self._counts and seq < self._counts[-1][1]):
            self._counts.clear()  # no seq, or a new source counting from the start
            return 0.0
        self._counts.append((now, seq))
        while now - self._counts[0][0] > RATE_WINDOW_S:
            self._counts.popleft()
        first_t, first_seq = self._counts[0]
        return (seq - first_seq) / (now - first_t) if now > first_t else 0.0

    def _draw_scene(
        self, snap: TrackerSnapshot, ref_snap: TrackerSnapshot | None, now: float
    ) -> None:
        taught = snap.taught
        status = snap.status
        to_world = frame_b_in_c(taught)
        self.root.position = np.zeros(3) if to_world is None else to_world.position
        self.root.wxyz = IDENTITY_WXYZ if to_world is None else wxyz(to_world.rotation)
        frame_c = frame_c_in_b(taught)
        self.frame_c.visible = frame_c is not None
        self.grid.visible = frame_c is not None  # the XY plane of F_c
        if frame_c is not None:
            self.frame_c.position = frame_c.position
            self.frame_c.wxyz = wxyz(frame_c.rotation)
        self._draw_points(taught, status)
        pose_b = None if snap.pose is None else base_pose(snap.pose, taught)
        fresh = snap.pose_at is not None and now - snap.pose_at < SILENCE_S
        self.tracker_frame.visible = pose_b is not None and fresh
        self.tracker_label.text = snap.tracker
        if pose_b is not None and fresh and _moved(self._drawn, pose_b):
            self._drawn = pose_b
            self.tracker_frame.position = pose_b.position
            self.tracker_frame.wxyz = wxyz(pose_b.rotation)
            self._trail.append((now, pose_b.position))
        while self._trail and now - self._trail[0][0] > TRAIL_SECONDS:
            self._trail.popleft()
        trail = [position for _t, position in self._trail]
        self.trail.visible = len(trail) >= 2
        if len(trail) >= 2:
            self.trail.points = np.stack([np.array(trail[:-1]), np.array(trail[1:])], axis=1)
        self._draw_numbers(snap, taught, now if fresh else None)
        self._draw_reference(ref_snap, status)
        self._follow(taught, pose_b)

    def _draw_points(self, taught: Taught, status: Status | None) -> None:
        order = 0 if status is None else status.teach_point_order
        result = None if status is None else newest_result(status)
        if order == 0:
            self._sequence.clear()
        if isinstance(result, RecordedTeachPoint) and order >= result.point:
            self._sequence[result.point] = vector(result.position_b)
        for n in list(self._sequence):
            if n > order:
                del self._sequence[n]
        in_sequence = order in (1, 2)
        for n, marker, label in zip((1, 2, 3), self.markers, self.marker_labels, strict=True):
            where: FloatArray | None = None
            text = f"P{n}"
            if in_sequence:
                where = self._sequence.get(n)
                text = f"P{n} (new)" if status is not None and status.home_done else text
            elif taught.points_b is not None and n <= len(taught.points_b):
                where = taught.points_b[n - 1]
            marker.visible = where is not None
            label.text = text
            if where is not None:
                marker.position = where

    def _draw_numbers(self, snap: TrackerSnapshot, taught: Taught, now: float | None) -> None:
        sample = snap.pose
        measured = None if sample is None or now is None else unzeroed(sample, taught)
        if sample is None or measured is None or now is None:
            self.numbers.show("No live pose.", NOTE_COLOUR)
            return
        frame_key = (
            sample.frame,
            None if taught.origin_b is None else taught.origin_b.tobytes(),
        )
        if frame_key != self._frame_key:  # another frame: the old curve and trail mean nothing
            self._frame_key = frame_key
            self._plot.clear()
            self._trail.clear()
            self._drawn = None
        frame = "in F_c" if sample.frame == "homed" else "raw, in F_b (not homed)"
        rows = [(f"Pose {frame}", NOTE_COLOUR), *((t, "#000") for t in numbers_lines(measured))]
        if sample.zero_done:
            rows.append(("Output (zeroed)", NOTE_COLOUR))
            rows += [(t, "#000") for t in numbers_lines(sample.pose)]
        if sample.frame_valid is False:
            rows.append(("Frame NOT valid: the reference says the base frame moved", BAD_COLOUR))
        self.numbers.rows(rows)
        x, y, z, *_angles = pose_numbers(measured)
        self._plot.append((now, x, y, z))
        while self._plot and now - self._plot[0][0] > PLOT_SECONDS:
            self._plot.popleft()
        if now - self._last_plot >= PLOT_PERIOD_S and len(self._plot) >= 2:
            self._last_plot = now
            columns = np.array(self._plot).T
            self.plot.data = (columns[0] - now, columns[1], columns[2], columns[3])

    def _draw_reference(self, ref_snap: TrackerSnapshot | None, status: Status | None) -> None:
        reference = None if status is None else status.reference
        pose = None
        if ref_snap is not None and ref_snap.pose is not None:
            pose = base_pose(ref_snap.pose, ref_snap.taught)
        self.ref_frame.visible = pose is not None
        if pose is None or reference is None:
            return
        self.ref_frame.position = pose.position
        self.ref_frame.wxyz = wxyz(pose.rotation)
        drift = (
            ""
            if reference.drift_mm is None or reference.drift_deg is None
            else f" drift {reference.drift_mm:.1f} mm {reference.drift_deg:.2f}°"
        )
        self.ref_label.text = f"reference {reference.tracker} ({reference.state}){drift}"

    def _follow(self, taught: Taught, pose_b: Pose | None) -> None:
        """Aims the page's camera at F_c once homed (at the tracker before), when that changes.

        Homed, the view takes in P1..P3 and, when it is within 4 m, the origin of F_b.
        """
        to_world = frame_b_in_c(taught)
        if to_world is not None and taught.points_b is not None and taught.origin_b is not None:
            key: tuple[Any, ...] = ("homed", self._selected, taught.origin_b.tobytes())
            seen = [to_world.position + to_world.rotation @ p for p in taught.points_b]
            if float(np.linalg.norm(to_world.position)) < 4.0:
                seen.append(to_world.position)
        elif pose_b is not None:
            key = ("raw", self._selected)
            seen = [pose_b.position]
        else:
            return
        if key == self._aim_key:
            return
        self._aim_key = key
        points = np.array(seen)
        target = (points.min(axis=0) + points.max(axis=0)) / 2.0
        radius = max(0.3, float(np.max(np.linalg.norm(points - target, axis=1))))
        direction = np.array([0.9, -1.3, 0.9]) / math.sqrt(0.81 + 1.69 + 0.81)
        self._aim_camera(target, target + direction * radius * 1.8)

    def _aim_camera(self, look_at: FloatArray, position: FloatArray) -> None:
        camera = self.client.camera
        camera.position = position  # first: setting it moves look_at along
        camera.look_at = look_at


def _moved(drawn: Pose | None, pose: Pose) -> bool:
    """Whether the scene should move the tracker: it moved more than the noise since drawn.

    A still scene costs the browser nothing; redrawing it for every sample's noise keeps a
    browser without a GPU busy (it renders the 3-D scene in software).
    """
    if drawn is None:
        return True
    step_m = float(np.linalg.norm(pose.position - drawn.position))
    turn = float(np.clip((np.trace(drawn.rotation.T @ pose.rotation) - 1.0) / 2.0, -1.0, 1.0))
    return step_m > REDRAW_STEP_M or math.degrees(math.acos(turn)) > REDRAW_TURN_DEG


def run_page_loop(page: ConsolePage, stop: Any, period_s: float = 0.05) -> None:
    """Calls ``page.tick`` every ``period_s`` until ``stop`` (a threading.Event) is set."""
    next_at = time.monotonic()
    while not stop.is_set():
        page.tick(time.monotonic())
        next_at += period_s
        delay = next_at - time.monotonic()
        if delay < 0:
            next_at = time.monotonic()
            delay = 0.0
        stop.wait(delay)
