"""Checking, opening and recovering a bag (pure file-format logic, no rclpy).

:func:`check_bag` says whether a file is complete; :func:`open_bag` opens one and refuses a
truncated file with :class:`TruncatedBagError` (whose message names the offset and the exact
``--recover`` command); :func:`recover` salvages every readable message of a truncated file
into a new, complete bag.
"""

from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from inv_bag.mcap_bag import DEFAULT_CHUNK_SIZE, LIBRARY, MAGIC, BagWriter

__all__ = ['BagCheck', 'EmptyBagError', 'OpenBag', 'RecoveryReport', 'TruncatedBagError',
           'check_bag', 'open_bag', 'recover']

_RECORD_HEAD = struct.Struct('<BQ')        # opcode, length
_FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4    # opcode, length, two offsets, crc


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
