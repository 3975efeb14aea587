"""The recorder's MCAP writer writes exactly the bytes of mcap's own writer, and reads back."""

from __future__ import annotations

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from service.recording.message_writer import MessageWriter


def write(writer_class: type[Writer], compression: CompressionType, chunk_size: int, seed: int) -> bytes:
    """A file with two channels, messages out of time order, empty and large payloads, several chunks."""
    rng = random.Random(seed)
    stream = io.BytesIO()
    writer = writer_class(stream, chunk_size=chunk_size, compression=compression)
    writer.start(profile="", library="neurotrack test")
    if isinstance(writer, MessageWriter):
        assert writer._fast, "this mcap version's Writer is not what MessageWriter expects: the stock path ran"
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channels = [writer.register_channel(topic, "json", schema) for topic in ("/a", "/b")]
    log_time = 1_700_000_000_000_000_000
    for i in range(600):
        log_time += rng.randrange(-2_000_000, 10_000_000)  # now and then earlier than the one before
        data = bytes(rng.randrange(256) for _ in range(rng.choice([0, 1, 17, 200, 3000])))
        writer.add_message(rng.choice(channels), log_time, data, log_time + rng.randrange(5), sequence=i % 7)
        if i == 300:
            writer.flush()  # type: ignore[no-untyped-call]
    writer.finish()  # type: ignore[no-untyped-call]
    return stream.getvalue()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
@pytest.mark.parametrize("chunk_size", [1024, 1024 * 1024])
def test_the_file_is_byte_for_byte_the_stock_writers(compression: CompressionType, chunk_size: int) -> None:
    for seed in range(3):
        ours = write(MessageWriter, compression, chunk_size, seed)
        assert ours == write(Writer, compression, chunk_size, seed)
        messages = list(make_reader(io.BytesIO(ours)).iter_messages(log_time_order=False))
        assert len(messages) == 600
        assert [m.sequence for _, _, m in messages] == [i % 7 for i in range(600)]


def test_without_chunks_the_stock_method_writes() -> None:
    stream = io.BytesIO()
    writer = MessageWriter(stream, use_chunking=False)
    writer.start(profile="", library="x")
    channel = writer.register_channel("/a", "json", writer.register_schema("s", "jsonschema", b"{}"))
    writer.add_message(channel, 5, b"{}", 5)
    writer.finish()  # type: ignore[no-untyped-call]
    assert [m.data for _, _, m in make_reader(io.BytesIO(stream.getvalue())).iter_messages()] == [b"{}"]
