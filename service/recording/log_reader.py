"""Reading recorded files for review: one message at a time, every chunk's CRC checked, damage named.

A complete file (summary and footer) is read through its chunk index, chunk by
chunk in file order and each chunk's messages in the order they were written
(the recorder writes in the order its callers queued), so memory holds one
chunk whatever the file's size. Every chunk's CRC is checked;
a chunk that does not decompress or whose CRC does not match is skipped and
reported as a :class:`Damage` (its byte offset and length, the time range it
held, and how many messages its index says it held), and the reading goes on
with the next chunk. What the file's own statistics promise, per topic, is
kept (:attr:`FileInfo.promised`), so the caller can tell what is missing.

A file its writer never finished (a crash) is read record by record up to the
damage (:class:`service.recording.mcap_recovery.Salvage`); it promises nothing.

Every file is first probed (:func:`probe`): complete or not, its run id and
index in the run (the ``neurotrack.run`` metadata), its first log time. A file
the recorder recovered carries its original's run id and index, so the two are
recognised as the same file of the same run (:func:`one_per_run_file`).
"""

from __future__ import annotations

import contextlib
import glob
import io
import logging
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader, make_reader
from mcap.records import Channel, Chunk, ChunkIndex, Message, MessageIndex, Metadata
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.summary import Summary

from service.recording import channels
from service.recording.mcap_recovery import RecoveryError, Salvage, is_complete

logger = logging.getLogger(__name__)

#: One message: topic, message encoding, log time (ns), data.
RawMessage = tuple[str, str, int, bytes]


class LogReadError(Exception):
    """A log cannot be read at all: no such file, not an MCAP file, damaged before its header ended."""


@dataclass(frozen=True, slots=True)
class Damage:
    """Part of a file that could not be read."""

    path: Path
    #: Byte offset where the unreadable part begins, and its length.
    offset: int
    length_bytes: int
    reason: str
    #: The log-time range it held (known for a chunk of a complete file).
    start_ns: int | None = None
    end_ns: int | None = None
    #: Messages lost, per topic, when the file's index says (a chunk's message index).
    lost: Counter[str] | None = None

    def describe(self) -> str:
        where = f"{self.path.name} bytes {self.offset}..{self.offset + self.length_bytes}"
        span = ""
        if self.start_ns is not None and self.end_ns is not None:
            span = f", log time {self.start_ns}..{self.end_ns} ({(self.end_ns - self.start_ns) / 1e9:.3f} s)"
        lost = f", {self.lost.total()} messages lost" if self.lost is not None else ""
        return f"{where} ({self.length_bytes} bytes{span}{lost}): {self.reason}"


@dataclass
class FileInfo:
    path: Path
    complete: bool
    size_bytes: int
    run_id: str = ""
    file_index: int | None = None
    first_log_time_ns: int | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    #: Messages per topic that the file's statistics promise (None for a file without a summary).
    promised: Counter[str] | None = None
    #: Messages read, per topic (filled in by :func:`read_messages`).
    read: Counter[str] = field(default_factory=Counter)
    damage: list[Damage] = field(default_factory=list)

    def missing(self) -> Counter[str]:
        """Messages the statistics promise and the reading did not find, per topic."""
        if self.promised is None:
            return Counter()
        return Counter({t: n - self.read[t] for t, n in self.promised.items() if n > self.read[t]})


# --- finding the files -----------------------------------------------------------------------

def expand_paths(paths: Sequence[Path]) -> list[Path]:
    """Files named, the ``*.mcap`` files of a directory, and glob patterns; each once."""
    found: list[Path] = []
    for given in paths:
        text = str(given)
        if given.is_dir():
            matches = sorted(p for p in given.glob("*.mcap") if p.is_file())
            if not matches:
                raise LogReadError(f"{given}: no .mcap files in this directory")
            found.extend(matches)
        elif any(ch in text for ch in "*?["):
            matches = sorted(Path(p) for p in glob.glob(text) if Path(p).is_file())
            if not matches:
                raise LogReadError(f"{given}: no file matches this pattern")
            found.extend(matches)
        elif given.is_file():
            found.append(given)
        else:
            raise LogReadError(f"{given}: no such file")
    unique: list[Path] = []
    seen: set[Path] = set()
    for path in found:
        key = path.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(path)
    return unique


def probe(path: Path) -> FileInfo:
    """What a file is, without reading its messages (a complete file: its summary; an incomplete
    one: its records up to the first message). Raises :class:`LogReadError` naming the file."""
    info = FileInfo(path, complete=is_complete(path), size_bytes=path.stat().st_size)
    if info.complete:
        try:
            with path.open("rb") as stream:
                reader = make_reader(stream)
                summary = reader.get_summary()
                for entry in reader.iter_metadata():
                    info.metadata.setdefault(entry.name, dict(entry.metadata))
        except (McapError, ValueError, OSError, EOFError) as exc:
            logger.warning("%s: the footer says complete but the summary cannot be read (%s); reading it "
                           "record by record", path, exc)
            info.complete = False
        else:
            if summary is not None and summary.statistics is not None:
                stats = summary.statistics
                info.promised = Counter()
                for channel_id, count in stats.channel_message_counts.items():
                    channel = summary.channels.get(channel_id)
                    info.promised[channel.topic if channel else f"<channel {channel_id}>"] += count
                info.first_log_time_ns = stats.message_start_time if stats.message_count else None
    if not info.complete:
        info.metadata.clear()
        try:
            for record in Salvage(path):
                if isinstance(record, Metadata):
                    info.metadata.setdefault(record.name, dict(record.metadata))
                elif isinstance(record, Message):
                    info.first_log_time_ns = record.log_time
                    break
        except RecoveryError as exc:
            raise LogReadError(str(exc)) from exc
    run = info.metadata.get(channels.METADATA_RUN, {})
    info.run_id = run.get("run_id", "")
    try:
        info.file_index = int(run["file_index"]) if "file_index" in run else None
    except ValueError:
        info.file_index = None
    return info


def one_per_run_file(infos: Sequence[FileInfo]) -> tuple[list[FileInfo], list[tuple[FileInfo, FileInfo]]]:
    """The files to read, one for each (run id, file index), ordered by first log time; and the
    (skipped, kept) pairs: a crashed file and its ``.recovered.mcap`` are one file of one run,
    and the complete one is read."""
    kept: dict[tuple[str, int | None] | Path, FileInfo] = {}
    skipped: list[tuple[FileInfo, FileInfo]] = []
    for info in infos:
        key: tuple[str, int | None] | Path = (info.run_id, info.file_index) if info.run_id else info.path
        other = kept.get(key)
        if other is None:
            kept[key] = info
            continue
        better = max((other, info), key=lambda i: (i.complete, i.size_bytes))
        worse = info if better is other else other
        kept[key] = better
        skipped.append((worse, better))
    ordered = sorted(kept.values(), key=lambda i: (i.first_log_time_ns or 0, str(i.path)))
    return ordered, skipped


# --- reading the messages ------------------------------------------------------------------

def read_messages(info: FileInfo) -> Iterator[RawMessage]:
    """The file's messages in the order written; counts them in ``info.read`` and notes what could
    not be read in ``info.damage``."""
    if info.complete:
        yield from _read_indexed(info)
    else:
        yield from _read_salvaged(info)


def _read_salvaged(info: FileInfo) -> Iterator[RawMessage]:
    topics: dict[int, tuple[str, str]] = {}
    salvage = Salvage(info.path)
    try:
        for record in salvage:
            if isinstance(record, Channel):
                topics[record.id] = (record.topic, record.message_encoding)
            elif isinstance(record, Message):
                topic, encoding = topics[record.channel_id]
                info.read[topic] += 1
                yield topic, encoding, record.log_time, record.data
    except RecoveryError as exc:
        raise LogReadError(str(exc)) from exc
    result = salvage.result
    cut = result.source_bytes - result.good_end_offset
    if cut > 0 or result.damage:
        info.damage.append(Damage(info.path, result.good_end_offset, cut,
                                  f"not finished by its writer: {result.damage or 'cut short'}"))


def _read_indexed(info: FileInfo) -> Iterator[RawMessage]:
    with info.path.open("rb") as stream:
        reader = SeekingReader(stream, validate_crcs=True)
        summary = reader.get_summary()
        if summary is None or not summary.chunk_indexes:
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                info.read[channel.topic] += 1
                yield channel.topic, channel.message_encoding, message.log_time, message.data
            return
        # Chunk by chunk in file order, each chunk's messages in the order written: one chunk in
        # memory at a time. (A log-time merge across chunks would open every chunk whose time range
        # overlaps: with the lock-step simulator's clock beside the recorder's wall-clock stats, that
        # is every chunk of the file.)
        for chunk_index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            for message in _chunk_messages(stream, summary, chunk_index, info):
                channel = summary.channels[message.channel_id]
                info.read[channel.topic] += 1
                yield channel.topic, channel.message_encoding, message.log_time, message.data


def _chunk_messages(stream: io.BufferedReader, summary: Summary, index: ChunkIndex,
                    info: FileInfo) -> list[Message]:
    try:
        stream.seek(index.chunk_start_offset + 1 + 8)
        chunk = Chunk.read(ReadDataStream(stream))
        records = breakup_chunk(chunk, validate_crc=True)
    except CRCValidationError as exc:
        reason = f"chunk CRC mismatch (recorded {exc.expected:#010x}, computed {exc.actual:#010x})"
    except Exception as exc:  # zstd, lz4 and the record parser raise their own kinds on garbage
        reason = f"chunk unreadable: {type(exc).__name__}: {exc}"
    else:
        return [r for r in records if isinstance(r, Message)]
    info.damage.append(Damage(info.path, index.chunk_start_offset, index.chunk_length, reason,
                              index.message_start_time, index.message_end_time,
                              _lost_by_index(stream, summary, index)))
    logger.warning("%s", info.damage[-1].describe())
    return []


def _lost_by_index(stream: io.BufferedReader, summary: Summary, index: ChunkIndex) -> Counter[str] | None:
    """The messages a chunk held, per topic, from its message index records (None if unreadable)."""
    lost: Counter[str] = Counter()
    try:
        stream.seek(index.chunk_start_offset + index.chunk_length)
        data = stream.read(index.message_index_length)
        with contextlib.suppress(EndOfFile):  # the stream reader's way to say the bytes ended
            for record in StreamReader(io.BytesIO(data), skip_magic=True).records:
                if isinstance(record, MessageIndex):
                    channel = summary.channels.get(record.channel_id)
                    lost[channel.topic if channel else f"<channel {record.channel_id}>"] += len(record.records)
    except Exception:  # the index may be as damaged as the chunk
        return None
    return lost if lost.total() or not index.message_index_offsets else None
