"""MAVLink 2 message signing, as the MAVLink signing spec says and ArduPilot does it.

A signed frame ends with a 13-byte block: ``link_id`` (1 byte), a 48-bit ``timestamp`` in
units of 10 µs since 2015-01-01 00:00 UTC, and the first 6 bytes of
``SHA-256(secret_key + header + payload + CRC + link_id + timestamp)``.

Sending: pymavlink signs what the link's encoder packs (``MAVLink.signing``); before each frame
the timestamp is moved up to the wall clock when the clock is ahead, so it rises with time and
never goes back (pymavlink alone adds one per frame from its start value).

Receiving is checked here, not by pymavlink's ``check_signature``, because that one stores a
stream's timestamp *before* it compares the signature: one badly signed frame with a timestamp far
in the future would make every good frame after it look like a replay. Here a frame is accepted
only when its signature is right and then, per stream ``(link_id, system, component)``:

- a known stream's timestamp must be greater than the last accepted one (else: a replay);
- a new stream's timestamp must not be more than one minute behind our own timestamp.

Only after that does the stream's timestamp move, and ours with it (to the highest seen), so that
our frames are never older than the vehicle's clock: ArduPilot refuses a new stream more than a
minute behind its own timestamp, which starts a minute ahead of the stored one at each boot.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from drivers.interfaces import DriverInitError

#: 2015-01-01 00:00:00 UTC, the signing epoch, in Unix seconds.
SIGNING_EPOCH_UNIX_S = 1_420_070_400
#: Timestamp units per second (10 µs each).
TIMESTAMP_UNITS_PER_S = 100_000
#: A new stream may start at most this far behind our timestamp (one minute).
NEW_STREAM_WINDOW = 60 * TIMESTAMP_UNITS_PER_S
SIGNATURE_BLOCK_LEN = 13
_MARKER_V2 = 0xFD
_IFLAG_SIGNED = 0x01

Rejection = Literal["unsigned", "bad_signature", "replayed", "stale_new_stream"]


class SigningKeyError(DriverInitError):
    """The signing key file cannot be used: missing, unreadable, readable by others, or not a key."""


@dataclass(frozen=True, slots=True)
class SigningKey:
    """A 32-byte secret. Its ``repr`` and ``str`` never show it; ``fingerprint`` is safe to log."""

    secret: bytes = field(repr=False)

    def __post_init__(self) -> None:
        if len(self.secret) != 32:
            raise ValueError(f"a MAVLink signing key is 32 bytes, got {len(self.secret)}")

    @property
    def fingerprint(self) -> str:
        """8 hex digits of SHA-256 of SHA-256 of the key: names a key without revealing it."""
        return hashlib.sha256(hashlib.sha256(self.secret).digest()).hexdigest()[:8]

    def __str__(self) -> str:
        return f"signing key {self.fingerprint}"


def load_key(path: Path) -> SigningKey:
    """Read a key file: 64 hex digits (whitespace around them ignored) or exactly 32 raw bytes.

    The file must be a regular file owned by us and readable by nobody else (mode 0600 or 0400),
    as ssh demands of a private key; an all-zero key is refused (it turns signing off on the
    autopilot). Errors name the file and what is wrong, never the key.
    """
    try:
        info = path.stat()
    except OSError as exc:
        raise SigningKeyError(f"signing key {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(info.st_mode):
        raise SigningKeyError(f"signing key {path}: not a regular file")
    if info.st_mode & 0o077:
        raise SigningKeyError(f"signing key {path}: mode {stat.S_IMODE(info.st_mode):04o} lets other users read "
                              f"or write it; run: chmod 600 {path}")
    if info.st_uid != os.geteuid():
        raise SigningKeyError(f"signing key {path}: owned by uid {info.st_uid}, not by us (uid {os.geteuid()})")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key {path}: {exc.strerror or exc}") from None
    secret: bytes | None = None
    if len(data) == 32:
        secret = data
    else:
        text = data.strip()
        if len(text) == 64:
            try:
                secret = bytes.fromhex(text.decode("ascii"))
            except (UnicodeDecodeError, ValueError):
                secret = None
    if secret is None:
        raise SigningKeyError(f"signing key {path}: expected 64 hex digits or 32 raw bytes ({len(data)} bytes "
                              "found); make one with: python3 -c 'import secrets; print(secrets.token_hex(32))'")
    if not any(secret):
        raise SigningKeyError(f"signing key {path}: an all-zero key turns signing off; use a random one")
    return SigningKey(secret)


def timestamp_now(unix_s: float | None = None) -> int:
    """The signing timestamp of the wall clock (10 µs units since 2015-01-01 UTC)."""
    now = time.time() if unix_s is None else unix_s
    return max(0, int((now - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S))


class Signer:
    """Signs what ``encoder`` packs and checks what comes in, for one link.

    ``encoder`` is the link's pymavlink ``MAVLink`` object (the one whose ``pack`` output is sent).
    The decoder must be another ``MAVLink`` object without a key: signatures are checked here.
    """

    def __init__(self, key: SigningKey, encoder: Any, link_id: int) -> None:
        if not 0 <= link_id <= 255:
            raise ValueError(f"signing link_id must be in 0..255, got {link_id!r}")
        self._key = key
        self._encoder = encoder
        self.link_id = link_id
        signing = encoder.signing
        signing.secret_key = key.secret
        signing.sign_outgoing = True
        signing.link_id = link_id
        signing.allow_unsigned_callback = None
        signing.timestamp = timestamp_now()
        self._streams: dict[tuple[int, int, int], int] = {}
        self.rejected: Counter[str] = Counter()
        self.accepted = 0

    @property
    def key(self) -> SigningKey:
        return self._key

    @property
    def timestamp(self) -> int:
        """Our timestamp: the next frame we send carries at least this."""
        return int(self._encoder.signing.timestamp)

    def before_send(self) -> None:
        """Move our timestamp up to the wall clock if the clock is ahead (it never goes back)."""
        signing = self._encoder.signing
        signing.timestamp = max(int(signing.timestamp), timestamp_now())

    def check(self, frame: bytes | bytearray) -> Rejection | None:
        """None if ``frame`` (a whole MAVLink frame, CRC already checked) is correctly signed and new;
        else why not (and it is counted in :attr:`rejected`)."""
        reason = self._check(frame)
        if reason is None:
            self.accepted += 1
        else:
            self.rejected[reason] += 1
        return reason

    def _check(self, frame: bytes | bytearray) -> Rejection | None:
        if len(frame) < 12 + SIGNATURE_BLOCK_LEN or frame[0] != _MARKER_V2 or not frame[2] & _IFLAG_SIGNED:
            return "unsigned"  # MAVLink 1 cannot be signed
        signed_part = bytes(frame[:-6])
        expected = hashlib.sha256(self._key.secret + signed_part).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return "bad_signature"
        link_id = frame[-SIGNATURE_BLOCK_LEN]
        low, high = struct.unpack("<IH", bytes(frame[-12:-6]))
        timestamp = low | (high << 32)
        stream = (link_id, frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None:
            if timestamp <= last:
                return "replayed"
        elif timestamp + NEW_STREAM_WINDOW < self.timestamp:
            return "stale_new_stream"
        self._streams[stream] = timestamp
        signing = self._encoder.signing
        signing.timestamp = max(int(signing.timestamp), timestamp)
        return None
