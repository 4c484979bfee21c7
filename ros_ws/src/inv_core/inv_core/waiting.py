"""Bounded waiting on an event: the one ``wait_until`` of the suite's sources, benches and tests.

A loaded machine is slower, not wrong: wait for the event with a bound, never for a fixed time.
"""

from __future__ import annotations

import time

__all__ = ['wait_until', 'wait_while_progressing']


def wait_until(predicate, timeout: float = 15.0, period: float = 0.005) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` s passed; its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())


def wait_while_progressing(predicate, progress, *, stall: float = 15.0, limit: float = 600.0,
                           period: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true; give up only when ``progress()`` (a count of
    work done) has not changed for ``stall`` s, or after ``limit`` s. For work whose speed
    is the machine's (a loaded host is slower, not wrong): its last value."""
    start = last_change = time.monotonic()
    seen = progress()
    while not predicate():
        now = time.monotonic()
        cur = progress()
        if cur != seen:
            seen, last_change = cur, now
        if now - last_change > stall or now - start > limit:
            return bool(predicate())
        time.sleep(period)
    return True
