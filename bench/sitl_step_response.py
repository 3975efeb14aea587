"""How fast ArduPilot Rover follows a guided target: the figure behind ``rover.actuator_lag_s``.

Starts the ArduPilot Rover SITL binary (``NEUROTRACK_SITL`` or ``../shared/peers/ardupilot-rover-sitl``,
as tests/sitl does), arms it in GUIDED, and sends the targets the daemon sends: a forward-speed step
(0 to 1 m/s), then at 1 m/s a yaw-rate step (0 to 0.5 rad/s). Prints when each response reaches 10, 50,
63 and 90 % of the step (from the first target sent, as its pose arrives here), and for the yaw rate
a dead time plus first-order fit through the 10 and 90 % times, whose mean delay (dead time + time
constant) is the lag a first-order model should be given. Times are as received here: run it on an
idle machine.

Run: python bench/sitl_step_response.py [--model rover-skid|rover]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pymavlink import mavutil

from drivers.ardupilot.rover import MODE_GUIDED, TYPE_MASK_SPEED_AND_YAW_RATE
from tests.sitl.conftest import start_sitl

FRACTIONS = (0.1, 0.5, 0.632, 0.9)


def command(link: Any, cmd: int, *params: float) -> None:
    padded = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    for _ in range(10):
        link.mav.command_long_send(1, 1, cmd, 0, *padded)
        ack = link.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        if ack is not None and ack.command == cmd and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED:
            return
    raise SystemExit(f"the autopilot did not accept command {cmd}")


def hold(link: Any, v_mps: float, w_radps: float, duration_s: float) -> list[tuple[float, float, float]]:
    """Stream the target at 20 Hz for ``duration_s``; (t, speed, yaw rate) as they arrive."""
    started = last_sent = time.monotonic()
    samples: list[tuple[float, float, float]] = []
    speed = yaw_rate = 0.0
    link.mav.set_position_target_local_ned_send(0, 1, 1, mavutil.mavlink.MAV_FRAME_BODY_NED,
                                                TYPE_MASK_SPEED_AND_YAW_RATE, 0, 0, 0, v_mps, 0, 0, 0, 0, 0, 0,
                                                w_radps)
    while (now := time.monotonic()) - started < duration_s:
        if now - last_sent >= 0.05:
            last_sent = now
            link.mav.set_position_target_local_ned_send(0, 1, 1, mavutil.mavlink.MAV_FRAME_BODY_NED,
                                                        TYPE_MASK_SPEED_AND_YAW_RATE, 0, 0, 0, v_mps, 0, 0, 0, 0,
                                                        0, 0, w_radps)
        msg = link.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE"], blocking=True, timeout=0.05)
        if msg is None:
            continue
        if msg.get_type() == "LOCAL_POSITION_NED":
            speed = math.hypot(msg.vx, msg.vy)
        else:
            yaw_rate = msg.yawspeed
        samples.append((time.monotonic() - started, speed, yaw_rate))
    return samples


def crossings(samples: list[tuple[float, float, float]], column: int, step: float) -> dict[float, float | None]:
    return {f: next((s[0] for s in samples if s[column] >= f * step), None) for f in FRACTIONS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="rover-skid")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        sitl = start_sitl(Path(folder), args.model)
        try:
            link = sitl.observer()
            for msg_id in (mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavutil.mavlink.MAVLINK_MSG_ID_ATTITUDE):
                link.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 25_000,
                                           0, 0, 0, 0, 0)
            command(link, mavutil.mavlink.MAV_CMD_DO_SET_MODE, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    MODE_GUIDED)
            command(link, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            hold(link, 0.0, 0.0, 1.0)
            speed = crossings(hold(link, 1.0, 0.0, 4.0), 1, 1.0)
            yaw = crossings(hold(link, 1.0, 0.5, 4.0), 2, 0.5)
            hold(link, 0.0, 0.0, 2.0)
        finally:
            sitl.stop()

    def row(name: str, times: dict[float, float | None]) -> str:
        return f"{name:<28}" + "".join(f"{f:>5.0%} {t:5.2f} s" if t is not None else f"{f:>5.0%}    - " for f, t in
                                       times.items())

    print(f"ArduPilot Rover SITL ({args.model}), GUIDED, a target every 50 ms:")
    print(row("speed 0 -> 1 m/s", speed))
    print(row("yaw rate 0 -> 0.5 rad/s", yaw))
    t10, t90 = yaw[0.1], yaw[0.9]
    if t10 is not None and t90 is not None:
        tau_s = (t90 - t10) / (math.log(10.0) - math.log(10.0 / 9.0))
        dead_s = t10 - tau_s * math.log(10.0 / 9.0)
        print(f"yaw rate as a dead time {dead_s:.3f} s + first-order {tau_s:.3f} s: mean delay {dead_s + tau_s:.3f} s "
              "(the lag for rover.actuator_lag_s)")


if __name__ == "__main__":
    main()
