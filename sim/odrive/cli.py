"""``neurotrack sim``: the simulated ODrive rover as its own process.

Run it as ``neurotrack sim --can-interface socketcan --can-channel vcan0
--fault silent-left@5``. The node ids, direction signs and gear ratio must
match the daemon's configuration.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from service.tracking.types import Pose2D
from sim.odrive.faults import parse_fault
from sim.odrive.rover import OdriveSimOptions, SimulatedOdriveRover
from sim.plant import PlantParams


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the simulator's options to ``parser`` (the ``neurotrack sim`` verb uses this)."""
    d = OdriveSimOptions()
    p = d.plant
    bus = parser.add_argument_group("CAN bus")
    bus.add_argument("--can-interface", default=d.can_interface,
                     help="python-can interface: socketcan, virtual, ... (default %(default)s)")
    bus.add_argument("--can-channel", default=d.can_channel, help="e.g. vcan0 or can0 (default %(default)s)")
    bus.add_argument("--can-bitrate", type=int, default=None, help="bit rate where the interface sets it")
    bus.add_argument("--dbc", type=Path, default=d.dbc_path, help="CANSimple DBC file (default %(default)s)")
    axes = parser.add_argument_group("ODrive axes (must match the daemon's config)")
    axes.add_argument("--left-node-id", type=int, default=d.left_node_id)
    axes.add_argument("--right-node-id", type=int, default=d.right_node_id)
    axes.add_argument("--left-direction", type=int, choices=(1, -1), default=d.left_direction,
                      help="sign making positive motor turns/s drive forward (default %(default)s)")
    axes.add_argument("--right-direction", type=int, choices=(1, -1), default=d.right_direction)
    axes.add_argument("--gear-ratio", type=float, default=d.gear_ratio, help="motor turns per wheel turn")
    axes.add_argument("--heartbeat-rate-hz", type=float, default=d.heartbeat_rate_hz)
    axes.add_argument("--encoder-rate-hz", type=float, default=d.encoder_rate_hz)
    axes.add_argument("--watchdog-timeout-s", type=float, default=d.watchdog_timeout_s,
                      help="axis.config.watchdog_timeout; 0 disables (default %(default)s)")
    plant = parser.add_argument_group("plant")
    plant.add_argument("--plant-rate-hz", type=float, default=d.plant_rate_hz)
    plant.add_argument("--wheel-radius-m", type=float, default=p.wheel_radius_m)
    plant.add_argument("--track-width-m", type=float, default=p.track_width_m)
    plant.add_argument("--motor-time-constant-s", type=float, default=p.motor_time_constant_s)
    plant.add_argument("--max-wheel-speed-radps", type=float, default=p.max_wheel_speed_radps)
    plant.add_argument("--max-wheel-accel-radps2", type=float, default=p.max_wheel_accel_radps2)
    plant.add_argument("--slip-fraction", type=float, default=p.slip_fraction)
    plant.add_argument("--slip-std", type=float, default=p.slip_std)
    plant.add_argument("--encoder-counts-per-rev", type=int, default=p.encoder_counts_per_rev)
    plant.add_argument("--encoder-noise-rad", type=float, default=p.encoder_noise_rad)
    plant.add_argument("--seed", type=int, default=p.seed)
    plant.add_argument("--initial-x-m", type=float, default=0.0)
    plant.add_argument("--initial-y-m", type=float, default=0.0)
    plant.add_argument("--initial-theta-rad", type=float, default=0.0)
    run = parser.add_argument_group("faults and status")
    run.add_argument("--fault", action="append", default=[], metavar="KIND-SIDE@SECONDS",
                     help="inject a fault after a delay: axis-left@5, stall-right@2, silent-left@4, idle-right@3, "
                          "reboot-left@6, "
                          "bad-frames[:COUNT]@1 (repeatable)")
    run.add_argument("--status-interval-s", type=float, default=0.0, help="log the true pose this often")


def options_from_args(args: argparse.Namespace) -> OdriveSimOptions:
    """Build the options from parsed arguments; raise ValueError naming a bad value."""
    plant = PlantParams(
        wheel_radius_m=args.wheel_radius_m,
        track_width_m=args.track_width_m,
        motor_time_constant_s=args.motor_time_constant_s,
        max_wheel_speed_radps=args.max_wheel_speed_radps,
        max_wheel_accel_radps2=args.max_wheel_accel_radps2,
        slip_fraction=args.slip_fraction,
        slip_std=args.slip_std,
        encoder_counts_per_rev=args.encoder_counts_per_rev,
        encoder_noise_rad=args.encoder_noise_rad,
        seed=args.seed,
    )
    return OdriveSimOptions(
        can_interface=args.can_interface,
        can_channel=args.can_channel,
        can_bitrate=args.can_bitrate,
        dbc_path=args.dbc,
        left_node_id=args.left_node_id,
        right_node_id=args.right_node_id,
        left_direction=args.left_direction,
        right_direction=args.right_direction,
        gear_ratio=args.gear_ratio,
        heartbeat_rate_hz=args.heartbeat_rate_hz,
        encoder_rate_hz=args.encoder_rate_hz,
        plant_rate_hz=args.plant_rate_hz,
        watchdog_timeout_s=args.watchdog_timeout_s,
        plant=plant,
        initial_pose=Pose2D(args.initial_x_m, args.initial_y_m, args.initial_theta_rad),
        faults=tuple(parse_fault(text) for text in args.fault),
        status_interval_s=args.status_interval_s,
    )


async def serve(options: OdriveSimOptions) -> None:
    """Run the simulated ODrive rover until cancelled (the ``neurotrack sim`` verb calls this)."""
    async with SimulatedOdriveRover(options) as rover:
        await rover.run()
