"""Geodetic points as the autopilot reports them, and ArduPilot's flat-earth conversion."""

from __future__ import annotations

import math
from dataclasses import dataclass

#: ArduPilot's flat-earth conversion (Location::get_distance_NE / offset): metres per 1e-7 degree.
LOCATION_SCALING_FACTOR_M = 0.011131884502145034


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """A geodetic point as the autopilot reports it (degE7, mm) and where it came from."""

    lat_e7: int
    lon_e7: int
    alt_mm: int
    source: str

    @property
    def lat_deg(self) -> float:
        return self.lat_e7 * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.lon_e7 * 1e-7


def global_to_local_ne(origin: GeoOrigin, lat_e7: int, lon_e7: int) -> tuple[float, float]:
    """North and east metres of a point about ``origin``, by ArduPilot's flat-earth formula
    (longitude scaled by the cosine of the mean latitude)."""
    north_m = (lat_e7 - origin.lat_e7) * LOCATION_SCALING_FACTOR_M
    dlon_e7 = lon_e7 - origin.lon_e7
    if dlon_e7 > 1_800_000_000:
        dlon_e7 -= 3_600_000_000
    elif dlon_e7 < -1_800_000_000:
        dlon_e7 += 3_600_000_000
    mean_lat_rad = math.radians(0.5 * (lat_e7 + origin.lat_e7) * 1e-7)
    east_m = dlon_e7 * LOCATION_SCALING_FACTOR_M * max(math.cos(mean_lat_rad), 0.01)
    return north_m, east_m

