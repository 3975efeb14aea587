"""The simulated vehicle's options, its faults and missions, and ArduPilot's flat-earth offsets."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from drivers.mavlink.endpoints import parse_vehicle_endpoint
from service.tracking.types import Pose2D
from sim.plant import PlantParams

MODE_MANUAL = 0
MODE_HOLD = 4
MODE_AUTO = 10
MODE_GUIDED = 15
MODE_NAMES = {0: "MANUAL", 4: "HOLD", 10: "AUTO", 15: "GUIDED"}
MODES_NEEDING_POSITION = {MODE_AUTO, MODE_GUIDED}

#: ArduPilot's flat-earth scaling (Location::offset): metres per 1e-7 degree of latitude.
_LOCATION_SCALING_FACTOR_M = 0.011131884502145034


def offset_location_e7(lat_e7: int, lon_e7: int, north_m: float, east_m: float) -> tuple[int, int]:
    """The point ``north_m``/``east_m`` from ``lat_e7``/``lon_e7`` (ArduPilot's Location::offset)."""
    dlat_e7 = north_m / _LOCATION_SCALING_FACTOR_M
    mid_lat_rad = math.radians((lat_e7 + 0.5 * dlat_e7) * 1e-7)
    dlon_e7 = east_m / _LOCATION_SCALING_FACTOR_M / max(math.cos(mid_lat_rad), 0.01)
    return round(lat_e7 + dlat_e7), round(lon_e7 + dlon_e7)


def ne_between_e7(from_lat_e7: int, from_lon_e7: int, to_lat_e7: int, to_lon_e7: int) -> tuple[float, float]:
    north_m = (to_lat_e7 - from_lat_e7) * _LOCATION_SCALING_FACTOR_M
    mid_lat_rad = math.radians(0.5 * (to_lat_e7 + from_lat_e7) * 1e-7)
    east_m = (to_lon_e7 - from_lon_e7) * _LOCATION_SCALING_FACTOR_M * max(math.cos(mid_lat_rad), 0.01)
    return north_m, east_m


# --- Options -------------------------------------------------------------------------------

FAULT_KINDS = ("hold", "manual", "disarm", "linkloss", "reboot", "posestop")


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """A fault at ``at_s`` seconds after the simulator starts; ``duration_s`` for the
    ones that end (link loss, pose streams stopped), None for "until the end"."""

    kind: str
    at_s: float
    duration_s: float | None = None

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """``KIND@SECONDS[:DURATION]``, e.g. ``hold@12``, ``linkloss@10:5``."""
        match = re.fullmatch(r"(?P<kind>[a-z]+)@(?P<at>[0-9.]+)(?::(?P<dur>[0-9.]+))?", text.strip())
        if match is None or match["kind"] not in FAULT_KINDS:
            raise ValueError(f"fault {text!r}: expected KIND@SECONDS[:DURATION] with KIND one of "
                             f"{', '.join(FAULT_KINDS)}")
        try:
            at_s = float(match["at"])
            duration_s = float(match["dur"]) if match["dur"] else None
        except ValueError:
            raise ValueError(f"fault {text!r}: times must be numbers of seconds") from None
        return cls(match["kind"], at_s, duration_s)


@dataclass(frozen=True, slots=True)
class MissionWaypoint:
    lat_e7: int
    lon_e7: int
    alt_m: float = 0.0


@dataclass(frozen=True, slots=True)
class VehicleSimOptions:
    endpoint: str = "tcpin:127.0.0.1:5760"
    system_id: int = 1
    component_id: int = 1
    #: Seconds from boot until the EKF has a position and pre-arm checks pass.
    startup_delay_s: float = 5.0
    #: WP_SPEED: the guided speed cap.
    wp_speed_mps: float = 2.0
    #: Turn rate cap, like ATC_STR_RAT_MAX (120 deg/s).
    max_turn_rate_radps: float = math.radians(120.0)
    #: SCHED_LOOP_RATE: the main loop rate; streams are capped at 0.8 x this.
    sched_loop_rate_hz: float = 50.0
    #: GUID_TIMEOUT: stop when no target came for this long.
    guided_timeout_s: float = 3.0
    #: A rate above 0.8 x SCHED_LOOP_RATE: False refuses it (MAV_RESULT_DENIED and a STATUSTEXT);
    #: True acks it and streams at the cap, as the ArduPilot Rover 4.6 SITL binary was measured to do.
    accept_capped_rates: bool = False
    #: Rate of every stream until SET_MESSAGE_INTERVAL changes it (ArduPilot: 1 Hz).
    default_stream_rate_hz: float = 1.0
    plant: PlantParams = field(default_factory=PlantParams)
    #: The rover's start in local NED about the origin.
    initial_pose: Pose2D = field(default_factory=lambda: Pose2D(0.0, 0.0, 0.0))
    #: The EKF origin at first boot (ArduPilot SITL's default location).
    origin_lat_deg: float = -35.363261
    origin_lon_deg: float = 149.165230
    origin_alt_m: float = 584.0
    #: The mission it boots with (item 0, home, is added).
    mission: tuple[MissionWaypoint, ...] = ()
    faults: tuple[FaultSpec, ...] = ()
    initial_mode: int = MODE_MANUAL
    #: A 32-byte MAVLink 2 signing key, as if stored by SETUP_SIGNING: then every frame it sends is
    #: signed (link id ``signing_link_id``) and unsigned, wrongly signed or replayed frames are dropped
    #: without an answer and counted in ``SimulatedRover.refused``, as ArduPilot does on serial1 and up.
    signing_key: bytes | None = field(default=None, repr=False)
    signing_link_id: int = 1

    def __post_init__(self) -> None:
        checks = (("startup_delay_s", self.startup_delay_s >= 0.0),
                  ("wp_speed_mps", self.wp_speed_mps > 0.0),
                  ("max_turn_rate_radps", self.max_turn_rate_radps > 0.0),
                  ("sched_loop_rate_hz", self.sched_loop_rate_hz > 0.0),
                  ("guided_timeout_s", self.guided_timeout_s > 0.0),
                  ("default_stream_rate_hz", self.default_stream_rate_hz > 0.0),
                  ("system_id", 1 <= self.system_id <= 255),
                  ("component_id", 1 <= self.component_id <= 255),
                  ("initial_mode", self.initial_mode in MODE_NAMES))
        for name, ok in checks:
            if not ok:
                raise ValueError(f"VehicleSimOptions: {name}={getattr(self, name)!r} is out of range")
        parse_vehicle_endpoint(self.endpoint)

    @property
    def origin_e7(self) -> tuple[int, int]:
        return round(self.origin_lat_deg * 1e7), round(self.origin_lon_deg * 1e7)


def load_mission_file(path: Path, origin_lat_deg: float, origin_lon_deg: float) -> tuple[MissionWaypoint, ...]:
    """Read a YAML mission: a list (or ``{waypoints: [...]}``) whose entries are either
    ``{lat_deg, lon_deg[, alt_m]}`` or ``{x_m, y_m[, alt_m]}`` (north/east metres about the origin)."""
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"mission file {path}: {exc}") from exc
    entries = document.get("waypoints") if isinstance(document, dict) else document
    if not isinstance(entries, list):
        raise ValueError(f"mission file {path}: expected a list of waypoints (or a 'waypoints' list)")
    origin_lat_e7, origin_lon_e7 = round(origin_lat_deg * 1e7), round(origin_lon_deg * 1e7)
    waypoints: list[MissionWaypoint] = []
    for index, entry in enumerate(entries):
        where = f"mission file {path}: waypoint {index}"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected a mapping, got {entry!r}")
        try:
            alt_m = float(entry.get("alt_m", 0.0))
            if "lat_deg" in entry or "lon_deg" in entry:
                lat_e7, lon_e7 = round(float(entry["lat_deg"]) * 1e7), round(float(entry["lon_deg"]) * 1e7)
            elif "x_m" in entry or "y_m" in entry:
                lat_e7, lon_e7 = offset_location_e7(origin_lat_e7, origin_lon_e7,
                                                    float(entry["x_m"]), float(entry["y_m"]))
            else:
                raise ValueError("needs lat_deg/lon_deg or x_m/y_m")
        except KeyError as exc:
            raise ValueError(f"{where}: missing {exc.args[0]}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None
        if not (-900_000_000 <= lat_e7 <= 900_000_000 and -1_800_000_000 <= lon_e7 <= 1_800_000_000):
            raise ValueError(f"{where}: latitude/longitude out of range")
        waypoints.append(MissionWaypoint(lat_e7, lon_e7, alt_m))
    return tuple(waypoints)

