"""Start-up cost of a waypoint path: building it is linear, loading its file is bounded.

Prints the time per point of WaypointPath construction at 1,000,000 points as a ratio against
10,000 points in the same process (1.0 is linear; the former arc-length sums made it grow with
the count), the YAML load rate of a waypoint file at the size limit, and the planned profile's
cost per corner (it fits a curve at each: what ``PLANNED_PROFILE_MAX_POINTS`` bounds) for a
skid-steer rover and for a car whose corners swing wide, on the same random path.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from service.config import PLANNED_PROFILE_MAX_POINTS, WAYPOINT_FILE_MAX_BYTES, load_waypoints
from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath, WaypointPath
from service.tracking.speed_profile import ProfileLimits


def build_s(count: int) -> float:
    points = [(i * 0.01, math.sin(i * 1e-3)) for i in range(count)]
    best = math.inf
    for _ in range(3):
        started = time.perf_counter()
        WaypointPath(points, 1.0, 0.5, 0.5)
        best = min(best, time.perf_counter() - started)
    return best


def random_corners(count: int, seed: int = 1) -> list[tuple[float, float]]:
    """A path of ``count`` corners of 20-120 degrees either way on 6-10 m legs (a car with a 0.9 m
    radius can make every one)."""
    rng = np.random.default_rng(seed)
    heading, x, y, points = 0.0, 0.0, 0.0, [(0.0, 0.0)]
    for _ in range(count + 1):
        leg = float(rng.uniform(6.0, 10.0))
        x, y = x + leg * math.cos(heading), y + leg * math.sin(heading)
        points.append((x, y))
        heading += math.radians(float(rng.uniform(20.0, 120.0))) * float(rng.choice([-1.0, 1.0]))
    return points


def plan_ms_per_corner(points: list[tuple[float, float]], min_turn_radius_m: float) -> float:
    rover = RoverLimits(max_speed_mps=1.5, max_turn_rate_radps=1.5, max_wheel_speed_radps=20.0, max_accel_mps2=1.0,
                        max_ang_accel_radps2=2.0, min_turn_radius_m=min_turn_radius_m)
    limits = ProfileLimits.from_rover(rover, 1.0, actuator_lag_s=0.23, corner_tolerance_m=0.1)
    best = math.inf
    for _ in range(3):
        started = time.process_time()
        PlannedWaypointPath(points, 1.0, 0.5, limits)
        best = min(best, time.process_time() - started)
    return best / (len(points) - 2) * 1e3


def main() -> None:
    small, large = 10_000, 1_000_000
    t_small, t_large = build_s(small), build_s(large)
    print(f"path build: {small} points {t_small * 1e3:.1f} ms, {large} points {t_large:.2f} s; "
          f"time per point at {large} / at {small}: {(t_large / large) / (t_small / small):.2f} (1.0 = linear)")
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "path.yaml"
        with path.open("w") as file:
            file.write("frame: local_ned\npoints:\n")
            index = 0
            while file.tell() < WAYPOINT_FILE_MAX_BYTES - 64:
                file.write(f"  - [{index * 0.01:.3f}, {math.sin(index * 1e-3):.4f}]\n")
                index += 1
        started = time.perf_counter()
        points = load_waypoints(path)
        load_s = time.perf_counter() - started
        started = time.perf_counter()
        WaypointPath(points, 1.0, 0.5, 0.5)
        path_s = time.perf_counter() - started
    print(f"waypoint file at the {WAYPOINT_FILE_MAX_BYTES / 1e6:.1f} MB limit: {len(points)} points loaded in "
          f"{load_s:.2f} s ({len(points) / load_s:,.0f} points/s), path built in {path_s:.2f} s "
          f"(load/build ratio {load_s / path_s:.1f})")
    corners = random_corners(100)
    skid_ms, car_ms = plan_ms_per_corner(corners, 0.0), plan_ms_per_corner(corners, 0.9)
    print(f"planned profile, {len(corners) - 2} random corners (CPU time, best of 3): skid-steer {skid_ms:.2f} ms a "
          f"corner, a car with a 0.9 m radius (its corners swing wide) {car_ms:.2f} ms, {car_ms / skid_ms:.2f}x; at "
          f"the {PLANNED_PROFILE_MAX_POINTS}-point limit a car's start-up plans for "
          f"{PLANNED_PROFILE_MAX_POINTS * car_ms / 1e3:.0f} s")


if __name__ == "__main__":
    main()
