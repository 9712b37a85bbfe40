"""Progress a person can see: the live line of ``teach``, ``zero`` and ``verify`` on a terminal,
and the noise figures of ``watch --jitter``.

The live line reads ``n/N`` from the service's own status (``pending.collected`` and
``target``, queried every :data:`REFRESH_S`) and computes the spread itself from the raw samples
it receives on ``{prefix}/{id}/raw``: the last ``n`` of them are the service's window as far as
this client sees it (the reply's figures are the service's, and they decide). "hold still"
shows when the peak spread is over half the ``moved`` limit (``max_spread_mm`` /
``max_spread_deg``) or rose by more than a tenth of it since the previous refresh.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import IO

import zenoh

from ..contract.keys import TrackerKeys
from ..contract.params import MAX_WINDOW
from ..contract.payloads import HomedPose
from ..core.averaging import average
from ..core.rotations import Quat, Vec3
from ..core.samples import Sample
from ..io.client import ClientError, TrackerClient, UnreadableReply
from ..wire.raw_json import parse_raw

REFRESH_S = 0.2
"""How often the live line is redrawn [s]."""

HOLD_STILL_SHARE = 0.5
"""A peak spread over this share of the ``moved`` limit shows "hold still"."""

RISE_SHARE = 0.1
"""So does a rise of the peak by more than this share of the limit in one refresh."""

CLEAR = "\r\033[K"

LEAVE_S = 0.5
"""The end of a command waits at most this long for the thread to leave its query [s]; it
leaves within a poll of the client (50 ms) once told."""


@dataclass(frozen=True)
class Spread:
    """Distances [mm] and angles [deg] of a run of poses to their mean: peak and RMS."""

    samples: int
    peak_mm: float
    peak_deg: float
    rms_mm: float
    rms_deg: float


def spread_of(poses: Sequence[tuple[Vec3, Quat]]) -> Spread | None:
    """The spread of ``poses`` (position [m], unit quaternion w x y z); None for none."""
    if not poses:
        return None
    window = average([p for p, _ in poses], [q for _, q in poses]).window
    return Spread(len(poses), window.spread_mm, window.spread_deg, window.rms_mm, window.rms_deg)


def hold_still(
    now: Spread, before: Spread | None, max_spread_mm: float, max_spread_deg: float
) -> bool:
    """Whether to ask the person to hold still (see the module's rule)."""
    if now.peak_mm > HOLD_STILL_SHARE * max_spread_mm:
        return True
    if now.peak_deg > HOLD_STILL_SHARE * max_spread_deg:
        return True
    if before is None:
        return False
    return (
        now.peak_mm - before.peak_mm > RISE_SHARE * max_spread_mm
        or now.peak_deg - before.peak_deg > RISE_SHARE * max_spread_deg
    )


def progress_line(
    what: str, collected: int, target: int, spread: Spread | None, still: bool
) -> str:
    """``teach P2: 37/100 samples, peak spread 0.42 mm 0.05 deg`` (+ ``  hold still``)."""
    line = f"{what}: {collected}/{target} samples"
    if spread is not None:
        line += f", peak spread {spread.peak_mm:.2f} mm {spread.peak_deg:.2f} deg"
    return line + ("  hold still" if still else "")


def jitter_text(spread: Spread | None) -> str:
    """``watch --jitter``'s figures: RMS and peak noise about the mean of the last poses."""
    if spread is None:
        return "noise: no pose yet"
    return (
        f"noise {spread.rms_mm:.2f} mm {spread.rms_deg:.3f} deg rms, peak {spread.peak_mm:.2f} "
        f"mm {spread.peak_deg:.3f} deg over {spread.samples}"
    )


def homed_poses(poses: Iterable[HomedPose]) -> list[tuple[Vec3, Quat]]:
    """The (position, orientation ``(w, x, y, z)``) of homed poses."""
    return [(pose.position.as_tuple(), pose.orientation.wxyz()) for pose in poses]


class AveragingProgress:
    """The live line of one averaging command, on ``stream`` (a terminal), while it runs.

    ``with AveragingProgress(session, keys, stream):`` around the command: a subscriber on
    raw and a thread that redraws the line every :data:`REFRESH_S`; the line is cleared at
    the end, so the reply prints on a clean line.
    """

    def __init__(self, session: zenoh.Session, keys: TrackerKeys, stream: IO[str]) -> None:
        self.session = session
        self.keys = keys
        self.stream = stream
        self._samples: deque[Sample] = deque(maxlen=MAX_WINDOW)
        self._lock = threading.Lock()
        self._writing = threading.Lock()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="progress", daemon=True)
        self._subscriber: zenoh.Subscriber[None] | None = None

    def _on_raw(self, sample: zenoh.Sample) -> None:
        parsed = parse_raw(sample.payload.to_bytes())
        if isinstance(parsed, Sample):
            with self._lock:
                self._samples.append(parsed)

    def _window(self, count: int) -> list[tuple[Vec3, Quat]]:
        with self._lock:
            last = list(self._samples)[-count:] if count > 0 else []
        return [(s.position, s.orientation) for s in last]

    def _line(self, client: TrackerClient, before: Spread | None) -> tuple[str, Spread | None]:
        try:
            reply = client.status(timeout_s=1.0)
            status = reply.value if reply.ok else None
        except UnreadableReply as exc:  # another version of the contract: say it
            return str(exc), before
        except ClientError:
            return "waiting for the service's status ...", before
        pending = None if status is None else status.pending
        if status is None or pending is None:
            return "waiting for the window to start ...", None
        what = f"{pending.command} P{pending.point}" if pending.point else pending.command
        spread = spread_of(self._window(pending.collected))
        params = status.parameters
        still = spread is not None and hold_still(
            spread, before, params.max_spread_mm, params.max_spread_deg
        )
        return progress_line(what, pending.collected, pending.target, spread, still), spread

    def _run(self) -> None:
        client = TrackerClient(self.session, self.keys.tracker, self.keys.prefix, stop=self._done)
        before: Spread | None = None
        while not self._done.wait(REFRESH_S):
            try:
                line, before = self._line(client, before)
            except Exception:  # e.g. the session closed under a query: the display just ends
                if self._done.is_set():
                    return
                raise
            with self._writing:
                if self._done.is_set():  # the command ended meanwhile: its reply comes next
                    return
                self.stream.write(CLEAR + line)
                self.stream.flush()

    def __enter__(self) -> AveragingProgress:
        self._subscriber = self.session.declare_subscriber(self.keys.raw, self._on_raw)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        # Once done is set under the lock, the thread writes nothing more; its status query
        # ends at once (done is its client's stop), and the command closes the session only
        # after the thread has left it: a close under a query in flight aborts the process.
        with self._writing:
            self._done.set()
            self.stream.write(CLEAR)
            self.stream.flush()
        self._thread.join(LEAVE_S)
        if self._subscriber is not None:
            self._subscriber.undeclare()
