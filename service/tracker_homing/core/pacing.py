"""Which homed poses go out to an autopilot (contract §7): the output's pacing rules, pure.

:class:`OutputPacer` decides, pose by pose, whether a pose may be sent; the MAVLink adapter
(:class:`tracker_homing.io.mavlink_udp.MavlinkSender`) encodes and sends the ones it admits.
Times are injected: ``t`` is the pose's own stamp time and ``wall`` a monotonic clock [s].
The rules, in order:

1. **Newest only.** A pose whose ``usec`` is not above the last one admitted is refused
   (``out_of_order``), so ``usec`` strictly increases. One exception: the sender's clock was
   reset — two poses in a row both more than ``CLOCK_RESET_S`` older than the last one
   admitted, the second newer than the first (a lone straggler is only out of order); at
   the second the grid restarts (``clock_resets``) and the pose goes on to rule 2.
2. **Rate on stamp time.** Slots lie on a fixed grid of period 1/rate of stamp time; a pose
   before the next slot is refused (``dropped``). The grid only moves forward and restarts
   at the next pose after a gap of more than a period. Each admitted pose takes its own slot,
   so k of them span more than (k − 2)/rate of stamp time, and 250 Hz in gives 30 Hz out.
3. **Rate on wall time.** A token bucket on ``wall`` refills at the rate and holds at most
   ``WALL_BURST`` tokens: over any T seconds of wall time at most rate·T + 2 poses are
   admitted, so a feed replayed faster than real time goes out at the rate of wall time. A
   pose refused here is counted in ``dropped`` and leaves the grid as it was.
"""

from __future__ import annotations

import math

CLOCK_RESET_S = 1.0
"""A pose this much older than the last one sent, twice in a row: the sender's clock was reset."""
WALL_BURST = 2
"""Most poses admitted back to back in wall time (the token bucket's size)."""
_GRID_EPS_S = 1e-6  # a pose within 1 µs (the resolution of usec) of its slot is on it
_TOKEN_EPS = 1e-6  # rounding of the token bucket's sums


class OutputPacer:
    """The pacing rules of an output at ``rate_hz`` [Hz]; counts what it refuses."""

    def __init__(self, rate_hz: float, wall: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"output rate must be > 0 Hz, got {rate_hz!r}")
        self.rate_hz = rate_hz
        self._period = 1.0 / rate_hz
        self._next_due = -math.inf  # the stamp grid's next slot [s]
        self._last_t = -math.inf  # stamp time of the last pose admitted [s]
        self._last_usec = -1  # usec of the last stamped pose admitted
        self._reset_from: float | None = None  # a pose > CLOCK_RESET_S older than the last
        self._tokens = float(WALL_BURST)
        self._tokens_at = wall
        self.dropped = 0
        self.out_of_order = 0
        self.clock_resets = 0

    def admit(self, usec: int | None, t: float, wall: float) -> bool:
        """Whether the pose of stamp time ``t`` [s] (``usec``, or None for an unstamped pose)
        goes out now, at ``wall``."""
        reset = t < self._last_t - CLOCK_RESET_S
        if reset and (self._reset_from is None or t <= self._reset_from):
            self._reset_from = t  # a reset of the sender's clock, or a straggler?
            self.out_of_order += 1
            return False
        self._reset_from = None
        if not reset and usec is not None and usec <= self._last_usec:
            self.out_of_order += 1
            return False
        next_due = -math.inf if reset else self._next_due  # a reset: a new grid
        if t < next_due - _GRID_EPS_S or not self._take_token(wall):
            if reset:
                self._reset_from = t  # confirmed: the next newer pose restarts the grid
            self.dropped += 1
            return False
        if reset:
            self.clock_resets += 1
        next_due += self._period
        if next_due <= t:  # late by a period or more (a gap): the grid restarts here
            next_due = t + self._period
        self._next_due, self._last_t = next_due, t
        if usec is not None:
            self._last_usec = usec
        return True

    def _take_token(self, wall: float) -> bool:
        """The wall-clock guard (rule 3): refill the bucket to ``wall``, take a token if any."""
        elapsed = max(0.0, wall - self._tokens_at)
        self._tokens = min(float(WALL_BURST), self._tokens + elapsed * self.rate_hz)
        self._tokens_at = wall
        if self._tokens < 1.0 - _TOKEN_EPS:
            return False
        self._tokens -= 1.0
        return True
