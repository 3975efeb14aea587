"""The files of one recorded run: their names, opening one (locked, with its header records), finishing it.

Files are named ``<run_prefix>-<UTC start>-<index>.mcap`` (e.g.
``neurotrack-20261212T182233Z-000.mcap``); a second run started in the same
second gets ``<stamp>.2``. Every file is complete in itself: schemas,
channels, the metadata records (``neurotrack.config`` as the caller gave it,
``neurotrack.run`` added here) and the fixed ``map -> local_ned`` transform.
Files being written are held with an exclusive ``flock``, so that no recorder
"recovers" a file another live process is still writing.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import platform
import socket
import time
from collections.abc import Mapping
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import IO, Final, Literal

from mcap.writer import CompressionType

from service.recording import channels
from service.recording.message_writer import MessageWriter

Compression = Literal["zstd", "lz4", "none"]
COMPRESSION: Final[Mapping[str, CompressionType]] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


def errno_text(exc: OSError) -> str:
    """``No space left on device (ENOSPC, errno 28)``: what a log line should say of an OSError."""
    code = exc.errno
    if code is None:
        return str(exc)
    name = errno.errorcode.get(code, str(code))
    return f"{exc.strerror or os.strerror(code)} ({name}, errno {code})"


def fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def package_version() -> str:
    try:
        return importlib_metadata.version("neurotrack")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


class OpenFile:
    """One MCAP file of the run, open for writing and locked."""

    def __init__(self, path: Path, compression: CompressionType, chunk_size: int) -> None:
        self.path = path
        self.stream: IO[bytes] = path.open("xb")
        try:
            fcntl.flock(self.stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            self.writer = MessageWriter(self.stream, chunk_size=chunk_size, compression=compression)
            self.writer.start(profile="", library=f"neurotrack {package_version()}")
        except BaseException:
            self.stream.close()
            raise
        self.channel_ids: dict[str, int] = {}
        self.opened_monotonic_s = time.monotonic()
        self.unflushed_messages = 0

    def size_bytes(self) -> int:
        return self.stream.tell()

    def add(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """One message on ``topic`` (registering its schema and channel on first use)."""
        channel_id = self.channel_ids.get(topic)
        if channel_id is None:
            spec = channels.CHANNELS[topic]
            schema_id = self.writer.register_schema(spec.schema_name, channels.SCHEMA_ENCODING,
                                                    spec.schema_bytes())
            channel_id = self.writer.register_channel(topic, channels.MESSAGE_ENCODING, schema_id)
            self.channel_ids[topic] = channel_id
        self.writer.add_message(channel_id, log_time_ns, data, log_time_ns)
        self.unflushed_messages += 1

    def add_map_transform(self) -> None:
        """The fixed ``map -> local_ned`` transform: at the start of each file and with each stats tick,
        so Foxglove has it wherever playback starts."""
        now_ns = time.time_ns()
        self.add(channels.TOPIC_TF, channels.encode(channels.map_transform_message(now_ns)), now_ns)

    def flush(self) -> int:
        """End the chunk in progress and flush the stream; returns the messages it made durable."""
        self.writer.flush()  # type: ignore[no-untyped-call]  # mcap 1.6 leaves it untyped
        flushed, self.unflushed_messages = self.unflushed_messages, 0
        return flushed

    def finish(self) -> tuple[int, int]:
        """Summary, footer, fsync, close. Returns (messages made durable, the file's size in bytes)."""
        self.writer.finish()  # type: ignore[no-untyped-call]
        self.stream.flush()
        os.fsync(self.stream.fileno())
        size = self.stream.tell()
        self.stream.close()
        flushed, self.unflushed_messages = self.unflushed_messages, 0
        return flushed, size

    def close_quietly(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.stream.close()


class RunFiles:
    """Names and opens the files of one run in ``directory``."""

    def __init__(self, directory: Path, run_prefix: str, compression: Compression, chunk_size_bytes: int,
                 metadata: Mapping[str, Mapping[str, str]], flush_interval_s: float) -> None:
        self.directory = directory
        self.run_prefix = run_prefix
        self.compression: Compression = compression
        self.chunk_size_bytes = chunk_size_bytes
        self.metadata = metadata
        self.flush_interval_s = flush_interval_s
        self.run_stamp = ""
        self.run_id = ""
        self.start_ns = 0
        #: This run's files, in order (the last one may still be open).
        self.paths: list[Path] = []
        #: The file being opened or written (named by a failure).
        self.active_path = directory

    def begin(self) -> None:
        """Choose the run's stamp (unique in the directory) from the wall clock now."""
        self.start_ns = time.time_ns()
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(self.start_ns / 1e9))
        candidate, n = stamp, 1
        while any(self.directory.glob(f"{self.run_prefix}-{candidate}-*")):
            n += 1
            candidate = f"{stamp}.{n}"
        self.run_stamp = candidate
        self.run_id = f"{self.run_prefix}-{self.run_stamp}"

    def path_for(self, index: int) -> Path:
        return self.directory / f"{self.run_prefix}-{self.run_stamp}-{index:03d}.mcap"

    def open(self, index: int) -> OpenFile:
        """Create file ``index`` with its metadata and the map transform, flushed to the kernel."""
        path = self.path_for(index)
        self.active_path = path
        opened = OpenFile(path, COMPRESSION[self.compression], self.chunk_size_bytes)
        self.paths.append(path)
        try:
            for name, record in self.metadata.items():
                opened.writer.add_metadata(name, dict(record))
            opened.writer.add_metadata(channels.METADATA_RUN, self.run_metadata(index))
            opened.add_map_transform()
            # Flushed to the kernel now, counted as written with the next flush.
            opened.writer.flush()  # type: ignore[no-untyped-call]  # mcap 1.6 leaves it untyped
        except BaseException:
            opened.close_quietly()
            raise
        return opened

    def run_metadata(self, index: int) -> dict[str, str]:
        return {
            "run_id": self.run_id,
            "start_time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.start_ns / 1e9)),
            "start_time_ns": str(self.start_ns),
            "hostname": socket.gethostname(),
            "version": package_version(),
            "python": platform.python_version(),
            "pid": str(os.getpid()),
            "file_index": str(index),
            "compression": self.compression,
            "flush_interval_s": repr(self.flush_interval_s),
        }
