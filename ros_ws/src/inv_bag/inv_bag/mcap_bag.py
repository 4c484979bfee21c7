"""MCAP bags with the rosbag2 (jazzy) conventions: writing, checking, recovering.

Pure file-format logic (no rclpy): the recorder node hands serialized CDR bytes to
:class:`BagWriter`; replay opens bags with :func:`open_bag`, which refuses a
truncated file with :class:`TruncatedBagError`; :func:`recover` salvages every
readable message of a truncated file into a new, complete bag.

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

import io
import os
import re
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import yaml
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType

from inv_bag._mcap_fast import FastWriter

__all__ = [
    'BagCheck',
    'BagWriter',
    'DefinitionNotFoundError',
    'EmptyBagError',
    'INFINITE_DURATION',
    'OpenBag',
    'QosProfile',
    'RecoveryReport',
    'SplitBagWriter',
    'bag_files',
    'TruncatedBagError',
    'check_bag',
    'message_definition',
    'open_bag',
    'qos_profiles_yaml',
    'recover',
    'schema_text',
    'type_hash',
]

__version__ = '0.1.0'

MAGIC = b'\x89MCAP0\r\n'
_RECORD_HEAD = struct.Struct('<BQ')        # opcode, length
_FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4    # opcode, length, two offsets, crc
DEFAULT_CHUNK_SIZE = 128 * 1024            # bytes of uncompressed records per chunk
PROFILE = 'ros2'
MESSAGE_ENCODING = 'cdr'
LIBRARY = f'inv_bag.mcap_bag/{__version__}; {LIBRARY_IDENTIFIER}'
ROS_DISTRO = 'jazzy'
BAG_METADATA_VERSION = 9                   # rosbag2 jazzy

#: ``RMW_DURATION_INFINITE`` as rosbag2 writes it, (sec, nsec).
INFINITE_DURATION = (9223372036, 854775807)

# --- message definitions ------------------------------------------------------------

# As in rosbag2_storage_mcap/src/message_definition_cache.cpp.
_PACKAGE_TYPENAME = re.compile(r'^([a-zA-Z][a-zA-Z0-9_]*)/((?:msg|srv)/)?([a-zA-Z][a-zA-Z0-9_]*)$')
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_IDL_FIELD_TYPE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string'})
_DELIMITER = '=' * 80 + '\n'
_MAX_DEPTH = 50


class DefinitionNotFoundError(LookupError):
    """No ``.msg`` (or ``.idl``) file for a type under any prefix searched."""


def _prefixes(prefixes: Sequence[str | os.PathLike] | None) -> list[Path]:
    if prefixes is None:
        prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return [Path(p) for p in prefixes]


def _split_type(name: str) -> tuple[str, str, str]:
    match = _PACKAGE_TYPENAME.match(name)
    if match is None:
        raise ValueError(f'type name {name!r} is not of the form pkg/msg/Type or pkg/Type')
    return match.group(1), (match.group(2) or 'msg/').rstrip('/'), match.group(3)


def _share_file(package: str, relative: str, prefixes: list[Path]) -> Path | None:
    # ament_index: the first prefix that registers the package owns its share/ dir.
    for prefix in prefixes:
        if (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / package).exists():
            candidate = prefix / 'share' / package / relative
            if candidate.is_file():
                return candidate
            break
    for prefix in prefixes:  # unregistered package (e.g. a bare share/ tree)
        candidate = prefix / 'share' / package / relative
        if candidate.is_file():
            return candidate
    return None


def _full_text(root: str, fmt: str, prefixes: list[Path]) -> str:
    ext = '.msg' if fmt == 'msg' else '.idl'
    seen: set[str] = set()
    cache: dict[str, tuple[str, list[str]]] = {}

    def load(name: str) -> tuple[str, list[str]]:
        if name not in cache:
            package, namespace, type_name = _split_type(name)
            path = _share_file(package, f'{namespace}/{type_name}{ext}', prefixes)
            if path is None:
                raise DefinitionNotFoundError(
                    f'no {ext} file for {name} under share/{package}/{namespace}/ of any of '
                    f'{[str(p) for p in prefixes]}')
            text = path.read_text(encoding='utf-8')
            if fmt == 'msg':
                deps = set()
                for m in _MSG_FIELD_TYPE.finditer(text):
                    t = m.group(1)
                    if t in _PRIMITIVE_TYPES:
                        continue
                    deps.add(t if '/' in t else f'{package}/{t}')
            else:
                deps = {m.group(1) for m in _IDL_FIELD_TYPE.finditer(text)}
            cache[name] = (text, sorted(deps))  # std::set order
        return cache[name]

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise ValueError(f'definition of {root} nests deeper than {_MAX_DEPTH} levels')
        text, deps = load(name)
        parts = [text]
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                tag = 'MSG: ' if fmt == 'msg' else 'IDL: '
                parts.append('\n' + _DELIMITER + tag + dep + '\n')
                parts.append(append(dep, depth - 1))
        return ''.join(parts)

    result = append(root, _MAX_DEPTH)
    if fmt == 'idl':
        result = _DELIMITER + 'IDL: ' + root + '\n' + result
    return result


def schema_text(type_name: str, *, prefixes: Sequence[str | os.PathLike] | None = None) -> str:
    """The ``ros2msg`` schema text of a message type, as rosbag2_storage_mcap builds it.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` (or ``pkg/Type``).
    prefixes : sequence of path, optional
        Install prefixes searched for ``share/<pkg>/msg/<Type>.msg``; default
        ``AMENT_PREFIX_PATH``.

    Raises
    ------
    DefinitionNotFoundError
        A ``.msg`` of the type or of one of its dependencies is missing.
    """
    return _full_text(type_name, 'msg', _prefixes(prefixes))


def message_definition(type_name: str, *,
                       prefixes: Sequence[str | os.PathLike] | None = None) -> tuple[str, str]:
    """(schema encoding, schema text) as rosbag2 stores it: ``ros2msg``, else ``ros2idl``.

    Returns ``('', '')`` when neither definition exists (rosbag2 then leaves it empty).
    """
    paths = _prefixes(prefixes)
    try:
        return 'ros2msg', _full_text(type_name, 'msg', paths)
    except DefinitionNotFoundError:
        pass
    try:
        return 'ros2idl', _full_text(type_name, 'idl', paths)
    except DefinitionNotFoundError:
        return '', ''


def type_hash(type_name: str, *, prefixes: Sequence[str | os.PathLike] | None = None) -> str:
    """``RIHS01_<hex>`` of a type from its generated ``.json`` type description, or ``''``."""
    try:
        package, namespace, short = _split_type(type_name)
    except ValueError:
        return ''
    path = _share_file(package, f'{namespace}/{short}.json', _prefixes(prefixes))
    if path is None:
        return ''
    import json
    try:
        hashes = json.loads(path.read_text(encoding='utf-8')).get('type_hashes', [])
    except (OSError, ValueError):
        return ''
    full = f'{package}/{namespace}/{short}'
    for entry in hashes:
        if entry.get('type_name') == full:
            return str(entry.get('hash_string', ''))
    return ''


# --- QoS --------------------------------------------------------------------------------

@dataclass(frozen=True)
class QosProfile:
    """A QoS profile as rosbag2 records it (``rmw_qos_profile_t`` with policy names).

    Durations are ``(sec, nsec)``; policies are rmw's lower-case names (``keep_last``,
    ``reliable``, ``transient_local``, ``automatic``, ``unknown``, ...).
    """

    history: str = 'unknown'
    depth: int = 0
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline: tuple[int, int] = INFINITE_DURATION
    lifespan: tuple[int, int] = INFINITE_DURATION
    liveliness: str = 'automatic'
    liveliness_lease_duration: tuple[int, int] = INFINITE_DURATION
    avoid_ros_namespace_conventions: bool = False

    def to_dict(self) -> dict:
        """The YAML map rosbag2 writes (``Rosbag2QoS`` encode, version 9)."""
        def t(v):
            return {'sec': int(v[0]), 'nsec': int(v[1])}
        return {
            'history': self.history, 'depth': int(self.depth),
            'reliability': self.reliability, 'durability': self.durability,
            'deadline': t(self.deadline), 'lifespan': t(self.lifespan),
            'liveliness': self.liveliness,
            'liveliness_lease_duration': t(self.liveliness_lease_duration),
            'avoid_ros_namespace_conventions': bool(self.avoid_ros_namespace_conventions),
        }


def qos_profiles_yaml(profiles: Iterable[QosProfile]) -> str:
    """``offered_qos_profiles`` text, laid out as yaml-cpp's ``YAML::Dump`` does."""
    items = []
    for p in profiles:
        lines = []
        for key, value in p.to_dict().items():
            if isinstance(value, dict):
                lines.append(f'{key}:')
                lines.extend(f'  {k}: {v}' for k, v in value.items())
            elif isinstance(value, bool):
                lines.append(f'{key}: {"true" if value else "false"}')
            else:
                lines.append(f'{key}: {value}')
        items.append('- ' + '\n  '.join(lines))
    return '\n'.join(items) if items else '[]'


# --- writing ----------------------------------------------------------------------------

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
        self._prefixes = _prefixes(prefixes)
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
        package, namespace, short = _split_type(type_name)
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


# --- checking and opening ---------------------------------------------------------------

class EmptyBagError(ValueError):
    """A 0-byte file: its writer never wrote even the header (nothing to recover)."""


class TruncatedBagError(ValueError):
    """A ``.mcap`` without footer/summary: its writer never finished it (killed, crashed,
    disk full). ``readable_until`` is the byte offset where its last complete record ends."""

    def __init__(self, path: str | os.PathLike, size: int, readable_until: int,
                 detail: str = '') -> None:
        self.path = Path(path)
        self.size = size
        self.readable_until = readable_until
        msg = (f'{self.path} is a truncated MCAP file: it has no footer/summary (the '
               f'recorder did not finish it, e.g. it was killed); {size} bytes, the last '
               f'complete record ends at byte {readable_until}'
               + (f' ({detail})' if detail else '')
               + f'. Recover what is readable with: ./run replay {self.path} --recover OUT.mcap')
        super().__init__(msg)


@dataclass(frozen=True)
class BagCheck:
    """What :func:`check_bag` found."""

    path: Path
    size: int
    complete: bool               # footer, summary and closing magic present
    readable_until: int          # end of the last complete record, bytes
    message_count: int | None    # from the statistics (complete bags only)
    reason: str                  # one readable sentence

    def __str__(self) -> str:
        return self.reason


def _scan(data: bytes) -> tuple[int, bool, str]:
    """Walk the record framing of an MCAP byte string without decoding.

    Returns (end of the last complete record, footer seen, why the walk stopped).
    """
    if not data:
        return 0, False, 'the file is empty (0 bytes): nothing was ever written to it'
    if len(data) < len(MAGIC):
        if MAGIC.startswith(data):
            return 0, False, 'file ends inside the leading magic'
        raise ValueError('not an MCAP file (bad leading magic)')
    if data[:len(MAGIC)] != MAGIC:
        raise ValueError('not an MCAP file (bad leading magic)')
    pos = len(MAGIC)
    size = len(data)
    while True:
        if pos + _RECORD_HEAD.size > size:
            return pos, False, ('file ends between records' if pos == size
                                else 'file ends inside a record header')
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        end = pos + _RECORD_HEAD.size + length
        if end > size:
            name = Opcode(opcode).name if opcode in Opcode._value2member_map_ else str(opcode)
            return pos, False, f'file ends inside a {name} record that starts at byte {pos}'
        pos = end
        if opcode == Opcode.FOOTER:
            return pos, True, 'footer'


def _read(path: Path) -> bytes:
    """The file's bytes; errors name the path."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f'no bag at {path}') from None
    except IsADirectoryError:
        raise IsADirectoryError(f'{path} is a directory, not an .mcap file') from None
    except OSError as exc:
        raise OSError(f'cannot read {path}: {exc.strerror or exc}') from None


def _why(exc: BaseException) -> str:
    """A non-empty reason for an exception (some mcap errors carry no message)."""
    text = str(exc).strip()
    return f'{type(exc).__name__}: {text}' if text else f'{type(exc).__name__} (no detail given)'


def check_bag(path: str | os.PathLike) -> BagCheck:
    """Say whether an ``.mcap`` is complete (summary and footer) or truncated.

    Raises ``ValueError`` if it is not an MCAP file at all.
    """
    path = Path(path)
    data = _read(path)
    size = len(data)
    if size == 0:
        return BagCheck(path, 0, False, 0, None,
                        f'{path} is empty (0 bytes): it is not a bag and has nothing to recover')
    complete_tail = (size >= 2 * len(MAGIC) + _FOOTER_RECORD_SIZE
                     and data.endswith(MAGIC)
                     and data[size - len(MAGIC) - _FOOTER_RECORD_SIZE] == Opcode.FOOTER)
    if complete_tail and data.startswith(MAGIC):
        with open(path, 'rb') as f:
            try:
                summary = make_reader(f).get_summary()
            except (McapError, struct.error, ValueError, EOFError) as exc:
                summary = None
                why = f'its summary cannot be read: {exc}'
            else:
                why = 'it has a footer but no summary section'
        if summary is not None and summary.statistics is not None:
            n = summary.statistics.message_count
            return BagCheck(path, size, True, size, n,
                            f'{path} is complete: {n} messages on '
                            f'{len(summary.channels)} topics, summary and footer present')
        return BagCheck(path, size, False, size, None, f'{path} is not usable: {why}')
    try:
        readable, _footer, why = _scan(data)
    except ValueError as exc:
        raise ValueError(f'{path}: {exc}') from None
    return BagCheck(path, size, False, readable, None,
                    str(TruncatedBagError(path, size, readable, why)))


class OpenBag:
    """A complete bag opened for reading (see :func:`open_bag`); a context manager.

    Attributes
    ----------
    reader : mcap.reader.McapReader
        Seeking reader over the file.
    summary : mcap.summary.Summary
        Schemas, channels, statistics, chunk indexes.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file = open(path, 'rb')  # noqa: SIM115 (closed in close())
        try:
            self.reader = make_reader(self._file)
            self.summary = self.reader.get_summary()
        except BaseException:
            self._file.close()
            raise

    def topics(self) -> dict[str, str]:
        """{topic: pkg/msg/Type}."""
        return {c.topic: self.summary.schemas[c.schema_id].name
                for c in self.summary.channels.values()}

    def counts(self) -> dict[str, int]:
        """{topic: message count} from the statistics."""
        per = self.summary.statistics.channel_message_counts
        return {c.topic: per.get(cid, 0) for cid, c in self.summary.channels.items()}

    def messages(self, topics: Iterable[str] | None = None,
                 ) -> Iterator[tuple[str, str, int, int, bytes]]:
        """(topic, type, log_time ns, publish_time ns, CDR bytes) in log-time order."""
        for schema, channel, message in self.reader.iter_messages(
                topics=list(topics) if topics is not None else None, log_time_order=True):
            yield channel.topic, schema.name, message.log_time, message.publish_time, \
                message.data

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> 'OpenBag':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_bag(path: str | os.PathLike) -> OpenBag:
    """Open a complete bag for reading.

    Raises
    ------
    TruncatedBagError
        The file has no footer/summary (unfinished); the message says where it ends and
        how to recover it.
    FileNotFoundError, ValueError
        Missing file; not an MCAP file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no bag at {path}')
    check = check_bag(path)
    if check.size == 0:
        raise EmptyBagError(check.reason)
    if not check.complete:
        raise TruncatedBagError(path, check.size, check.readable_until,
                                '' if check.readable_until < check.size or
                                check.message_count is None else check.reason)
    return OpenBag(path)


# --- recovery ---------------------------------------------------------------------------

@dataclass
class RecoveryReport:
    """What :func:`recover` salvaged."""

    source: Path
    output: Path | None              # None: nothing readable, no file written
    source_size: int
    source_complete: bool            # the source already had its footer
    readable_until: int              # end of the last complete record in the source
    stopped: str                     # why reading stopped
    counts: dict[str, int] = field(default_factory=dict)   # recovered messages per topic
    chunks_read: int = 0
    chunks_damaged: int = 0          # complete but undecodable chunks (skipped)
    loose_messages: int = 0          # messages outside chunks

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    @property
    def bytes_lost(self) -> int:
        return self.source_size - self.readable_until

    def __str__(self) -> str:
        per = ', '.join(f'{t}: {n}' for t, n in sorted(self.counts.items())) or 'none'
        state = 'complete' if self.source_complete else 'truncated'
        if self.source_size == 0:
            return f'{self.source} is empty (0 bytes): nothing to recover, no file written'
        into = (f'into {self.output}' if self.output is not None
                else 'so no file was written')
        return (f'recovered {self.message_count} messages from {self.source} ({state}, '
                f'{self.source_size} bytes; readable up to byte {self.readable_until}, '
                f'{self.bytes_lost} bytes lost: {self.stopped}; {self.chunks_read} chunks '
                f'read, {self.chunks_damaged} damaged) {into}. Per topic: {per}')


def recover(src: str | os.PathLike, dst: str | os.PathLike, *,
            chunk_size: int = DEFAULT_CHUNK_SIZE) -> RecoveryReport:
    """Copy every readable message of a (possibly truncated) ``.mcap`` into a valid bag.

    Reads the source with a non-strict streaming pass (record framing first, then
    :class:`mcap.stream_reader.StreamReader` over the complete records; a chunk that does
    not decode is skipped and counted); writes schemas, channels (with their metadata)
    and messages (log/publish time, sequence) unchanged, then a summary. The output is
    written as ``dst.part`` and renamed to ``dst`` only if at least one message was
    recovered; otherwise no file is left and ``report.output`` is None.

    Raises
    ------
    FileNotFoundError, OSError, ValueError
        The source is missing, unreadable or not an MCAP file (the message names it).
    """
    src, dst = Path(src), Path(dst)
    if dst.exists() and src.resolve() == dst.resolve():
        raise ValueError(f'recover writes a new file: the output {dst} must differ from the '
                         f'source {src}')
    data = _read(src)
    try:
        readable, footer, stopped = _scan(data)
    except ValueError as exc:
        raise ValueError(f'{src}: {exc}') from None
    part = dst.with_name(dst.name + '.part')
    if footer:
        stopped = 'source is complete'
    report = RecoveryReport(src, dst, len(data), footer, readable, stopped)
    body = io.BytesIO(data[len(MAGIC):readable] if readable > len(MAGIC) else b'')
    reader = StreamReader(body, skip_magic=True, emit_chunks=True)
    out: BagWriter | None = None
    schemas: dict[int, Schema] = {}
    channels: dict[int, int] = {}      # source channel id -> output channel id
    topics: dict[int, str] = {}
    metadata: list = []

    def writer(library: str = LIBRARY) -> BagWriter:
        nonlocal out
        if out is None:
            out = BagWriter(part, chunk_size=chunk_size, library=library)
        return out

    def handle(record) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.id in channels:
                return
            schema = schemas.get(record.schema_id)
            channels[record.id] = writer()._add_raw_topic(
                record.topic, schema.name if schema else '', schema.encoding if schema else '',
                schema.data if schema else b'', dict(record.metadata),
                record.message_encoding)
            topics[record.id] = record.topic
            report.counts.setdefault(record.topic, 0)
        elif isinstance(record, Message):
            cid = channels.get(record.channel_id)
            if cid is None:
                return  # its channel record is lost: nothing says how to decode it
            writer().write(cid, record.data, record.log_time, record.publish_time,
                           sequence=record.sequence)
            report.counts[topics[record.channel_id]] += 1

    try:
        try:
            for record in reader.records:
                if isinstance(record, Header):
                    writer(record.library or LIBRARY)
                elif isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception:  # noqa: BLE001 a damaged chunk is skipped and counted
                        report.chunks_damaged += 1
                        continue
                    report.chunks_read += 1
                    for r in inner:
                        handle(r)
                elif isinstance(record, Message):
                    report.loose_messages += 1
                    handle(record)
                elif isinstance(record, (Schema, Channel)):
                    handle(record)
                elif isinstance(record, Metadata) and record.name != 'rosbag2':
                    metadata.append(record)
                elif isinstance(record, Footer):
                    break
        except (McapError, struct.error, ValueError, EOFError) as exc:
            report.stopped = f'{report.stopped}; decoding stopped early: {_why(exc)}'
        if report.message_count and out is not None:
            for m in metadata:
                out._add_metadata(m.name, dict(m.metadata))
    finally:
        if out is not None:
            out.close()
    if report.message_count:     # only a bag with something in it replaces dst
        os.replace(part, dst)
    else:
        part.unlink(missing_ok=True)
        report.output = None
    return report
