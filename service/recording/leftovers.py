"""Recovery, at start, of the files an earlier run left incomplete (a crash, a power cut).

Each such file is recovered (:mod:`service.recording.mcap_recovery`) into
``<name>.recovered.mcap`` and, once that file is complete and fsync'd, the
original is deleted. A file that cannot be recovered (not MCAP, no header) is
renamed ``<name>.unrecoverable`` and kept. A file another process holds locked
(it is still being written) is left alone. Runs on its own thread; close()
lets a recovery in progress finish for a while, then interrupts it (the
original stays in place and is tried again on the next start).
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Final

from service.recording.mcap_recovery import RecoveryError, is_complete, recover, recovered_path
from service.recording.run_files import errno_text

logger = logging.getLogger("service.recording.recorder")

#: How long close() waits for a recovery of an old file to finish before interrupting it.
RECOVERY_CLOSE_WAIT_S: Final = 10.0


class LeftoverRecovery:
    """Recovers the incomplete ``<run_prefix>-*.mcap`` files of ``directory`` on a thread,
    skipping the files ``own_files()`` names (the run being written)."""

    def __init__(self, directory: Path, run_prefix: str, own_files: Callable[[], list[Path]]) -> None:
        self.directory = directory
        self.run_prefix = run_prefix
        self._own_files = own_files
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: The files recovered so far (``*.recovered.mcap``).
        self.recovered: list[Path] = []

    def start(self) -> None:
        self._thread = threading.Thread(target=self._main, name="mcap-recovery", daemon=True)
        self._thread.start()

    def close(self, wait_s: float = RECOVERY_CLOSE_WAIT_S) -> None:
        if self._thread is None:
            return
        self._thread.join(wait_s)
        self._stop.set()
        self._thread.join()

    def _main(self) -> None:
        for stale in sorted(self.directory.glob(f"{self.run_prefix}-*.recovered.mcap.tmp")):
            with contextlib.suppress(OSError):
                stale.unlink()
        own = set(self._own_files())
        for path in sorted(self.directory.glob(f"{self.run_prefix}-*.mcap")):
            if self._stop.is_set():
                return
            if path in own or path.name.endswith(".recovered.mcap") or path in set(self._own_files()):
                continue
            try:
                self._recover_one(path)
            except Exception:
                logger.exception("recovery of %s failed", path)

    def _recover_one(self, path: Path) -> None:
        if is_complete(path):
            return
        try:
            probe = path.open("rb")
        except OSError:
            return
        with probe:
            try:
                fcntl.flock(probe.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                logger.debug("%s is being written by another process; not recovering it", path)
                return
            out = recovered_path(path)
            try:
                report = recover(path, out, stop=self._stop)
            except RecoveryError as exc:
                if self._stop.is_set():
                    return
                kept = path.with_name(path.name + ".unrecoverable")
                with contextlib.suppress(OSError):
                    path.rename(kept)
                logger.warning("cannot recover %s: %s; kept as %s", path, exc, kept.name)
                return
            except OSError as exc:
                logger.warning("cannot recover %s into %s: %s", path, out, errno_text(exc))
                return
            if not is_complete(out):
                logger.warning("recovered file %s does not read back complete; keeping %s", out, path)
                return
            path.unlink()
        self.recovered.append(out)
        logger.warning("recovered %s: %d messages on %d channels into %s (%d bytes cut: %s)", path.name,
                       report.messages, report.channels, out.name, report.truncated_bytes,
                       report.damage or "none")
