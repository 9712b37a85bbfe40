"""Is the tracker streaming? ``never`` before the first sample, ``ok``, ``lost`` after a gap.

Pure: times are injected, ``now`` on a monotonic clock [s] and ``wall`` as UNIX time [s]
(only to report when tracking was lost).
"""

from __future__ import annotations

from typing import Literal

TrackingState = Literal["never", "ok", "lost"]


class TrackingMonitor:
    """Tracks the state of one sample stream; ``loss_timeout_s`` without a sample is a loss."""

    __slots__ = (
        "last_gap_s",
        "last_lost_wall",
        "last_sample_at",
        "loss_timeout_s",
        "lost_count",
        "state",
    )

    def __init__(self, loss_timeout_s: float) -> None:
        if not loss_timeout_s > 0.0:
            raise ValueError(f"loss_timeout_s must be > 0, not {loss_timeout_s}")
        self.loss_timeout_s = loss_timeout_s
        self.state: TrackingState = "never"
        self.last_sample_at: float | None = None
        self.lost_count = 0
        self.last_lost_wall: float | None = None
        self.last_gap_s: float | None = None

    def sample(self, now: float) -> float | None:
        """A sample arrived: the gap [s] when this regained a lost tracking, else None."""
        previous, self.last_sample_at = self.last_sample_at, now
        if self.state == "ok":
            return None
        gap = None
        if self.state == "lost" and previous is not None:
            gap = self.last_gap_s = now - previous
        self.state = "ok"
        return gap

    def tick(self, now: float, wall: float) -> float | None:
        """The time [s] since the last sample when this declared the tracking lost, else None."""
        last = self.last_sample_at
        if self.state != "ok" or last is None or now - last <= self.loss_timeout_s:
            return None
        self.state = "lost"
        self.lost_count += 1
        self.last_lost_wall = wall
        return now - last

    def age_s(self, now: float) -> float | None:
        """Seconds since the last sample, None before the first."""
        last = self.last_sample_at
        return None if last is None else max(0.0, now - last)

    def tick_interval_s(self) -> float:
        """How often :meth:`tick` should run: a fifth of the loss timeout, at most 50 ms."""
        return min(0.05, self.loss_timeout_s / 5.0)
