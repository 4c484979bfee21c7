"""Replay protection: the set of request nonces already seen, surviving a restart.

A nonce is remembered with the (signed) timestamp of its request. A request
whose timestamp lies outside the verifier's window is refused as expired
anyway, so a nonce older than ``now - window`` can be forgotten: the store is
bounded by (request rate) x (window), and an attacker cannot grow it without
the operator's key (nonces are recorded only after the signature verified).

File format (append-only text, one record per line, UTF-8)::

    <stamp_ns> <nonce as lower-case hex>\\n

``check_and_add`` appends the line and ``flush``es it to the operating system
*before* it returns "new": a crash of the process after that cannot forget the
nonce. Power loss can, unless ``fsync=True`` (one ``fsync`` per accepted
request, milliseconds on some disks; default off: the suite's threat is a
replayed message, not a replay timed with a power cut of the admission host).
A torn last line (crash mid-write) is ignored on load: its request was never
answered. The file is compacted (rewritten with only the live records, via a
temporary file, ``fsync`` and ``os.replace``) when it holds more than twice the
live records and at least ``compact_min`` lines.

Thread-safe: one lock around check-and-add, so two copies of one request
arriving together cannot both be accepted.
"""

from __future__ import annotations

import heapq
import os
import threading
from pathlib import Path

__all__ = ['NonceStore']


class NonceStore:
    """Nonces seen within the replay window, in memory and (optionally) in a file.

    Parameters
    ----------
    path : str or Path or None
        Append-only file; None keeps the store in memory only (tests, dry runs).
    fsync : bool
        ``fsync`` the file after every accepted nonce (see the module docstring).
    compact_min : int
        Do not compact files shorter than this many lines.
    """

    def __init__(self, path=None, *, fsync: bool = False, compact_min: int = 4096) -> None:
        self._lock = threading.Lock()
        self._seen: dict[bytes, int] = {}
        self._heap: list[tuple[int, bytes]] = []
        self._fsync = bool(fsync)
        self._compact_min = int(compact_min)
        self._lines = 0
        self.path = Path(path).expanduser() if path is not None else None
        self._fh = None
        self._torn = False
        if self.path is not None:
            self._load()
            self._fh = open(self.path, 'a', encoding='ascii')
            if self._torn:                  # rewrite without the torn line before appending
                self._compact()

    # ------------------------------------------------------------------ file
    def _load(self) -> None:
        try:
            text = self.path.read_text(encoding='ascii', errors='replace')
        except FileNotFoundError:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o600)
            os.close(fd)
            return
        except OSError as exc:
            raise ValueError(f'nonce store {self.path} cannot be read: {exc.strerror}') from None
        lines = text.split('\n')
        torn = lines.pop()                   # '' if the file ends in a newline
        for n, line in enumerate(lines, 1):
            parts = line.split(' ')
            try:
                stamp = int(parts[0])
                nonce = bytes.fromhex(parts[1])
                if len(parts) != 2 or not nonce:
                    raise ValueError
            except (ValueError, IndexError):
                raise ValueError(f'nonce store {self.path} line {n} is corrupt ({line[:60]!r}); '
                                 'move the file away to start a new one (replays within the '
                                 'window are then possible until it expires)') from None
            self._remember(nonce, stamp)
            self._lines += 1
        self._torn = bool(torn)          # a partial record from a crash mid-write

    def _remember(self, nonce: bytes, stamp_ns: int) -> None:
        old = self._seen.get(nonce)
        if old is None or stamp_ns > old:
            self._seen[nonce] = stamp_ns
            heapq.heappush(self._heap, (stamp_ns, nonce))

    def _compact(self) -> None:
        tmp = self.path.with_name(self.path.name + '.compact')
        with open(tmp, 'w', encoding='ascii') as fh:
            for nonce, stamp in self._seen.items():
                fh.write(f'{stamp} {nonce.hex()}\n')
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o600)
        self._fh.close()
        os.replace(tmp, self.path)
        self._fh = open(self.path, 'a', encoding='ascii')
        self._lines = len(self._seen)

    # ------------------------------------------------------------------ API
    def prune(self, older_than_ns: int) -> int:
        """Forget nonces whose stamp is < ``older_than_ns``; returns how many."""
        with self._lock:
            return self._prune(older_than_ns)

    def _prune(self, older_than_ns: int) -> int:
        n = 0
        while self._heap and self._heap[0][0] < older_than_ns:
            stamp, nonce = heapq.heappop(self._heap)
            if self._seen.get(nonce) == stamp:
                del self._seen[nonce]
                n += 1
        if self._fh is not None and self._lines >= self._compact_min \
                and self._lines > 2 * len(self._seen):
            self._compact()
        return n

    def check_and_add(self, nonce: bytes, stamp_ns: int, *, prune_before_ns: int | None = None) -> bool:
        """Record ``nonce``; True if it was new, False if already seen (a replay).

        ``prune_before_ns``: forget older nonces first (the verifier passes
        ``now - window``).
        """
        nonce = bytes(nonce)
        with self._lock:
            if prune_before_ns is not None:
                self._prune(prune_before_ns)
            if nonce in self._seen:
                return False
            self._remember(nonce, int(stamp_ns))
            if self._fh is not None:
                self._fh.write(f'{int(stamp_ns)} {nonce.hex()}\n')
                self._fh.flush()
                if self._fsync:
                    os.fsync(self._fh.fileno())
                self._lines += 1
            return True

    def __contains__(self, nonce) -> bool:
        with self._lock:
            return bytes(nonce) in self._seen

    def __len__(self) -> int:
        with self._lock:
            return len(self._seen)

    def close(self) -> None:
        """Close the file (the store stays usable in memory)."""
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None

    def __enter__(self) -> 'NonceStore':
        return self

    def __exit__(self, *exc) -> None:
        self.close()
