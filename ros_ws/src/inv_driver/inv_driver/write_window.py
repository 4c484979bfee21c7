"""The driver's measured write window (ROS-free): in how many control periods a write lands.

A write is re-verified from a poll whose device step (vendor model 64900 ``Step``, read before
701) is ``k_poll``; after the write the driver reads 704 back, then ``Step`` again:
``k_back``. The write was accepted before the read-back and is in force from the next control
period (plus the device file's ``write_delay`` periods), so it took effect at a period ``k``
with ``k_poll <= k <= k_back + write_delay`` (the state there is one of the
``k_back + write_delay - k_poll + 1`` states after the polled one). :class:`WindowMeter` keeps
the spans ``k_back + write_delay - k_poll`` of the recent writes; its
:attr:`~WindowMeter.bound`, the window certificates must cover, is the largest of them and
the configured least window. A device without a step counter has its span estimated from
the wall time of the poll and the read-back (rounded up, plus one period, plus the write
delay): a measurement, not a proof (docs/device.md).
"""

from __future__ import annotations

import collections
import math

__all__ = ['WindowMeter', 'wall_span']


def wall_span(seconds: float, ts: float) -> int:
    """Control periods of ``seconds`` of wall time, rounded up, plus one (the period running
    at the start): the span of a device without a step counter."""
    return int(math.ceil(max(0.0, float(seconds)) / float(ts))) + 1


class WindowMeter:
    """Spans of the recent writes and the window certificates must cover.

    Parameters
    ----------
    minimum : int
        The least window (periods), the bound before any write is measured.
    history : int
        How many recent spans the bound is the largest of.

    Raises
    ------
    ValueError
        ``minimum`` not an integer >= 0 or ``history`` not an integer >= 1.
    """

    def __init__(self, minimum: int, history: int = 32) -> None:
        if isinstance(minimum, bool) or not isinstance(minimum, int) or minimum < 0:
            raise ValueError(f'the least write window must be an integer >= 0 periods, got '
                             f'{minimum!r}')
        if isinstance(history, bool) or not isinstance(history, int) or history < 1:
            raise ValueError(f'the window history must be an integer >= 1, got {history!r}')
        self.minimum = minimum
        self.spans: collections.deque = collections.deque(maxlen=history)
        self.writes = 0
        self.breaches = 0

    def observe(self, span: int, proved: int) -> bool:
        """Take the span of one write that was proved over ``proved`` periods; True if it
        landed within them (False: a breach, counted)."""
        span = max(0, int(span))
        self.spans.append(span)
        self.writes += 1
        if span > proved:
            self.breaches += 1
            return False
        return True

    @property
    def bound(self) -> int:
        """The window (periods) a certificate must cover: the least window or the largest
        recent span."""
        return max(self.minimum, max(self.spans, default=0))

    @property
    def last(self) -> int:
        return self.spans[-1] if self.spans else 0

    @property
    def largest(self) -> int:
        return max(self.spans, default=0)
