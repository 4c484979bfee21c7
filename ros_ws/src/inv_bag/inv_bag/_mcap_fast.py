"""The one place that touches private state of the ``mcap`` library: a faster add_message.

``mcap.writer.Writer.add_message`` (public) builds a ``Message`` record object and
makes five small buffer writes per message. Measured on this project's 2-core machine
(``tests/unit/test_mcap_bag.py`` / docs/recording.md, 100,000 messages of 80 bytes,
zstd chunks of 128 KiB): public path 3.4-5.4 us per message, this path 2.1-2.6 us.
At the suite's 3 recorded messages per lockstep step (a step is ~70 us), the public
path would cost another 4-8 us per step, so the fast path stays, here and nowhere
else.

It appends the same record bytes with one ``struct.pack`` and does the same
bookkeeping as ``Writer.add_message`` of mcap **1.6.0**: statistics, the open chunk's
time range, message index and message count, then the library's own chunk-size check.
The names it relies on are listed in :data:`PRIVATE_NAMES`; :func:`check_library`
refuses any other mcap version or a missing name, and the unit test
``test_fast_add_message_writes_the_same_file_as_the_library`` checks the output is
byte-identical to the public path's, so an upgrade fails a test loudly instead of
writing wrong files silently. Anything that does not apply (no open chunk builder,
e.g. unchunked writers) falls back to the public ``add_message``.
"""

from __future__ import annotations

import struct

import mcap
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

__all__ = ['FastWriter', 'PINNED_VERSION', 'PRIVATE_NAMES', 'check_library']

#: The mcap release this adapter was written and tested against (requirements.txt).
PINNED_VERSION = '1.6.0'

#: Private attributes of ``mcap.writer.Writer`` (name-mangled) and of its chunk builder used.
PRIVATE_NAMES = ('_Writer__chunk_builder', '_Writer__statistics',
                 '_Writer__maybe_finalize_chunk')
_CHUNK_BUILDER_NAMES = ('record_writer', 'num_messages', 'message_start_time',
                        'message_end_time', 'message_indices')

_MESSAGE_RECORD = struct.Struct('<BQHIQQ')   # opcode, length, channel, sequence, log, publish


def _version() -> str:
    try:
        from importlib.metadata import version
        return version('mcap')
    except Exception:  # noqa: BLE001 metadata missing: fall back to the module attribute
        return str(getattr(mcap, '__version__', 'unknown'))


def check_library(writer: Writer | None = None) -> None:
    """Refuse an mcap this adapter does not know (version or private layout).

    Parameters
    ----------
    writer : mcap.writer.Writer, optional
        A started, chunked writer whose private state is inspected too.

    Raises
    ------
    RuntimeError
        The installed mcap is not :data:`PINNED_VERSION`, or a private name is missing.
    """
    found = _version()
    if found != PINNED_VERSION:
        raise RuntimeError(
            f'inv_bag._mcap_fast is written against mcap {PINNED_VERSION}, found {found}: '
            'check FastWriter.add_message against the new Writer.add_message, then update '
            'PINNED_VERSION')
    if writer is not None:
        missing = [n for n in PRIVATE_NAMES if not hasattr(writer, n)]
        cb = getattr(writer, '_Writer__chunk_builder', None)
        if cb is not None:
            missing += [f'chunk_builder.{n}' for n in _CHUNK_BUILDER_NAMES if not hasattr(cb, n)]
            if not hasattr(getattr(cb, 'record_writer', None), '_buffer'):
                missing.append('chunk_builder.record_writer._buffer')
        if missing:
            raise RuntimeError(f'mcap {found} lacks the private names FastWriter relies on: '
                               f'{missing}')


class FastWriter(Writer):
    """``mcap.writer.Writer`` with a one-``pack`` ``add_message`` (see the module docstring)."""

    def start(self, profile: str = '', library: str = '') -> None:
        super().start(profile=profile, library=library)
        check_library(self)

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0):
        cb = self._Writer__chunk_builder
        if cb is None:
            return super().add_message(channel_id, log_time, data, publish_time, sequence)
        st = self._Writer__statistics
        if st.message_count == 0:
            st.message_start_time = log_time
        elif log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if cb.num_messages == 0:
            cb.message_start_time = log_time
        elif log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = cb.message_indices.get(channel_id)
        if not index:
            index = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id,
                                                                   records=[])
        buf = cb.record_writer._buffer
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_RECORD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence,
                                       log_time, publish_time))
        buf.write(data)
        self._Writer__maybe_finalize_chunk()
