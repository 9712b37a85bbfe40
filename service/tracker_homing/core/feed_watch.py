"""One feed per tracker (contract §5): two publishers on one ``raw`` key are noticed.

Two feeds of one tracker interleave their samples, so the homed pose alternates between two
frames and nothing else looks wrong. A single feed's ``seq`` only grows and its ``stamp``
never goes back; a sample whose ``seq`` is not above the previous sample's, whose ``stamp``
is below it, or that comes from a source other than the previous sample's but seen before it
(what the adapter knows of the sender, e.g. a Zenoh source id; None when it knows nothing:
two senders alternate, while a restarted sender or router has a new id for good) is *out of
order*. One out-of-order sample is a feeder that restarted (its ``seq`` starts again); a
second one within DUPLICATE_WINDOW_S of the previous one is a second feed, and the duplicate
ends once DUPLICATE_WINDOW_S pass without one.

Pure: samples and the monotonic time ``now`` [s] in, verdicts out.
"""

from __future__ import annotations

from collections import deque
from typing import Literal

DUPLICATE_WINDOW_S = 5.0
"""Two out-of-order samples within this long [s] are two feeds; this long without one ends it."""

_SOURCES_KEPT = 8  # the last distinct sources remembered (a source back among them: two feeds)

FeedChange = Literal["duplicate", "single"]


class FeedWatch:
    """The order of one tracker's accepted raw samples, one sample at a time."""

    __slots__ = (
        "_last_event",
        "_seq",
        "_source",
        "_sources",
        "_stamp",
        "duplicate",
        "duplicates",
        "out_of_order",
    )

    def __init__(self) -> None:
        self._seq: int | None = None
        self._stamp: float | None = None
        self._source: str | None = None
        self._sources: deque[str] = deque(maxlen=_SOURCES_KEPT)
        self._last_event = -float("inf")
        self.out_of_order = 0
        """Samples out of order since the start (a restart counts one)."""
        self.duplicates = 0
        """Times a second feed was detected since the start."""
        self.duplicate = False
        """Whether a second feed is being seen now."""

    def observe(
        self, seq: int | None, stamp: float | None, source: str | None, now: float
    ) -> FeedChange | None:
        """Takes one accepted sample as sent (``stamp`` [s] None when it had none) and
        returns ``"duplicate"`` when a second feed starts to show, ``"single"`` when it ended,
        else None."""
        last_seq, last_stamp, last_source = self._seq, self._stamp, self._source
        self._seq, self._stamp = seq, stamp
        returned = False
        if source is not None and source != last_source:
            self._source = source
            returned = source in self._sources
            if not returned:
                self._sources.append(source)
        if (
            returned
            or (seq is not None and last_seq is not None and seq <= last_seq)
            or (stamp is not None and last_stamp is not None and stamp < last_stamp)
        ):
            self.out_of_order += 1
            previous, self._last_event = self._last_event, now
            if not self.duplicate and now - previous <= DUPLICATE_WINDOW_S:
                self.duplicate = True
                self.duplicates += 1
                return "duplicate"
            return None
        return self.tick(now)

    def tick(self, now: float) -> FeedChange | None:
        """``"single"`` once DUPLICATE_WINDOW_S [s] passed without an out-of-order sample."""
        if self.duplicate and now - self._last_event > DUPLICATE_WINDOW_S:
            self.duplicate = False
            return "single"
        return None
