"""Setpoint sequence numbers that only grow, across an admission restart."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

__all__ = ['SequenceCounter']


class SequenceCounter:
    """Sequence numbers that only grow: ``max(last + 1, time.time_ns())``, thread-safe.

    Parameters
    ----------
    path : str or Path or None
        File holding a reserved high-water mark: the counter writes (and
        ``fsync``\\ s) ``next + reserve_ns`` whenever it passes the mark, and starts
        above the stored mark after a restart, so it grows even if the clock
        stepped back. None: time-based only.
    reserve_ns : int
        How far ahead the mark is reserved (default 60 s of clock): one file write
        per minute of signing.
    """

    def __init__(self, path=None, *, reserve_ns: int = 60_000_000_000, clock=time.time_ns) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self._last = 0
        self._mark = 0
        self._reserve = int(reserve_ns)
        self.path = Path(path).expanduser() if path is not None else None
        if self.path is not None:
            try:
                text = self.path.read_text().strip()
            except FileNotFoundError:
                text = ''
            except OSError as exc:
                raise ValueError(f'sequence file {self.path} cannot be read: {exc.strerror}') \
                    from None
            if text:
                try:
                    self._last = self._mark = int(text)
                except ValueError:
                    raise ValueError(f'sequence file {self.path} does not hold an integer '
                                     f'({text[:40]!r})') from None

    def next(self) -> int:
        """The next sequence number (> every earlier one, also across restarts with ``path``)."""
        with self._lock:
            seq = max(self._last + 1, int(self._clock()))
            if self.path is not None and seq >= self._mark:
                self._mark = seq + self._reserve
                tmp = self.path.with_name(self.path.name + '.tmp')
                with open(tmp, 'w') as fh:
                    fh.write(f'{self._mark}\n')
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, self.path)
            self._last = seq
            return seq
