"""The console's page on viser: the 3-D scene and the panel of the selected tracker.

Everything the page shows is drawn by :meth:`ConsolePage.tick`, called by the console's
main loop (20 Hz) from what :class:`~.link.ServiceLink` heard; button callbacks (viser's
threads) only hand a command to the link, whose reply arrives later. Every browser on the
console sees the same page (one selected tracker).

Scene: all geometry lives under the node ``/fb``, in F_b coordinates [m]. Before homing
``/fb`` is the world; once homed ``/fb`` carries F_b's pose in F_c, so the world is the
taught frame F_c and the view follows it.
"""

from __future__ import annotations

import html
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import viser
import viser.uplot

from ..core.rotations import FloatArray
from .link import AVERAGING_COMMANDS, ServiceLink, TrackerSnapshot
from .poses import Pose, Taught, base_pose, frame_b_in_c, frame_c_in_b, unzeroed, vector, wxyz
from .words import (
    StatusView,
    flags_line,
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
OK_COLOUR, BAD_COLOUR, NOTE_COLOUR = "#1a7f37", "#c62828", "#555"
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


class ConsolePage:
    """The GUI and the scene, redrawn from the link's snapshots."""

    def __init__(self, server: viser.ViserServer, link: ServiceLink) -> None:
        self.server = server
        self.link = link
        self._selected: str | None = None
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
        self._failures: set[str] = set()
        self._aim: tuple[FloatArray, FloatArray] = (np.zeros(3), np.array([1.2, -1.6, 1.0]))
        server.gui.configure_theme(
            control_layout="fixed", control_width="large", show_share_button=False
        )
        server.gui.set_panel_label("tracker-homing console")
        self._build_gui()
        self._build_scene()
        server.on_client_connect(self._on_client)

    # --- building ---------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.server.gui
        self.connection = _Text(gui, "connection")
        self.selector = gui.add_dropdown("Tracker", (NO_TRACKER,), initial_value=NO_TRACKER)
        self.selector.on_update(lambda _event: self._select(self.selector.value))
        self.state = _Text(gui, "state", "font-size:1.05em;font-weight:600")
        self.flags = _Text(gui, "flags")
        self.tracking = _Text(gui, "tracking")
        self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
        self.progress_text = _Text(gui, "progress", visible=False)
        self.teach = gui.add_button("Teach P1", color="blue", hint="average a window here")
        self.teach.on_click(lambda _e: self._command("teach"))
        self.zero = gui.add_button("Zero", color="teal", hint="the current pose reads zero")
        self.zero.on_click(lambda _e: self._command("zero"))
        self.cancel = gui.add_button("Cancel", color="orange", hint="end the averaging")
        self.cancel.on_click(lambda _e: self._command("cancel"))
        self.load = gui.add_button("Load", color="gray", hint="the calibration file's frame")
        self.load.on_click(lambda _e: self._command("load"))
        self.reset = gui.add_button("Reset", color="red", hint="forget homing and zero")
        self.reset.on_click(self._confirm_reset)
        self.verify = []
        for point in (1, 2, 3):
            button = gui.add_button(f"Verify P{point}", color="indigo", hint=f"held at P{point}")
            button.on_click(self._verify_callback(point))
            self.verify.append(button)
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
        scene = self.server.scene
        scene.set_up_direction("+z")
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

    # --- events -----------------------------------------------------------------------

    def _on_client(self, client: viser.ClientHandle) -> None:
        look_at, position = self._aim
        client.camera.position = position  # first: setting it moves look_at along
        client.camera.look_at = look_at

    def _select(self, tracker: str) -> None:
        if tracker != NO_TRACKER and tracker != self._selected:
            self._selected = tracker
            self._counts.clear()
            self._plot.clear()
            self._trail.clear()
            self._drawn = None
            self._sequence.clear()
            self._aim_key = None
            self.link.refresh(tracker)

    def _verify_callback(self, point: int) -> Callable[[viser.GuiEvent[Any]], None]:
        return lambda _event: self._command("verify", f"point={point}")

    def _command(self, name: str, parameters: str = "") -> None:
        if self._selected is not None:
            self.link.command(self._selected, name, parameters)

    def _confirm_reset(self, event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        tracker, client = self._selected, event.client
        if tracker is None or client is None:
            return
        with client.gui.add_modal(f"Reset {tracker}?") as modal:
            _Text(client.gui, "confirm-reset").show(
                f"Forget the homing and the zero of {tracker} in memory? Poses come out "
                "raw until it is taught again. The calibration file is kept: Load brings "
                "it back."
            )
            yes = client.gui.add_button("Yes, reset", color="red")
            no = client.gui.add_button("No, keep it", color="gray")

            def confirmed(_event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
                modal.close()
                self.link.command(tracker, "reset")

            yes.on_click(confirmed)
            no.on_click(lambda _e: modal.close())

    # --- drawing ----------------------------------------------------------------------

    def tick(self, now: float) -> None:
        """Redraws the page; never raises (a bad payload must not stop the page)."""
        try:
            self._tick(now)
        except Exception as exc:
            if repr(exc) not in self._failures:  # each distinct failure once, not 20 times a second
                self._failures.add(repr(exc))
                log.exception("console: page update failed")

    def _tick(self, now: float) -> None:
        state, sentence = self.link.connection()
        colour = OK_COLOUR if state == "connected" else BAD_COLOUR
        self.connection.show(sentence, colour)
        trackers = self.link.trackers()
        if trackers and tuple(trackers) != self.selector.options:
            self.selector.options = tuple(trackers)
            if self._selected is None:
                self._select(trackers[0])
            if self.selector.value != self._selected:
                _set_value(self.selector, self._selected)
        if self._selected is None:
            self.state.show("Waiting for a service to announce a tracker…")
            return
        snap = self.link.snapshot(self._selected)
        status = snap.status
        reference = None if status is None or status.reference is None else status.reference
        ref_snap = None if reference is None else self.link.snapshot(reference.tracker)
        self.link.watch_poses({self._selected} | ({reference.tracker} if reference else set()))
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

    def _draw_panel(
        self, snap: TrackerSnapshot, status: StatusView | None, live: bool, now: float
    ) -> None:
        sentence = state_sentence(snap.tracker, status, snap.alive)
        if live and snap.running in AVERAGING_COMMANDS and (status is None or not status.pending):
            sentence = f"{snap.running.capitalize()} sent: waiting for the averaging to start…"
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
            what = "zero" if pending.point is None else f"{pending.command} P{pending.point}"
            self.progress_text.show(f"{what}: {pending.collected} of {pending.target} samples")
        point = next_teach_point(status)
        self.teach.label = f"Teach P{point}"
        busy = pending is not None or snap.running in AVERAGING_COMMANDS
        for button in (self.teach, self.zero, self.load, self.reset):
            button.disabled = not live or status is None or (busy and button is not self.reset)
        self.cancel.disabled = not live or pending is None
        for button in self.verify:
            button.disabled = not live or status is None or busy or not status.home_done
        rows = [(o.text, OK_COLOUR if o.ok else BAD_COLOUR) for o in snap.outcomes]
        self.results.rows(rows or [("No result yet.", NOTE_COLOUR)])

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

    def _draw_points(self, taught: Taught, status: StatusView | None) -> None:
        order = 0 if status is None else status.teach_point_order
        result = None if status is None else status.last_result
        if order == 0:
            self._sequence.clear()
        if isinstance(result, dict) and result.get("command") == "teach":
            point, stored = result.get("point"), vector(result.get("position_b"))
            if point in (1, 2) and stored is not None and order >= point:
                self._sequence[int(point)] = stored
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
            elif taught.points_b is not None:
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
            None if taught.points_b is None else taught.points_b[0].tobytes(),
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

    def _draw_reference(self, ref_snap: TrackerSnapshot | None, status: StatusView | None) -> None:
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
        """Aims every camera at F_c once homed (at the tracker before), when that changes.

        Homed, the view takes in P1..P3 and, when it is within 4 m, the origin of F_b.
        """
        to_world = frame_b_in_c(taught)
        if to_world is not None and taught.points_b is not None:
            key: tuple[Any, ...] = ("homed", self._selected, taught.points_b[0].tobytes())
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
        self._aim = (target, target + direction * radius * 1.8)
        self.server.initial_camera.position = self._aim[1]
        self.server.initial_camera.look_at = target
        for client in self.server.get_clients().values():
            self._on_client(client)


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
