"""The recorder's writer thread: the queue the callers fill, batching, flush/fsync, rotation, failure.

The callers' side only appends items to a bounded queue (:meth:`WriterThread.put`
never blocks and never raises: a full queue drops the item and counts it). With
``backpressure`` (a lock-step simulation, where no real time is at stake) a
full queue makes the caller wait for room instead, so nothing is dropped. The
thread takes items in batches, turns them into JSON, feeds the ``mcap`` writer
(which compresses chunks) and owns the open file. Callers never wake it (a
wake-up per item costs the caller a lock and both threads a context switch,
hundreds of times a second): it looks at the queue every ``WRITER_INTERVAL_S``
and takes what came meanwhile; it lets the GIL go every
``ITEMS_PER_GIL_YIELD`` items, so that the event loop never waits behind a
batch. Raw traffic (``/can/*``, ``/mavlink/*``) taken in one look becomes one
message per topic (:data:`service.recording.channels.RAW_TRAFFIC_BATCH_SCHEMA`):
hundreds of frames a second cost a few records, not one MCAP record and one
JSON encoding each.

``mcap.writer.Writer.flush()`` (public since mcap 1.4) ends the chunk in
progress, writes it with its message index and flushes the stream. The thread
calls it every ``flush_interval_s``, so a process killed with SIGKILL leaves a
file whose data up to the last flush is in the kernel; ``os.fsync`` every
``fsync_interval_s`` bounds what a power cut loses. A file is rotated (finished,
and the next index opened) when it reaches ``rotate_max_bytes`` (checked
between batches, so a file may pass it by about one chunk) or is
``rotate_max_duration_s`` old.

Any ``OSError`` while writing stops the recording with one logged error that
names the path and the errno (:attr:`WriterThread.failure`); later items are
counted as dropped.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from service.recording import channels
from service.recording.run_files import OpenFile, RunFiles, errno_text, fsync_directory

logger = logging.getLogger("service.recording.recorder")

#: How often /recorder/stats is written, at most (also at the end of each file).
STATS_INTERVAL_S: Final = 1.0
#: Items the writer thread handles before it looks at its clocks again.
BATCH: Final = 256
#: How long the writer thread sleeps between looks at its queue (what a record may wait before it is
#: encoded; a crash loses at most ``flush_interval_s`` anyway, and the live view has its own path).
#: Each look costs the thread a wake-up and the raw traffic a message per topic: 0.2 s rather than
#: 0.05 s took the thread from some 1.6 % to 1.3 % of a core in bench_daemon's CAN run at 100 Hz.
WRITER_INTERVAL_S: Final = 0.2
#: Items the writer thread handles before it lets other threads have the GIL: without this it keeps the
#: interpreter for a whole batch (milliseconds), and the control loop waits up to the switch interval
#: (5 ms) for it, which a 1 kHz loop cannot.
ITEMS_PER_GIL_YIELD: Final = 8
#: How often a caller waiting for room (back-pressure) looks again.
_ROOM_POLL_S: Final = 0.001

# Queue items: (kind, topic, payload, log_time_ns, message_count)
Item = tuple[int, str, Any, int, int]
KIND_MESSAGE: Final = 0
KIND_STEP: Final = 1
STOP: Final[Item] = (-1, "", None, 0, 0)


@dataclass(frozen=True, slots=True)
class RecorderFailure:
    """Why the recording stopped."""

    path: Path
    errno: int | None
    message: str

    def __str__(self) -> str:
        return self.message


def _is_log_time_ns(value: object) -> bool:
    """An MCAP log time: an unsigned 64-bit integer of nanoseconds (not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 2**64


class WriterThread:
    """The queue and the thread that empties it into the run's files."""

    def __init__(self, files: RunFiles, *, queue_max_messages: int, flush_interval_s: float,
                 fsync_interval_s: float, rotate_max_bytes: int | None,
                 rotate_max_duration_s: float | None, backpressure: bool = False) -> None:
        self.files = files
        self.backpressure = backpressure
        self.flush_interval_s = flush_interval_s
        self.fsync_interval_s = fsync_interval_s
        self.rotate_max_bytes = rotate_max_bytes
        self.rotate_max_duration_s = rotate_max_duration_s
        # deque.append and popleft are atomic: the callers' side takes no lock.
        self.queue: deque[Item] = deque()
        self.queue_max = queue_max_messages
        self.accepting = False
        self.failure: RecorderFailure | None = None
        self.file: OpenFile | None = None
        self.file_index = 0
        self.written = 0
        self.dropped = 0
        self.rejected = 0
        self.bytes = 0
        self._bytes_closed_files = 0
        self._lock = threading.Lock()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._overflow_warned = False
        self._rejected_topics: set[str] = set()

    # --- the callers' side ----------------------------------------------------------------------

    def put(self, item: Item) -> None:
        if not self.accepting:
            self.count_dropped(item[4])
            return
        if self.backpressure:
            self._put_waiting(item)
            return
        if len(self.queue) < self.queue_max:
            self.queue.append(item)
            return
        self.count_dropped(item[4])
        if not self._overflow_warned:
            self._overflow_warned = True
            logger.warning("recorder queue full (%d waiting): dropping records, counted in %s",
                           self.queue_max, channels.TOPIC_RECORDER_STATS)

    def _put_waiting(self, item: Item) -> None:
        """Back-pressure: wait for room, as long as the thread takes items (a failure or close ends
        the wait, and the item is counted as dropped)."""
        while self.accepting:
            if len(self.queue) < self.queue_max:
                self.queue.append(item)
                return
            time.sleep(_ROOM_POLL_S)
        self.count_dropped(item[4])

    def count_dropped(self, count: int) -> None:
        with self._lock:
            self.dropped += count

    # --- lifecycle --------------------------------------------------------------------------------

    def start(self, first: OpenFile) -> None:
        """Write into ``first`` (already open) from now on."""
        self.file = first
        self.file_index = 0
        self.accepting = True
        self._thread = threading.Thread(target=self._main, name="mcap-recorder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Refuse new items; the thread writes what is queued, finishes the file and ends."""
        self.accepting = False
        self.queue.append(STOP)
        self._stop_event.set()  # wakes the thread

    def join(self) -> None:
        if self._thread is not None:
            self._thread.join()

    # --- the thread -------------------------------------------------------------------------------

    def _main(self) -> None:
        try:
            self._loop()
        except OSError as exc:
            self._fail(exc)
        except BaseException as exc:  # a bug must not kill recording silently
            logger.exception("recorder writer thread failed")
            self._fail(exc)
        finally:
            if self.failure is not None:
                self._discard_until_stopped()

    def _loop(self) -> None:
        now = time.monotonic()
        next_stats = now + min(STATS_INTERVAL_S, self.flush_interval_s)
        next_flush = now + self.flush_interval_s
        next_fsync = now + self.fsync_interval_s
        closing = False
        while True:
            opened = self.file
            assert opened is not None
            closing = closing or self._stop_event.is_set()
            # Once close() was called, everything queued before it is written (rotating as usual).
            wait_s = None if closing else max(0.0, min(next_stats, next_flush) - time.monotonic())
            handled = self._take_batch(opened, wait_s)
            if closing and handled == 0:
                break
            now = time.monotonic()
            if self._rotation_due(opened, now):
                self._rotate(opened)
                now = time.monotonic()
                next_stats = now + min(STATS_INTERVAL_S, self.flush_interval_s)
                next_flush = now + self.flush_interval_s
                next_fsync = now + self.fsync_interval_s
                continue
            if now >= next_stats:
                self._write_stats(opened)
                opened.add_map_transform()
                next_stats = now + min(STATS_INTERVAL_S, self.flush_interval_s)
            if now >= next_flush:
                self._flush(opened)
                next_flush = now + self.flush_interval_s
            if now >= next_fsync:
                os.fsync(opened.stream.fileno())
                next_fsync = now + self.fsync_interval_s
        opened = self.file
        assert opened is not None
        self._finish_file(opened)
        fsync_directory(self.files.directory)
        logger.info("recording finished: %s (%d messages, %d dropped)", opened.path, self.written, self.dropped)

    def _take_batch(self, opened: OpenFile, wait_s: float | None) -> int:
        """Handle up to ``BATCH`` queued items; when there are none, first sleep up to ``wait_s``
        (at most ``WRITER_INTERVAL_S``; None: not at all, and stop() cuts it short). Returns how
        many were handled (the stop sentinel is not counted)."""
        items = self.queue
        if not items and wait_s is not None:
            self._stop_event.wait(min(wait_s, WRITER_INTERVAL_S))
        handled = encoded = 0
        raw: dict[str, list[Item]] = {}
        while items and handled < BATCH:
            item = items.popleft()
            if item is STOP:
                continue
            handled += 1
            if item[0] == KIND_MESSAGE and item[1] in channels.RAW_TOPICS:
                raw.setdefault(item[1], []).append(item)  # written below, one message per topic
                continue
            self._handle(opened, item)
            encoded += 1
            if encoded % ITEMS_PER_GIL_YIELD == 0:
                time.sleep(0)  # releases the GIL: a waiting event loop runs now, not in 5 ms
        for topic, batch in raw.items():
            self._handle_raw(opened, topic, batch)
            time.sleep(0)
        return handled

    def _handle(self, opened: OpenFile, item: Item) -> None:
        kind, topic, payload, log_time_ns, count = item
        try:
            if not _is_log_time_ns(log_time_ns):
                raise ValueError(f"log_time_ns={log_time_ns!r} is not an unsigned 64-bit nanosecond time")
            if kind == KIND_STEP:
                encoded = channels.encoded_step_messages(payload, log_time_ns)
            elif topic in channels.RAW_TOPICS:
                encoded = [(topic, channels.encode(channels.raw_batch_message([payload])))]
            else:
                if topic not in channels.CHANNELS:
                    raise ValueError(f"unknown topic {topic!r} (not in service.recording.channels.CHANNELS)")
                encoded = [(topic, channels.encode(payload))]
        except (TypeError, ValueError, AttributeError, KeyError) as exc:
            self._reject(topic, count, exc)
            return
        for t, data in encoded:
            opened.add(t, data, log_time_ns)

    def _handle_raw(self, opened: OpenFile, topic: str, batch: list[Item]) -> None:
        """Raw traffic of one topic taken in one look: one message (:data:`channels.RAW_TRAFFIC_BATCH_SCHEMA`)
        at the first record's log time. A record that cannot be written (a bad log time, not JSON) is
        refused and counted alone; the others are written."""
        good: list[Item] = []
        for item in batch:
            if _is_log_time_ns(item[3]):
                good.append(item)
            else:
                self._handle(opened, item)  # refused and counted there, with the reason
        if not good:
            return
        try:
            data = channels.encode(channels.raw_batch_message([item[2] for item in good]))
        except (TypeError, ValueError, AttributeError, KeyError):
            if len(good) == 1:
                self._handle(opened, good[0])  # refused and counted there, with the reason
                return
            for item in good:  # find the bad record(s); the others still go in, one batch each
                self._handle_raw(opened, topic, [item])
            return
        opened.add(topic, data, good[0][3])

    def _reject(self, topic: str, count: int, exc: Exception) -> None:
        with self._lock:
            self.rejected += count
        if topic not in self._rejected_topics:
            self._rejected_topics.add(topic)
            logger.warning("recorder refused a message on %s: %s (further ones on this topic are "
                           "counted in %s, not logged)", topic, exc, channels.TOPIC_RECORDER_STATS)

    def _rotation_due(self, opened: OpenFile, now: float) -> bool:
        if self.rotate_max_bytes is not None and opened.size_bytes() >= self.rotate_max_bytes:
            return True
        return (self.rotate_max_duration_s is not None
                and now - opened.opened_monotonic_s >= self.rotate_max_duration_s)

    def _rotate(self, opened: OpenFile) -> None:
        self._finish_file(opened)
        self.file = self.files.open(self.file_index + 1)
        self.file_index += 1
        fsync_directory(self.files.directory)
        logger.info("recording continues in %s", self.file.path)

    def _finish_file(self, opened: OpenFile) -> None:
        self.files.active_path = opened.path
        self._write_stats(opened)
        flushed, size = opened.finish()
        self.written += flushed
        self._bytes_closed_files += size
        self.bytes = self._bytes_closed_files

    def _flush(self, opened: OpenFile) -> None:
        self.written += opened.flush()
        self.bytes = self._bytes_closed_files + opened.size_bytes()

    def _write_stats(self, opened: OpenFile) -> None:
        queue_depth = len(self.queue)
        message = {
            "t_monotonic_s": time.monotonic(),
            "run_id": self.files.run_id,
            "file_index": self.file_index,
            "messages_written": self.written + opened.unflushed_messages + 1,
            "messages_dropped": self.dropped,
            "messages_rejected": self.rejected,
            "bytes_written": self._bytes_closed_files + opened.size_bytes(),
            "queue_depth": queue_depth,
        }
        if self._overflow_warned and queue_depth < self.queue_max // 2:
            self._overflow_warned = False  # the next overflow is a new episode, worth a warning
        opened.add(channels.TOPIC_RECORDER_STATS, channels.encode(message), time.time_ns())

    def _fail(self, exc: BaseException) -> None:
        path = self.files.active_path
        self.accepting = False
        code = exc.errno if isinstance(exc, OSError) else None
        detail = errno_text(exc) if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
        lost = 0
        if self.file is not None:
            lost = self.file.unflushed_messages
            self.file.unflushed_messages = 0
            self.file.close_quietly()
        with self._lock:
            self.dropped += lost
        self.failure = RecorderFailure(path=path, errno=code,
                                       message=f"recording stopped: cannot write {path}: {detail}")
        logger.error("%s; the run goes on unrecorded (%d unflushed messages lost; the file is recovered on "
                     "the next start)", self.failure.message, lost)

    def _discard_until_stopped(self) -> None:
        """After a failure: keep the queue empty (counting drops) until stop()."""
        while True:
            stopped = self._stop_event.wait(0.5)
            while self.queue:
                item = self.queue.popleft()
                if item is STOP:
                    return
                self.count_dropped(item[4])
            if stopped:
                return
