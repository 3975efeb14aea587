"""``mcap.writer.Writer`` with a cheaper ``add_message``: the same bytes, a third of the calls.

The stock ``add_message`` builds a ``Message`` record object and writes it field by field through
the chunk's ``RecordBuilder`` (a ``struct.pack`` and a ``BytesIO.write`` per field, then a seek back
to patch the record's length): some ten Python calls per message, most of the writer thread's time at
the daemon's few hundred messages a second. :class:`MessageWriter` packs the record's header in one
``struct.pack`` and keeps the same books (the statistics, the chunk's time range and message index),
then ends the chunk where the writer would; a chunk's message indexes are written in two calls each
rather than two per message. The file is byte for byte the stock writer's
(``tests/test_recorder.py`` writes both and compares).

It keeps those books in the writer's own attributes, which are private to ``mcap``: where they are
not what this expects (another ``mcap`` version), or chunking is off, the stock method runs.
"""

from __future__ import annotations

import itertools
import struct
from typing import Any, Final

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

#: A Message record's header: opcode, record length, channel id, sequence, log time, publish time.
_MESSAGE_HEADER: Final = struct.Struct("<BQHIQQ")
_MESSAGE_OPCODE: Final = int(Opcode.MESSAGE)
#: The record's length counts the fields after the length: 2 + 4 + 8 + 8 bytes, then the data.
_MESSAGE_FIELDS_BYTES: Final = 22
#: A MessageIndex record's header: opcode, record length, channel id, length of the (time, offset) pairs.
_INDEX_HEADER: Final = struct.Struct("<BQHI")
_INDEX_OPCODE: Final = int(Opcode.MESSAGE_INDEX)


class PackedMessageIndex(MessageIndex):
    """A chunk's message index for one channel, written in two ``struct.pack`` calls rather than two
    calls per message (the same bytes as :meth:`mcap.records.MessageIndex.write`)."""

    def write(self, stream: RecordBuilder) -> None:
        pairs_bytes = 16 * len(self.records)
        stream.write(_INDEX_HEADER.pack(_INDEX_OPCODE, 6 + pairs_bytes, self.channel_id, pairs_bytes))
        stream.write(struct.pack(f"<{2 * len(self.records)}Q", *itertools.chain.from_iterable(self.records)))


class MessageWriter(Writer):
    """:class:`mcap.writer.Writer`, with :meth:`add_message` as in the module's docstring."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        chunk_builder = getattr(self, "_Writer__chunk_builder", None)
        statistics = getattr(self, "_Writer__statistics", None)
        record_writer = getattr(chunk_builder, "record_writer", None)
        self._fast = (chunk_builder is not None and statistics is not None
                      and hasattr(record_writer, "_buffer") and hasattr(chunk_builder, "message_indices")
                      and hasattr(chunk_builder, "num_messages") and hasattr(statistics, "channel_message_counts")
                      and hasattr(self, "_Writer__finalize_chunk") and hasattr(self, "_Writer__chunk_size"))
        self._chunk_builder = chunk_builder
        self._statistics = statistics

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        if not self._fast:
            super().add_message(channel_id, log_time, data, publish_time, sequence)
            return
        statistics = self._statistics
        assert statistics is not None
        if statistics.message_count == 0 or log_time < statistics.message_start_time:
            statistics.message_start_time = log_time
        if log_time > statistics.message_end_time:
            statistics.message_end_time = log_time
        statistics.channel_message_counts[channel_id] += 1
        statistics.message_count += 1
        chunk = self._chunk_builder
        assert chunk is not None
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        index = chunk.message_indices.get(channel_id)
        if not index:
            index = chunk.message_indices[channel_id] = PackedMessageIndex(channel_id=channel_id, records=[])
        buffer = chunk.record_writer._buffer
        index.records.append((log_time, buffer.tell()))
        chunk.num_messages += 1
        buffer.write(_MESSAGE_HEADER.pack(_MESSAGE_OPCODE, _MESSAGE_FIELDS_BYTES + len(data), channel_id, sequence,
                                          log_time, publish_time))
        buffer.write(data)
        if buffer.tell() > self._Writer__chunk_size:  # type: ignore[attr-defined]  # as __maybe_finalize_chunk
            self._Writer__finalize_chunk()  # type: ignore[attr-defined]
