"""The raw samples of a reference tracker, shared with the trackers it watches (contract §9).

The reference tracker's own server adds each accepted raw sample (under its lock); the other
trackers read the rolling mean (under theirs). A small lock of its own keeps the two apart.
A reference that sent nothing for ``loss_timeout_s`` is lost and its window is emptied, so
that no stale sample enters a later mean; the mean is given only over a full window.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from ..core.reference import ReferenceReading, RollingPose
from ..core.samples import Sample


class ReferenceFeed:
    """Rolling mean of the last ``window`` raw samples of the reference tracker."""

    def __init__(
        self, window: int, loss_timeout_s: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self._rolling = RollingPose(window)
        self._loss_timeout_s = loss_timeout_s
        self._clock = clock
        self._last: float | None = None
        self._lock = threading.Lock()

    def add(self, sample: Sample) -> None:
        """One accepted raw sample of the reference tracker (p_b, q_b,ref)."""
        now = self._clock()
        with self._lock:
            if self._last is not None and now - self._last > self._loss_timeout_s:
                self._rolling.clear()  # it was lost: start a fresh window
            self._last = now
            self._rolling.add(sample.position, sample.orientation)

    def read(self) -> ReferenceReading:
        """The reading now: the mean over a full window, or None, and whether REF is lost."""
        now = self._clock()
        with self._lock:
            lost = self._last is None or now - self._last > self._loss_timeout_s
            if lost:
                self._rolling.clear()
            full = self._rolling.count >= self._rolling.capacity
            mean = self._rolling.mean() if full else None
            return ReferenceReading(mean=mean, samples=self._rolling.count, lost=lost)
