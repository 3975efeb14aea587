"""The simulated vehicle on its own: ``neurotrack sim --mavlink ENDPOINT``."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from service.tracking.types import Pose2D, wrap_angle_rad
from sim.mavlink_vehicle.options import FAULT_KINDS, FaultSpec, MissionWaypoint, VehicleSimOptions, load_mission_file
from sim.mavlink_vehicle.vehicle import SimulatedRover
from sim.plant import PlantParams


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The simulated vehicle's options (``options_from_args`` turns them into VehicleSimOptions)."""
    d = VehicleSimOptions()
    p = PlantParams()
    group = parser.add_argument_group("simulated MAVLink vehicle")
    group.add_argument("--mavlink", "--endpoint", dest="endpoint", default=d.endpoint, metavar="ENDPOINT",
                       help="udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT (default %(default)s)")
    group.add_argument("--sysid", type=int, default=d.system_id, help="MAVLink system id (default %(default)s)")
    group.add_argument("--compid", type=int, default=d.component_id, help="component id (default %(default)s)")
    group.add_argument("--startup-delay", type=float, default=d.startup_delay_s, metavar="S",
                       help="seconds until the EKF is ready and arming is allowed (default %(default)s)")
    group.add_argument("--wp-speed", type=float, default=d.wp_speed_mps, metavar="MPS",
                       help="WP_SPEED, the guided speed cap (default %(default)s)")
    group.add_argument("--sched-loop-rate", type=float, default=d.sched_loop_rate_hz, metavar="HZ",
                       help="SCHED_LOOP_RATE; streams are capped at 0.8x (default %(default)s)")
    group.add_argument("--guided-timeout", type=float, default=d.guided_timeout_s, metavar="S",
                       help="GUID_TIMEOUT (default %(default)s)")
    group.add_argument("--wheel-radius", type=float, default=p.wheel_radius_m, metavar="M")
    group.add_argument("--track-width", type=float, default=p.track_width_m, metavar="M")
    group.add_argument("--motor-time-constant", type=float, default=p.motor_time_constant_s, metavar="S")
    group.add_argument("--max-wheel-speed", type=float, default=p.max_wheel_speed_radps, metavar="RADPS")
    group.add_argument("--max-wheel-accel", type=float, default=p.max_wheel_accel_radps2, metavar="RADPS2")
    group.add_argument("--slip", type=float, default=p.slip_fraction, help="mean slip fraction 0..1")
    group.add_argument("--seed", type=int, default=p.seed)
    group.add_argument("--x", type=float, default=0.0, metavar="M", help="initial north position")
    group.add_argument("--y", type=float, default=0.0, metavar="M", help="initial east position")
    group.add_argument("--yaw-deg", type=float, default=0.0, metavar="DEG", help="initial heading from north")
    group.add_argument("--origin-lat", type=float, default=d.origin_lat_deg, metavar="DEG")
    group.add_argument("--origin-lon", type=float, default=d.origin_lon_deg, metavar="DEG")
    group.add_argument("--origin-alt", type=float, default=d.origin_alt_m, metavar="M")
    group.add_argument("--mission", type=Path, default=None, metavar="FILE",
                       help="YAML list of waypoints {lat_deg, lon_deg} or {x_m, y_m} (north/east of the origin)")
    group.add_argument("--fault", action="append", default=[], metavar="KIND@S[:DUR]",
                       help=f"inject a fault ({', '.join(FAULT_KINDS)}), e.g. hold@12 or linkloss@10:5")


def options_from_args(args: argparse.Namespace) -> VehicleSimOptions:
    """VehicleSimOptions from parsed arguments; raises ValueError naming a bad one."""
    plant = PlantParams(wheel_radius_m=args.wheel_radius, track_width_m=args.track_width,
                        motor_time_constant_s=args.motor_time_constant,
                        max_wheel_speed_radps=args.max_wheel_speed, max_wheel_accel_radps2=args.max_wheel_accel,
                        slip_fraction=args.slip, seed=args.seed)
    mission: tuple[MissionWaypoint, ...] = ()
    if args.mission is not None:
        mission = load_mission_file(args.mission, args.origin_lat, args.origin_lon)
    return VehicleSimOptions(
        endpoint=args.endpoint, system_id=args.sysid, component_id=args.compid,
        startup_delay_s=args.startup_delay, wp_speed_mps=args.wp_speed, sched_loop_rate_hz=args.sched_loop_rate,
        guided_timeout_s=args.guided_timeout, plant=plant,
        initial_pose=Pose2D(args.x, args.y, wrap_angle_rad(math.radians(args.yaw_deg))),
        origin_lat_deg=args.origin_lat, origin_lon_deg=args.origin_lon, origin_alt_m=args.origin_alt,
        mission=mission, faults=tuple(FaultSpec.parse(text) for text in args.fault))


async def serve(options: VehicleSimOptions) -> None:
    """Run the simulated vehicle until cancelled."""
    await SimulatedRover(options).run()
