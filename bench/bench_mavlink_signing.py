"""What MAVLink 2 signing costs per frame, against the same work unsigned, in one process.

    python bench/bench_mavlink_signing.py [--frames 20000]

Sending: a SET_POSITION_TARGET_LOCAL_NED packed by pymavlink (the daemon's guided target), unsigned
and then signed (``Signer.before_send`` + the SHA-256 pymavlink adds). Receiving: a LOCAL_POSITION_NED
decoded by pymavlink, then, signed, also checked by ``Signer.check``. Printed: µs per frame each way and
the signed/unsigned ratio, and the share of one 20 Hz control cycle a frame each way takes.

Prints figures, asserts nothing: the machine is shared, read the numbers with that in mind.
"""

from __future__ import annotations

import argparse
import secrets
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.mavlink.signing import Signer, SigningKey


def per_frame_us(work: Callable[[], object], frames: int) -> float:
    best = float("inf")
    for _ in range(3):  # the best of three: the least disturbed by other processes
        start = time.perf_counter()
        for _ in range(frames):
            work()
        best = min(best, (time.perf_counter() - start) / frames * 1e6)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000)
    frames = parser.parse_args().frames
    key = SigningKey(secrets.token_bytes(32))

    def target(mav: mavlink.MAVLink) -> bytes:
        data: bytes = mav.set_position_target_local_ned_encode(
            1000, 1, 1, mavlink.MAV_FRAME_BODY_NED, 0x5E7, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0.2).pack(mav)
        return data

    plain = mavlink.MAVLink(None, 1, 191)
    signed = mavlink.MAVLink(None, 1, 191)
    signer = Signer(key, signed, link_id=1)

    def send_signed() -> bytes:
        signer.before_send()
        return target(signed)

    send_plain_us = per_frame_us(lambda: target(plain), frames)
    send_signed_us = per_frame_us(send_signed, frames)

    vehicle_plain = mavlink.MAVLink(None, 1, 1)
    vehicle_signed = mavlink.MAVLink(None, 1, 1)
    Signer(key, vehicle_signed, link_id=0)
    frame_plain = bytearray(vehicle_plain.local_position_ned_encode(1, 1.0, 2.0, 0, 0.1, 0, 0).pack(vehicle_plain))
    signed_frames = [bytearray(vehicle_signed.local_position_ned_encode(1, 1.0, 2.0, 0, 0.1, 0, 0)
                               .pack(vehicle_signed)) for _ in range(3 * frames)]
    decoder = mavlink.MAVLink(None, 1, 191)
    receiver = Signer(key, mavlink.MAVLink(None, 1, 191), link_id=1)
    it = iter(signed_frames)

    def receive_signed() -> None:
        frame = next(it)  # each one new: a repeated frame would be refused as a replay
        decoder.decode(frame)
        if receiver.check(frame) is not None:
            raise AssertionError("a good frame was refused")

    receive_plain_us = per_frame_us(lambda: decoder.decode(bytearray(frame_plain)), frames)
    receive_signed_us = per_frame_us(receive_signed, frames)
    cycle_us = 1e6 / 20.0
    print(f"frames per run: {frames} (best of 3)")
    print(f"send    unsigned {send_plain_us:7.2f} us  signed {send_signed_us:7.2f} us  "
          f"ratio {send_signed_us / send_plain_us:5.2f}")
    print(f"receive unsigned {receive_plain_us:7.2f} us  signed {receive_signed_us:7.2f} us  "
          f"ratio {receive_signed_us / receive_plain_us:5.2f}")
    print(f"one signed frame each way is {100.0 * (send_signed_us + receive_signed_us) / cycle_us:.3f} % "
          "of a 20 Hz control cycle")


if __name__ == "__main__":
    main()
