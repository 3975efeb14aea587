"""Recovery of an MCAP file that its writer never finished (a crash, a power cut, a full disk).

An MCAP file is written front to back: header, then the data section (schemas,
channels, chunks of messages, metadata), then ``DataEnd``, the summary (indexes)
and the footer. A writer that stops early leaves a file with a valid beginning
and no summary. :func:`recover` reads the file with the ``mcap`` stream reader,
keeps every complete record up to the first damage (a chunk is kept whole, and
only if its CRC matches), and writes them into a new, indexed MCAP file.

The stream reader is given the file through :class:`_ExactReader`, which turns
a short read into an error: the reader alone would accept a record cut off by
the end of the file as if it were whole.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import struct
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, cast

from mcap.exceptions import InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from service.recording.channels import METADATA_RECOVERY

logger = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Opcode (1) + length (8) + summary_start (8) + summary_offset_start (8) + crc (4).
_FOOTER_RECORD_BYTES = 29
_FOOTER_OPCODE = 0x02


class RecoveryError(Exception):
    """The file cannot be recovered: not an MCAP file, or damaged before its header ended."""


@dataclass(frozen=True, slots=True)
class RecoveryReport:
    """What :func:`recover` kept, and where the damage started."""

    source: Path
    output: Path
    messages: int
    channels: int
    schemas: int
    chunks: int
    metadata: int
    attachments: int
    #: Bytes of the source after the last complete record (thrown away).
    truncated_bytes: int
    source_bytes: int
    #: What stopped the read ("" when the whole data section was intact).
    damage: str
    topics: tuple[str, ...]


def is_complete(path: Path) -> bool:
    """True when the file starts with the MCAP magic and ends with a footer, the closing
    magic and a readable summary: a file its writer finished. False for anything else,
    including a file that is not MCAP at all."""
    try:
        size = path.stat().st_size
        if size < 2 * len(MCAP_MAGIC) + _FOOTER_RECORD_BYTES:
            return False
        with path.open("rb") as stream:
            if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return False
            stream.seek(size - len(MCAP_MAGIC) - _FOOTER_RECORD_BYTES)
            tail = stream.read(_FOOTER_RECORD_BYTES + len(MCAP_MAGIC))
            opcode, length = struct.unpack_from("<BQ", tail)
            if opcode != _FOOTER_OPCODE or length != _FOOTER_RECORD_BYTES - 9:
                return False
            if tail[_FOOTER_RECORD_BYTES:] != MCAP_MAGIC:
                return False
            stream.seek(0)
            make_reader(stream).get_summary()
    except (OSError, McapError, ValueError, struct.error, EOFError):
        return False
    return True


class _Truncated(Exception):
    def __init__(self, offset: int) -> None:
        super().__init__(f"the file ends at offset {offset} inside a record")
        self.offset = offset


class _ExactReader:
    """A read-only stream whose ``read(n)`` returns exactly ``n`` bytes or raises."""

    def __init__(self, stream: IO[bytes]) -> None:
        self._stream = stream
        self.offset = 0

    def read(self, size: int = -1) -> bytes:
        data = self._stream.read(size)
        self.offset += len(data)
        if size >= 0 and len(data) < size:
            raise _Truncated(self.offset)
        return data


@dataclass
class SalvageResult:
    """Filled in while :class:`Salvage` is iterated."""

    header: Header | None = None
    good_end_offset: int = 0
    damage: str = ""
    data_end_reached: bool = False
    chunks: int = 0
    interrupted: bool = False
    orphan_messages: int = 0
    source_bytes: int = 0
    topics: set[str] = field(default_factory=set)


SalvagedRecord = Header | Schema | Channel | Message | Metadata | Attachment


class Salvage:
    """Iterates the complete records of a possibly damaged MCAP file, in file order.

    Yields the header first, then schemas, channels, messages (a chunk's
    messages only once the whole chunk was read and its CRC checked), metadata
    and attachments. Index and summary records are skipped: a writer rebuilds
    them. After the iteration, :attr:`result` says where the damage began.
    Raises :class:`RecoveryError` for a file that is not MCAP or has no
    complete header. ``stop`` (set from another thread) ends the iteration early.
    """

    def __init__(self, path: Path, *, stop: threading.Event | None = None) -> None:
        self.path = path
        self.result = SalvageResult()
        self._stop = stop

    def __iter__(self) -> Iterator[SalvagedRecord]:
        path = self.path
        try:
            stream = path.open("rb")
        except OSError as exc:
            raise RecoveryError(f"{path}: cannot open: {exc.strerror}") from exc
        with stream:
            size = os.fstat(stream.fileno()).st_size
            self.result.source_bytes = size
            head = stream.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                if not head:
                    what = "the file is empty"
                elif MCAP_MAGIC.startswith(head):
                    what = f"the file is {len(head)} bytes, shorter than the magic"
                else:
                    what = f"the file starts with {head!r}"
                raise RecoveryError(f"{path}: not an MCAP file (bad magic: {what})")
            stream.seek(0)
            exact = _ExactReader(stream)
            reader = StreamReader(cast(IO[bytes], exact), emit_chunks=True, record_size_limit=size)
            self.result.good_end_offset = len(MCAP_MAGIC)
            yield from self._walk(reader, exact)
        if self.result.header is None:
            raise RecoveryError(
                f"{path}: damaged beyond recovery: no complete MCAP header ({self.result.damage})")

    def _walk(self, reader: StreamReader, exact: _ExactReader) -> Iterator[SalvagedRecord]:
        result = self.result
        channel_topics: dict[int, str] = {}
        records = reader.records
        while True:
            if self._stop is not None and self._stop.is_set():
                result.interrupted = True
                result.damage = "interrupted"
                return
            start = result.good_end_offset
            try:
                record: McapRecord = next(records)
            except StopIteration:
                return
            except _Truncated:
                if exact.offset == start:
                    result.damage = f"the file ends at offset {start} without a footer"
                else:
                    result.damage = f"record at offset {start} is cut off by the end of the file"
                return
            except RecordLengthLimitExceeded as exc:
                result.damage = (f"record at offset {start} is cut off by the end of the file "
                                 f"(or its length is corrupt): {exc}")
                return
            except InvalidMagic as exc:
                result.damage = f"bad closing magic at offset {start}: {exc}"
                return
            except (McapError, ValueError, struct.error, UnicodeDecodeError, EOFError) as exc:
                result.damage = f"unreadable record at offset {start}: {exc}"
                return
            inner: list[McapRecord]
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # a damaged chunk: any decompressor or parse error
                    result.damage = f"damaged chunk at offset {start}: {exc}"
                    return
                result.chunks += 1
            elif isinstance(record, DataEnd):
                result.good_end_offset = exact.offset
                result.data_end_reached = True
                return
            elif isinstance(record, Footer):
                result.good_end_offset = exact.offset
                return
            else:
                inner = [record]
            if result.header is None and not isinstance(record, Header):
                result.damage = f"the first record (offset {start}) is not a header"
                return
            for item in inner:
                if isinstance(item, Header):
                    if result.header is None:
                        result.header = item
                        yield item
                elif isinstance(item, Channel):
                    channel_topics[item.id] = item.topic
                    yield item
                elif isinstance(item, Message):
                    topic = channel_topics.get(item.channel_id)
                    if topic is None:
                        result.orphan_messages += 1
                        continue
                    result.topics.add(topic)
                    yield item
                elif isinstance(item, Schema | Metadata | Attachment):
                    yield item
            result.good_end_offset = exact.offset


def recover(path: Path, out: Path, *, stop: threading.Event | None = None) -> RecoveryReport:
    """Write every complete record of ``path`` into a new, indexed MCAP file ``out``.

    ``out`` appears only once it is complete (written as ``out`` + ``.tmp``,
    fsync'd, renamed). The source is left untouched. Raises
    :class:`RecoveryError` when ``path`` is not MCAP or has no complete header,
    or when ``stop`` was set before the end (then no ``out`` is written).
    Other ``OSError`` (writing ``out``) propagate.
    """
    salvage = Salvage(path, stop=stop)
    tmp = out.with_name(out.name + ".tmp")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    counts = {"messages": 0, "metadata": 0, "attachments": 0}
    writer: Writer | None = None
    stream: IO[bytes] | None = None
    try:
        for record in salvage:
            if isinstance(record, Header):
                stream = tmp.open("wb")
                writer = Writer(stream, compression=CompressionType.ZSTD)
                library = f"{record.library} (recovered)" if record.library else "recovered"
                writer.start(profile=record.profile, library=library)
                continue
            assert writer is not None  # the header always comes first
            _copy_record(writer, record, schema_ids, channel_ids, counts)
        if salvage.result.interrupted:
            raise RecoveryError(f"{path}: recovery interrupted")
        assert writer is not None and stream is not None
        result = salvage.result
        truncated = result.source_bytes - result.good_end_offset if not result.data_end_reached else 0
        writer.add_metadata(METADATA_RECOVERY, {
            "source": str(path),
            "source_bytes": str(result.source_bytes),
            "truncated_bytes": str(truncated),
            "damage": result.damage,
            "recovered_at_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        })
        writer.finish()  # type: ignore[no-untyped-call]  # mcap 1.6 leaves it untyped
        stream.flush()
        os.fsync(stream.fileno())
        stream.close()
        stream = None
        os.replace(tmp, out)
        _fsync_directory(out.parent)
    except BaseException:
        if stream is not None:
            stream.close()
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return RecoveryReport(
        source=path,
        output=out,
        messages=counts["messages"],
        channels=len(channel_ids),
        schemas=len(schema_ids),
        chunks=result.chunks,
        metadata=counts["metadata"],
        attachments=counts["attachments"],
        truncated_bytes=truncated,
        source_bytes=result.source_bytes,
        damage=result.damage,
        topics=tuple(sorted(result.topics)),
    )


def _copy_record(writer: Writer, record: Any, schema_ids: dict[int, int],
                 channel_ids: dict[int, int], counts: dict[str, int]) -> None:
    if isinstance(record, Schema):
        if record.id not in schema_ids:
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
    elif isinstance(record, Channel):
        if record.id not in channel_ids:
            schema_id = schema_ids.get(record.schema_id, 0)
            channel_ids[record.id] = writer.register_channel(
                record.topic, record.message_encoding, schema_id, dict(record.metadata))
    elif isinstance(record, Message):
        writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                           record.publish_time, record.sequence)
        counts["messages"] += 1
    elif isinstance(record, Metadata):
        writer.add_metadata(record.name, dict(record.metadata))
        counts["metadata"] += 1
    elif isinstance(record, Attachment):
        writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                              record.data)
        counts["attachments"] += 1


def _fsync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def recovered_path(path: Path) -> Path:
    """``name.mcap`` -> ``name.recovered.mcap``."""
    stem = path.name[:-len(".mcap")] if path.name.endswith(".mcap") else path.name
    return path.with_name(f"{stem}.recovered.mcap")


def main_recover(argv_paths: list[Path], *, out_dir: Path | None = None, stdout: IO[str] | None = None,
                 stderr: IO[str] | None = None) -> int:
    """``neurotrack recover FILE...``: recover each incomplete file into ``<name>.recovered.mcap``
    (beside it, or in ``out_dir``); the originals are kept. Writes one line per file to ``stdout``.
    Exit code 0, or 2 when a file could not be recovered (the message, on ``stderr``, names it)."""
    out = stdout if stdout is not None else sys.stdout
    err = stderr if stderr is not None else sys.stderr
    code = 0
    for path in argv_paths:
        if not path.is_file():
            err.write(f"neurotrack recover: {path}: no such file\n")
            code = 2
            continue
        if is_complete(path):
            out.write(f"{path}: complete, nothing to recover\n")
            continue
        target = recovered_path(path) if out_dir is None else out_dir / recovered_path(path).name
        try:
            report = recover(path, target)
        except (RecoveryError, OSError) as exc:
            err.write(f"neurotrack recover: {exc}\n")
            code = 2
            continue
        out.write(f"{path}: {report.messages} messages on {report.channels} channels -> {target} "
                  f"({report.truncated_bytes} bytes cut: {report.damage or 'no damage'})\n")
    return code


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", type=Path, help="MCAP files a crash left incomplete")
    parser.add_argument("--out-dir", type=Path, default=None,
                        help="where the recovered files go (default: beside each file)")


def run(args: argparse.Namespace) -> int:
    return main_recover(list(args.files), out_dir=args.out_dir)
