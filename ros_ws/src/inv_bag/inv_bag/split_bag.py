"""A recording split into several complete bags, and the files of a recording.

:class:`SplitBagWriter` splits as rosbag2 does (``max_bag_size``, ``max_bag_duration``);
:func:`bag_files` lists the files of a recording (one ``.mcap``, a split directory, a list).
"""

from __future__ import annotations

import os
import re
import threading
from pathlib import Path
from typing import Iterable, Sequence


from inv_bag.mcap_bag import DEFAULT_CHUNK_SIZE, BagWriter
from inv_bag.qos import QosProfile

__all__ = ['SplitBagWriter', 'bag_files']

class SplitBagWriter:
    """A recording split into several complete bags, as rosbag2 splits (``max_bag_size``,
    ``max_bag_duration``).

    Writes ``<directory>/<name>_0.mcap``, ``<name>_1.mcap``, ... (rosbag2's layout for
    ``ros2 bag record -o <directory>``); each file is a complete bag of its own (schemas,
    channels, summary, rosbag2 metadata record), so any one opens with ``mcap`` or
    ``rosbags``. A new file starts when the next message comes and the current one
    holds at least ``max_bag_size`` bytes of finished chunks (so a file exceeds the
    limit by at most what one batch of messages adds plus its summary), or when the next
    message's ``log_time`` is ``max_bag_duration`` or more after the file's first one. Channel ids given out by
    :meth:`add_topic` stay valid across files (every file lists every topic).

    Parameters
    ----------
    directory : path
        Created if missing; must not already hold ``<name>_*.mcap`` files.
    name : str
        File stem, default the directory's name.
    max_bag_size : int
        Bytes per file, 0 = no size limit (else >= the chunk size).
    max_bag_duration : float
        Seconds of log_time per file, 0 = no duration limit.
    on_split : callable, optional
        Called ``on_split(closed_path, messages, bytes, next_path)`` at each split.
    chunk_size, compression, prefixes :
        As :class:`BagWriter`.
    """

    def __init__(self, directory: str | os.PathLike, *, name: str | None = None,
                 max_bag_size: int = 0, max_bag_duration: float = 0.0,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, compression: str = 'zstd',
                 prefixes: Sequence[str | os.PathLike] | None = None, on_split=None) -> None:
        if int(max_bag_size) < 0 or not float(max_bag_duration) >= 0.0:
            raise ValueError(f'max_bag_size must be >= 0 bytes and max_bag_duration >= 0 s, '
                             f'got {max_bag_size!r} and {max_bag_duration!r}')
        self.directory = Path(directory)
        self.name = name or self.directory.name
        self.directory.mkdir(parents=True, exist_ok=True)
        if list(self.directory.glob(f'{self.name}_*.mcap')):
            raise ValueError(f'{self.directory} already holds {self.name}_*.mcap files: '
                             'choose another output')
        self.max_bag_size = int(max_bag_size)
        self.max_bag_duration_ns = int(float(max_bag_duration) * 1e9)
        self._kw = dict(chunk_size=chunk_size, compression=compression, prefixes=prefixes)
        self._on_split = on_split
        self._lock = threading.RLock()
        self._topics: list[tuple[str, str, tuple, str | None]] = []   # logical id - 1
        self._ids: list[int] = []          # logical id - 1 -> id in the current file
        self.files: list[Path] = []
        self._done_counts: dict[str, int] = {}
        self._done_bytes = 0
        self._closed = False
        self._bag = self._open_next()

    def _open_next(self) -> BagWriter:
        path = self.directory / f'{self.name}_{len(self.files)}.mcap'
        bag = BagWriter(path, **self._kw)
        self.files.append(path)
        self._ids = [bag.add_topic(t, ty, offered_qos_profiles=q, topic_type_hash=h)
                     for t, ty, q, h in self._topics]
        self._first = None
        return bag

    def _roll(self) -> None:
        old = self._bag
        old.close()
        for t, n in old.counts().items():
            self._done_counts[t] = self._done_counts.get(t, 0) + n
        size = old.path.stat().st_size
        self._done_bytes += size
        self._bag = self._open_next()
        if self._on_split is not None:
            self._on_split(old.path, old.message_count, size, self._bag.path)

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._bag.path

    def add_topic(self, topic: str, type_name: str, *,
                  offered_qos_profiles: Iterable[QosProfile] = (),
                  topic_type_hash: str | None = None) -> int:
        """As :meth:`BagWriter.add_topic`; the id is valid in every file."""
        with self._lock:
            if self._closed:
                raise ValueError(f'recording {self.directory} is already closed')
            for i, (t, ty, _q, _h) in enumerate(self._topics):
                if t == topic:
                    self._bag.add_topic(topic, type_name)   # ValueError on another type
                    return i + 1
            qos = tuple(offered_qos_profiles)
            cid = self._bag.add_topic(topic, type_name, offered_qos_profiles=qos,
                                      topic_type_hash=topic_type_hash)
            self._topics.append((topic, type_name, qos, topic_type_hash))
            self._ids.append(cid)
            return len(self._topics)

    def channel_id(self, topic: str) -> int | None:
        for i, (t, *_rest) in enumerate(self._topics):
            if t == topic:
                return i + 1
        return None

    def write(self, channel_id: int, data: bytes, log_time: int, publish_time: int,
              sequence: int | None = None) -> bool:
        return self.write_many([(channel_id, data, log_time, publish_time)]) == 1

    def write_many(self, items: Sequence[tuple[int, bytes, int, int]]) -> int:
        """As :meth:`BagWriter.write_many` (logical channel ids), splitting where due."""
        with self._lock:
            if self._closed:
                return self._bag.write_many(items)        # counted as dropped
            dur = self.max_bag_duration_ns
            done = 0
            while done < len(items):
                # split lazily, when the next message comes: no file is left empty
                if self.max_bag_size and self._bag.bytes_written >= self.max_bag_size:
                    self._roll()
                end = len(items)
                if dur:
                    if self._first is None:
                        self._first = items[done][2]
                    for k in range(done, len(items)):
                        if items[k][2] - self._first >= dur:
                            end = k
                            break
                if end > done:
                    ids = self._ids
                    done += self._bag.write_many([(ids[c - 1], d, lt, pt)
                                                  for c, d, lt, pt in items[done:end]])
                if end < len(items):
                    self._roll()
                    self._first = items[end][2]
            return done

    def flush(self, *, fsync: bool = False) -> None:
        with self._lock:
            self._bag.flush(fsync=fsync)

    def counts(self) -> dict[str, int]:
        """Messages written per topic over every file."""
        with self._lock:
            cur = self._bag.counts()
            return {t: self._done_counts.get(t, 0) + cur.get(t, 0) for t, *_ in self._topics}

    @property
    def message_count(self) -> int:
        return sum(self.counts().values())

    @property
    def bytes_written(self) -> int:
        """Bytes of every finished file plus the finished chunks of the current one."""
        with self._lock:
            if self._closed:
                return self._done_bytes + self._bag.path.stat().st_size
            return self._done_bytes + self._bag.bytes_written

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def dropped_after_close(self) -> int:
        return self._bag.dropped_after_close

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._bag.close()

    finish = close

    def __enter__(self) -> 'SplitBagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def bag_files(source) -> list[Path]:
    """The files of a recording: one ``.mcap``, a directory of a split recording
    (``<name>_0.mcap``, ``<name>_1.mcap``, ... in index order), or a list of files.

    Raises
    ------
    FileNotFoundError
        A path does not exist, or a directory holds no ``.mcap``.
    """
    if isinstance(source, (str, os.PathLike)):
        source = [source]
    out: list[Path] = []
    for item in source:
        p = Path(item)
        if p.is_dir():
            found = list(p.glob('*.mcap'))
            if not found:
                raise FileNotFoundError(f'{p} is a directory without .mcap files')

            def key(f: Path):
                m = re.search(r'_(\d+)$', f.stem)
                return (0, int(m.group(1)), f.name) if m else (1, 0, f.name)
            out.extend(sorted(found, key=key))
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f'no bag at {p}')
    return out
