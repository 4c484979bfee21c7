"""Writing one MCAP bag with the rosbag2 (jazzy) conventions.

Pure file-format logic (no rclpy): the recorder node hands serialized CDR bytes to
:class:`BagWriter`. The schemas come from :mod:`inv_bag.msg_schemas`, the QoS text from
:mod:`inv_bag.qos`; a recording split into several bags is :mod:`inv_bag.split_bag`;
checking, opening and recovering a bag is :mod:`inv_bag.integrity`.

What is written follows rosbag2_storage_mcap (jazzy), see docs/recording.md:

* header profile ``ros2``;
* one schema per message type, named ``pkg/msg/Type``, encoding ``ros2msg``, data =
  the type's ``.msg`` text then each dependency once, depth-first, in sorted order
  of the names as written in the .msg, each preceded by ``"\\n" + "=" * 80 +
  "\\nMSG: pkg/Type\\n"`` (falls back to ``ros2idl`` / ``IDL:`` when there is no .msg,
  as rosbag2 does);
* one channel per topic, message encoding ``cdr``, metadata ``offered_qos_profiles``
  (the YAML text rosbag2 writes: a list of QoS maps) and ``topic_type_hash``
  (``RIHS01_...`` from the generated type-description ``.json``, or empty);
* messages: ``log_time`` = receive time (ns), ``publish_time`` = source timestamp
  (ns), ``sequence`` counted per channel;
* zstd-compressed chunks (small, so a killed recorder loses little), message
  indexes, statistics and summary on :meth:`BagWriter.finish`, plus the ``rosbag2``
  metadata record (``serialized_metadata``, bag metadata version 9) rosbag2 writes.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import yaml
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType

from inv_bag._mcap_fast import FastWriter
from inv_bag.msg_schemas import message_definition, search_prefixes, split_type, type_hash
from inv_bag.qos import QosProfile, qos_profiles_yaml

__all__ = ['BagWriter', 'DEFAULT_CHUNK_SIZE', 'LIBRARY', 'MAGIC']

__version__ = '0.1.0'

MAGIC = b'\x89MCAP0\r\n'
DEFAULT_CHUNK_SIZE = 128 * 1024            # bytes of uncompressed records per chunk
PROFILE = 'ros2'
MESSAGE_ENCODING = 'cdr'
LIBRARY = f'inv_bag.mcap_bag/{__version__}; {LIBRARY_IDENTIFIER}'
ROS_DISTRO = 'jazzy'
BAG_METADATA_VERSION = 9                   # rosbag2 jazzy

class _Sink:
    """Unbuffered file for mcap.writer.Writer: every finished chunk reaches the OS at once
    (a SIGKILL loses only the chunk still open). Not a RawIOBase, so Writer does not wrap
    it in a BufferedWriter."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, 'wb', buffering=0)  # noqa: SIM115 (closed by BagWriter)
        self._pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            n = self._f.write(view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


@dataclass
class _Topic:
    name: str
    type_name: str
    channel_id: int
    qos_yaml: str
    type_hash: str


class BagWriter:
    """Write one self-contained rosbag2-style ``.mcap`` (see the module docstring).

    Thread-safe: :meth:`write`, :meth:`add_topic`, :meth:`flush` and :meth:`close` take
    one lock (``mcap.writer.Writer`` is not thread-safe).

    Parameters
    ----------
    path : path
        Output file; its directory is created. An existing file is overwritten.
    chunk_size : int
        Uncompressed bytes per chunk, > 0 (small: a killed writer loses at most one chunk).
    compression : {'zstd', 'lz4', 'none'}
        Chunk compression.
    prefixes : sequence of path, optional
        Where ``share/<pkg>/msg/*.msg`` are looked up; default ``AMENT_PREFIX_PATH``.
    """

    def __init__(self, path: str | os.PathLike, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = 'zstd', library: str = LIBRARY,
                 prefixes: Sequence[str | os.PathLike] | None = None) -> None:
        kinds = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                 'none': CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f'compression must be one of {sorted(kinds)}, got {compression!r}')
        if int(chunk_size) <= 0:
            raise ValueError(f'chunk_size must be > 0 bytes, got {chunk_size!r}')
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._prefixes = search_prefixes(prefixes)
        self._lock = threading.Lock()
        self._sink = _Sink(self.path)
        self._writer = FastWriter(self._sink, chunk_size=int(chunk_size),
                                   compression=kinds[compression])
        self._writer.start(profile=PROFILE, library=library)
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._by_channel: dict[int, _Topic] = {}
        self._seq: dict[int, int] = {}
        self._counts: dict[int, int] = {}
        self._first_log: int | None = None
        self._last_log = 0
        self._closed = False
        self._dropped_after_close = 0

    # -- set-up ------------------------------------------------------------------------
    def add_topic(self, topic: str, type_name: str, *,
                  offered_qos_profiles: Iterable[QosProfile] = (),
                  topic_type_hash: str | None = None) -> int:
        """Register a topic (schema once per type, one channel); return its channel id.

        Registering the same topic again with the same type returns the same id; with
        another type raises ``ValueError``.
        """
        if not topic.startswith('/'):
            raise ValueError(f'topic must be absolute (start with "/"), got {topic!r}')
        package, namespace, short = split_type(type_name)
        full = f'{package}/{namespace}/{short}'
        qos_yaml = qos_profiles_yaml(offered_qos_profiles)
        hash_ = type_hash(full, prefixes=self._prefixes) if topic_type_hash is None \
            else topic_type_hash
        with self._lock:
            self._check_open()
            known = self._topics.get(topic)
            if known is not None:
                if known.type_name != full:
                    raise ValueError(f'topic {topic} already recorded as {known.type_name}, '
                                     f'not {full}')
                return known.channel_id
            schema_id = self._schemas.get(full)
            if schema_id is None:
                encoding, text = message_definition(full, prefixes=self._prefixes)
                schema_id = self._writer.register_schema(full, encoding, text.encode('utf-8'))
                self._schemas[full] = schema_id
            channel_id = self._writer.register_channel(
                topic, MESSAGE_ENCODING, schema_id,
                {'offered_qos_profiles': qos_yaml, 'topic_type_hash': hash_})
            info = _Topic(topic, full, channel_id, qos_yaml, hash_)
            self._topics[topic] = info
            self._by_channel[channel_id] = info
            self._seq[channel_id] = 0
            self._counts[channel_id] = 0
            return channel_id

    def _add_raw_topic(self, topic: str, schema_name: str, schema_encoding: str,
                       schema_data: bytes, metadata: Mapping[str, str],
                       message_encoding: str = MESSAGE_ENCODING) -> int:
        """Register a channel with a schema given verbatim (used by :func:`recover`)."""
        with self._lock:
            self._check_open()
            known = self._topics.get(topic)
            if known is not None:
                return known.channel_id
            schema_id = 0
            if schema_name:
                schema_id = self._schemas.get(schema_name, 0)
                if not schema_id:
                    schema_id = self._writer.register_schema(schema_name, schema_encoding,
                                                             bytes(schema_data))
                    self._schemas[schema_name] = schema_id
            channel_id = self._writer.register_channel(topic, message_encoding, schema_id,
                                                       dict(metadata))
            info = _Topic(topic, schema_name, channel_id,
                          metadata.get('offered_qos_profiles', '[]'),
                          metadata.get('topic_type_hash', ''))
            self._topics[topic] = info
            self._by_channel[channel_id] = info
            self._seq[channel_id] = 0
            self._counts[channel_id] = 0
            return channel_id

    def _add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, dict(data))

    def channel_id(self, topic: str) -> int | None:
        """Channel id of a registered topic, else None."""
        info = self._topics.get(topic)
        return None if info is None else info.channel_id

    # -- hot path ----------------------------------------------------------------------
    def write(self, channel_id: int, data: bytes, log_time: int, publish_time: int,
              sequence: int | None = None) -> bool:
        """Append one serialized message (times in ns). False (dropped) once closed.

        ``sequence`` defaults to a per-channel counter starting at 1.
        """
        with self._lock:
            if self._closed:
                self._dropped_after_close += 1
                return False
            if sequence is None:
                sequence = self._seq[channel_id] + 1
            self._seq[channel_id] = sequence
            self._writer.add_message(channel_id, log_time, data, publish_time,
                                     sequence & 0xFFFFFFFF)
            self._counts[channel_id] += 1
            if self._first_log is None or log_time < self._first_log:
                self._first_log = log_time
            if log_time > self._last_log:
                self._last_log = log_time
            return True

    def write_many(self, items: Sequence[tuple[int, bytes, int, int]]) -> int:
        """Append a batch of (channel id, data, log_time ns, publish_time ns) under one lock.

        Sequences are counted per channel as in :meth:`write`. Returns how many were
        written (0 once closed: the batch is counted in :attr:`dropped_after_close`).
        """
        with self._lock:
            if self._closed:
                self._dropped_after_close += len(items)
                return 0
            add = self._writer.add_message
            seq, counts = self._seq, self._counts
            first, last = self._first_log, self._last_log
            for channel_id, data, log_time, publish_time in items:
                n = seq[channel_id] + 1
                seq[channel_id] = n
                add(channel_id, log_time, data, publish_time, n & 0xFFFFFFFF)
                counts[channel_id] += 1
                if first is None or log_time < first:
                    first = log_time
                if log_time > last:
                    last = log_time
            self._first_log, self._last_log = first, last
            return len(items)

    # -- state -------------------------------------------------------------------------
    @property
    def files(self) -> list[Path]:
        """The one file written (the interface of :class:`SplitBagWriter`)."""
        return [self.path]

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the OS so far (finished chunks; the open chunk is not counted)."""
        return self._sink.tell()

    @property
    def log_time_span(self) -> tuple[int | None, int]:
        """(first, last) log_time written, ns (first None before any message)."""
        return self._first_log, self._last_log

    def counts(self) -> dict[str, int]:
        """Messages written per topic (every registered topic, zeros included)."""
        with self._lock:
            return {t.name: self._counts[t.channel_id] for t in self._topics.values()}

    @property
    def message_count(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def dropped_after_close(self) -> int:
        """Messages handed to :meth:`write` after :meth:`close` (not written)."""
        return self._dropped_after_close

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f'bag {self.path} is already closed')

    def flush(self, *, fsync: bool = False) -> None:
        """Close the open chunk and push it to the OS (``fsync`` too if asked)."""
        with self._lock:
            if self._closed:
                return
            self._writer.flush()
            if fsync:
                self._sink.fsync()

    def finish(self) -> None:
        """Write the rosbag2 metadata record, statistics and summary; close the file.

        Idempotent (the same as :meth:`close`).
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.add_metadata(
                    'rosbag2', {'serialized_metadata': self._bag_metadata_yaml()})
                self._writer.finish()
                self._sink.fsync()
            finally:
                self._sink.close()

    close = finish

    def _bag_metadata_yaml(self) -> str:
        start = self._first_log or 0
        duration = max(0, self._last_log - start) if self._first_log is not None else 0
        total = sum(self._counts.values())
        topics = []
        for t in self._topics.values():
            qos = yaml.safe_load(t.qos_yaml) or []
            topics.append({
                'topic_metadata': {
                    'name': t.name, 'type': t.type_name,
                    'serialization_format': MESSAGE_ENCODING,
                    'offered_qos_profiles': qos, 'type_description_hash': t.type_hash},
                'message_count': self._counts[t.channel_id]})
        meta = {
            'version': BAG_METADATA_VERSION, 'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': total, 'topics_with_message_count': topics,
            'compression_format': '', 'compression_mode': '',
            'relative_file_paths': [self.path.name],
            'files': [{'path': self.path.name,
                       'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': total}],
            'custom_data': {}, 'ros_distro': ROS_DISTRO,
        }
        return yaml.safe_dump(meta, sort_keys=False)

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()
