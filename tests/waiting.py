"""Bounded waiting for the ROS tests (importable from every test: tests/ is on sys.path)."""

from __future__ import annotations

import time

__all__ = ['wait_until']


def wait_until(predicate, timeout: float = 15.0, period: float = 0.005) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` s passed; its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())
