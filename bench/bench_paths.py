"""Start-up cost of a waypoint path: building it is linear, loading its file is bounded.

Prints the time per point of WaypointPath construction at 1,000,000 points as a ratio against
10,000 points in the same process (1.0 is linear; the former arc-length sums made it grow with
the count), and the YAML load rate of a waypoint file at the size limit.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from service.config import WAYPOINT_FILE_MAX_BYTES, load_waypoints
from service.tracking.paths import WaypointPath


def build_s(count: int) -> float:
    points = [(i * 0.01, math.sin(i * 1e-3)) for i in range(count)]
    best = math.inf
    for _ in range(3):
        started = time.perf_counter()
        WaypointPath(points, 1.0, 0.5, 0.5)
        best = min(best, time.perf_counter() - started)
    return best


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


if __name__ == "__main__":
    main()
