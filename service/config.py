"""The one typed configuration schema, with defaults and documentation per field.

YAML in, frozen pydantic models out. Every load error names the file and the
field (``config/rover.yaml: control.rate_hz: Input should be greater than 0``).
The same sub-models serve the lock-step scenarios and the daemon.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from service.tracking.baselines import RegulatedPurePursuit, RppParams, Stanley, StanleyParams
from service.tracking.control import (
    BacksteppingController,
    BacksteppingGains,
    Controller,
    DiscretePathController,
    NeurodynamicController,
    NeurodynamicGains,
    ShuntingParams,
)
from service.tracking.limits import RoverLimits
from service.tracking.paths import (
    Circle,
    Curve,
    Line,
    NumericCurve,
    PlannedWaypointPath,
    Reference,
    TimeWarp,
    Trajectory,
    WaypointPath,
    check_curve_finite,
    compile_expression,
    figure_eight,
)
from service.tracking.speed_profile import ProfileLimits
from service.tracking.types import Pose2D

#: The repository's config folder (scenarios, paths, the DBC, the systemd unit).
CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
#: A limit: a positive number, or ``.inf`` in YAML for none.
LimitFloat = Annotated[float, Field(gt=0.0)]


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the file and the field."""


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PoseConfig(Model):
    x_m: FiniteFloat = Field(0.0, description="North, metres, local NED.")
    y_m: FiniteFloat = Field(0.0, description="East, metres, local NED.")
    theta_rad: FiniteFloat = Field(0.0, description="Heading from north, clockwise positive, radians.")

    def to_pose(self) -> Pose2D:
        return Pose2D(self.x_m, self.y_m, self.theta_rad)


# --- controllers ---------------------------------------------------------------------


class ControllerConfig(Model):
    """Which tracking law, with the paper's gains; each law reads only its own gains."""

    kind: Literal["neurodynamic", "discrete", "backstepping", "pure_pursuit", "stanley"] = Field(
        "discrete",
        description="neurodynamic = (14)-(16) for smooth trajectories; discrete = (27)-(30) for waypoint "
        "polylines (a second neuron smooths heading jumps); backstepping = the baseline (12)-(13), "
        "whose commands jump: for comparison only; pure_pursuit = Nav2's Regulated Pure Pursuit, stanley = "
        "the Stanley controller (PythonRobotics): baselines that follow the path's geometry from the pose "
        "(service/tracking/baselines.py), with the same rover limits on their commands.")
    A: PositiveFloat = Field(10.0, description="Neuron passive decay rate A (1/s). Larger: v_s follows e_D "
                             "faster but with a smaller gain B/A near zero error.")
    B: PositiveFloat = Field(3.0, description="Neuron upper bound B (m/s for v_s, rad for beta).")
    D: PositiveFloat = Field(3.0, description="Neuron lower bound D; the stability proof needs B = D.")
    k2: PositiveFloat = Field(2.0, description="Lateral-error gain k2 of (15)/(28), rad/m^2; too large "
                              "oscillates at speed.")
    k3: PositiveFloat = Field(2.0, description="Heading-error gain k3 of (15)/(28).")
    c1: PositiveFloat = Field(10.0, description="Backstepping longitudinal gain c1 of (12).")
    c2: PositiveFloat = Field(2.0, description="Backstepping lateral gain c2 of (13).")
    c3: PositiveFloat = Field(2.0, description="Backstepping heading gain c3 of (13).")
    speed_mps: PositiveFloat | None = Field(None, description="Pure pursuit's desired_linear_vel, Stanley's "
                                            "target speed; None: the path's cruise speed v0.")
    lookahead_time_s: PositiveFloat = Field(1.5, description="Pure pursuit: lookahead = |v| lookahead_time ...")
    min_lookahead_m: PositiveFloat = Field(0.3, description="... clamped to at least this ...")
    max_lookahead_m: PositiveFloat = Field(0.9, description="... and at most this (Nav2's defaults).")
    regulated_min_radius_m: PositiveFloat = Field(0.9, description="Pure pursuit: slower below this path radius.")
    stanley_k: PositiveFloat = Field(0.5, description="Stanley's cross-track gain k.")
    stanley_wheelbase_m: PositiveFloat = Field(0.5, description="Stanley: the front point this far ahead, and "
                                               "the bicycle's wheelbase L of w = v tan(delta) / L.")
    stop_tolerance_m: PositiveFloat = Field(0.05, description="Baselines: stop commanding within this of the goal.")

    def build(self) -> Controller:
        neuro = NeurodynamicGains(k2=self.k2, k3=self.k3, neuron=ShuntingParams(A=self.A, B=self.B, D=self.D))
        if self.kind == "neurodynamic":
            return NeurodynamicController(neuro)
        if self.kind == "discrete":
            return DiscretePathController(neuro)
        if self.kind == "pure_pursuit":
            return RegulatedPurePursuit(RppParams(
                desired_linear_vel_mps=self.speed_mps, lookahead_time_s=self.lookahead_time_s,
                min_lookahead_m=self.min_lookahead_m, max_lookahead_m=self.max_lookahead_m,
                regulated_min_radius_m=self.regulated_min_radius_m, goal_tolerance_m=self.stop_tolerance_m))
        if self.kind == "stanley":
            return Stanley(StanleyParams(target_speed_mps=self.speed_mps, k=self.stanley_k,
                                         wheelbase_m=self.stanley_wheelbase_m, goal_tolerance_m=self.stop_tolerance_m))
        return BacksteppingController(BacksteppingGains(c1=self.c1, c2=self.c2, c3=self.c3))


# --- references ------------------------------------------------------------------------


class _TrajectoryRamps(Model):
    tau_s: NonNegativeFloat = Field(0.5, description="Start ramp time constant: v_d = v0 (1 - exp(-t/tau)). "
                                    "0 starts at full speed (a velocity jump).")
    duration_s: PositiveFloat | None = Field(None, description="Length of the trajectory in time; None: endless.")
    tau2_s: NonNegativeFloat = Field(0.0, description="Stop ramp time constant before duration_s "
                                     "(0: the desired point stops at once at the end).")

    def warp(self) -> TimeWarp:
        return TimeWarp(tau_s=self.tau_s, tau2_s=self.tau2_s, duration_s=self.duration_s)


class LineReference(_TrajectoryRamps):
    kind: Literal["line"]
    start: PoseConfig = Field(description="Start of the line; theta_rad is its direction.")
    v0_mps: PositiveFloat = Field(description="Desired speed along the line.")

    def curve(self, base_dir: Path) -> Curve:
        return Line(self.start.x_m, self.start.y_m, self.start.theta_rad, self.v0_mps)


class CircleReference(_TrajectoryRamps):
    kind: Literal["circle"]
    center_x_m: FiniteFloat = Field(0.0, description="Centre, north, metres.")
    center_y_m: FiniteFloat = Field(0.0, description="Centre, east, metres.")
    radius_m: PositiveFloat = Field(1.0, description="Radius, metres.")
    start_angle_rad: FiniteFloat = Field(0.0, description="Where on the circle the desired point starts.")
    w0_radps: FiniteFloat = Field(1.0, description="Desired turn rate; speed = radius * |w0|; positive "
                                  "turns from +x toward +y (clockwise seen from above in NED).")

    def curve(self, base_dir: Path) -> Curve:
        return Circle(self.center_x_m, self.center_y_m, self.radius_m, self.start_angle_rad, self.w0_radps)


class FigureEightReference(_TrajectoryRamps):
    kind: Literal["figure_eight"]
    center_x_m: FiniteFloat = Field(0.0, description="Centre (the crossing), north, metres.")
    center_y_m: FiniteFloat = Field(0.0, description="Centre, east, metres.")
    size_m: PositiveFloat = Field(3.0, description="Half-width of the eight along x.")
    period_s: PositiveFloat = Field(30.0, description="Time for one full eight at full speed.")

    def curve(self, base_dir: Path) -> Curve:
        return figure_eight(self.center_x_m, self.center_y_m, self.size_m, self.period_s)


class ExpressionReference(_TrajectoryRamps):
    kind: Literal["expression"]
    x: str = Field(description="x_d(u) in metres, a math expression in u (seconds of curve time).")
    y: str = Field(description="y_d(u) in metres.")

    def curve(self, base_dir: Path) -> Curve:
        curve = NumericCurve(compile_expression(self.x, "reference.x"), compile_expression(self.y, "reference.y"))
        # Checked finite over the whole domain now, not found out mid-run: to the end of the
        # curve's time, or over the first EXPRESSION_CHECK_ENDLESS_S of an endless one.
        end_s = self.duration_s if self.duration_s is not None else EXPRESSION_CHECK_ENDLESS_S
        check_curve_finite(curve, self.warp().u(end_s), "reference (x, y)")
        return curve


WaypointProfile = Literal["planned", "paper"]
PROFILE_DOC = ("planned: the desired posture respects the rover (corners become arcs within corner_tolerance_m, "
               "the speed is planned from rover.limits and rover.actuator_lag_s, the desired point's lead over the "
               "rover is bounded; service/tracking/speed_profile.py). paper: section V exactly, v_r = v0 (1 - "
               "exp(-t/tau)) (1 - exp(-s/tau2)) whatever the rover can do, the heading jumping at each corner.")
CORNER_TOLERANCE_DOC = ("Planned profile: the farthest the desired posture passes from a corner (the arc that "
                        "replaces it). Smaller: closer to the corner, but slower through it (the arc is tighter).")


class WaypointReference(Model):
    kind: Literal["waypoints"]
    points: list[tuple[FiniteFloat, FiniteFloat]] | None = Field(
        None, description="Inline polyline [[x_m, y_m], ...] in local NED.")
    file: str | None = Field(None, description="A waypoint YAML file (frame: local_ned, points: ...), "
                             "relative to the config file.")
    v0_mps: PositiveFloat = Field(1.0, description="Cruise speed v0 along the polyline.")
    tau_s: NonNegativeFloat = Field(0.5, description="Start ramp time constant (s).")
    tau2_m: NonNegativeFloat = Field(0.5, description="Stop ramp constant (m): v_r = v0 (1 - exp(-s/tau2)). "
                                     "Paper profile only (the planned one brakes by the rover's limits and lag).")
    profile: WaypointProfile = Field("planned", description=PROFILE_DOC)
    corner_tolerance_m: PositiveFloat = Field(0.04, description=CORNER_TOLERANCE_DOC)

    @model_validator(mode="after")
    def _one_source(self) -> WaypointReference:
        if (self.points is None) == (self.file is None):
            raise ValueError("give exactly one of 'points' or 'file'")
        return self

    def polyline(self, base_dir: Path) -> list[tuple[float, float]]:
        if self.points is not None:
            return [(float(x), float(y)) for x, y in self.points]
        assert self.file is not None
        return load_waypoints(resolve_path(self.file, base_dir))


#: An endless expression trajectory is checked finite over this much curve time at load.
EXPRESSION_CHECK_ENDLESS_S = 3600.0

TrajectoryReference = LineReference | CircleReference | FigureEightReference | ExpressionReference
ReferenceConfig = Annotated[TrajectoryReference | WaypointReference, Field(discriminator="kind")]


def build_reference(config: TrajectoryReference | WaypointReference, base_dir: Path,
                    rover: RoverConfig | None = None) -> Reference:
    """The reference of ``config``; a planned waypoint path plans with ``rover``'s limits (none: unlimited)."""
    if isinstance(config, WaypointReference):
        return build_waypoint_path(config.polyline(base_dir), config, rover)
    return Trajectory(config.curve(base_dir), config.warp())


#: The planned profile fits a curve at every corner (``bench/bench_paths.py`` prints the cost: about
#: 5 ms a corner here on a busy machine, 1.6 times that for a car whose corners swing wide; a
#: control step then costs the same whatever the path's length). More points than this are refused
#: with this number named: at the limit start-up plans for about 25 s (a car's, about 40 s; a
#: mission from the autopilot is planned off the event loop, within ``failsafe.startup_timeout_s``).
PLANNED_PROFILE_MAX_POINTS = 5000


def build_waypoint_path(points: list[tuple[float, float]], config: WaypointReference | MissionReference,
                        rover: RoverConfig | None) -> WaypointPath:
    """A polyline as the configured profile: section V exactly, or planned from the rover's limits."""
    if config.profile == "paper":
        return WaypointPath(points, config.v0_mps, config.tau_s, config.tau2_m)
    if len(points) > PLANNED_PROFILE_MAX_POINTS:
        raise ValueError(f"profile 'planned' plans every corner (about 2 ms a corner here): at most "
                         f"{PLANNED_PROFILE_MAX_POINTS} points, got {len(points)}; thin the path or use "
                         "profile 'paper' (built in linear time)")
    rover = rover or RoverConfig()
    limits = ProfileLimits.from_rover(rover.rover_limits(), config.v0_mps, rover.actuator_lag_s,
                                      config.corner_tolerance_m)
    return PlannedWaypointPath(points, config.v0_mps, config.tau_s, limits)


#: A waypoint file larger than this is refused before it is parsed: YAML loads at roughly
#: 40,000 points a second here, so this bounds start-up to a few seconds (about 180,000 points).
WAYPOINT_FILE_MAX_BYTES = 4 * 1024 * 1024


def load_waypoints(path: Path) -> list[tuple[float, float]]:
    """Read a waypoint file: YAML with ``frame: local_ned`` and ``points: [[x, y], ...]`` in metres.

    At most ``WAYPOINT_FILE_MAX_BYTES``; aliases bounded as in :func:`read_yaml`.
    """
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read waypoint file: {exc.strerror or exc}") from None
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a waypoint file")
    if size > WAYPOINT_FILE_MAX_BYTES:
        raise ConfigError(f"{path}: waypoint file of {size / 1e6:.1f} MB; the limit is "
                          f"{WAYPOINT_FILE_MAX_BYTES / 1e6:.1f} MB (about 180,000 points): thin the path")
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a waypoint file is a mapping with 'frame' and 'points'")
    frame = data.get("frame")
    if frame != "local_ned":
        raise ConfigError(f"{path}: frame must be 'local_ned' (x north, y east, metres), got {frame!r:.60}")
    points = data.get("points")
    if not isinstance(points, list):
        raise ConfigError(f"{path}: 'points' must be a list of [x_m, y_m] pairs")
    parsed: list[tuple[float, float]] = []
    for index, point in enumerate(points):
        if not (isinstance(point, list | tuple) and len(point) == 2
                and all(isinstance(c, int | float) and not isinstance(c, bool) for c in point)):
            raise ConfigError(f"{path}: points[{index}] must be [x_m, y_m], got {point!r:.60}")
        x, y = float(point[0]), float(point[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ConfigError(f"{path}: points[{index}] is not finite: {point!r}")
        parsed.append((x, y))
    if len(parsed) < 2:
        raise ConfigError(f"{path}: a waypoint path needs at least 2 points, got {len(parsed)}")
    if all(p == parsed[0] for p in parsed):
        raise ConfigError(f"{path}: a waypoint path needs two distinct points; all {len(parsed)} are at "
                          f"{parsed[0]}")
    return parsed


def resolve_path(name: str, base_dir: Path) -> Path:
    """A file named in a config: absolute, relative to the config file, or to ``config/``."""
    candidate = Path(name).expanduser()
    if candidate.is_absolute():
        return candidate
    for root in (base_dir, CONFIG_DIR):
        if (root / candidate).exists():
            return root / candidate
    return base_dir / candidate


# --- the rover -------------------------------------------------------------------------


class LimitsConfig(Model):
    """The rover's limits, applied after any controller (see service/tracking/limits.py)."""

    max_speed_mps: LimitFloat = Field(math.inf, description="Largest forward speed either way.")
    max_turn_rate_radps: LimitFloat = Field(math.inf, description="Largest turn rate either way.")
    max_wheel_speed_mps: LimitFloat = Field(
        math.inf, description="Largest wheel rim speed (m/s); v and w are scaled together to meet it, "
        "so the curvature is kept.")
    max_accel_mps2: LimitFloat = Field(math.inf, description="Largest change of v per second. "
                                       "The smooth stop of every failsafe decelerates at this rate.")
    max_ang_accel_radps2: LimitFloat = Field(math.inf, description="Largest change of w per second.")


class RoverConfig(Model):
    wheel_radius_m: PositiveFloat = Field(0.1, description="R of (25)-(26). A wrong value scales speed "
                                          "and odometry by the same error.")
    track_width_m: PositiveFloat = Field(0.5, description="D_w of (25)-(26), between the wheel contact "
                                         "points. Too small: the rover turns less than commanded.")
    limits: LimitsConfig = LimitsConfig()
    actuator_lag_s: NonNegativeFloat = Field(
        0.0, description="How long the rover's speed takes to follow a command (first-order time constant, s). "
        "The planned waypoint profile brakes this much earlier for corners and the stop; too small: the rover "
        "runs wide at corners and past the goal; too large: it slows early.")
    min_turn_radius_m: NonNegativeFloat = Field(
        0.0, description="The tightest turn the rover can make, m (a car's steering limit; 0: it turns on the spot, "
        "as a differential drive does). Commands keep |w| <= |v| / radius, and the planned waypoint profile "
        "rounds corners no tighter than 1.25 x it (farther from the corner than corner_tolerance_m if need be). "
        "Too small: the rover cannot follow the corners it is given and runs wide.")

    def rover_limits(self) -> RoverLimits:
        lim = self.limits
        return RoverLimits(
            max_speed_mps=lim.max_speed_mps, max_turn_rate_radps=lim.max_turn_rate_radps,
            max_wheel_speed_radps=lim.max_wheel_speed_mps / self.wheel_radius_m,
            max_accel_mps2=lim.max_accel_mps2, max_ang_accel_radps2=lim.max_ang_accel_radps2,
            wheel_radius_m=self.wheel_radius_m, track_width_m=self.track_width_m,
            min_turn_radius_m=self.min_turn_radius_m)


class PlantConfig(Model):
    """The simulated rover's physics beyond the ideal unicycle. Defaults: ideal."""

    motor_time_constant_s: NonNegativeFloat = Field(0.0, description="First-order motor lag of each wheel.")
    max_wheel_speed_mps: LimitFloat = Field(math.inf, description="Motor speed limit as wheel rim speed.")
    max_wheel_accel_mps2: LimitFloat = Field(math.inf, description="Motor acceleration limit at the rim.")
    slip_fraction: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(0.0, description="Mean wheel slip.")
    slip_std: NonNegativeFloat = Field(0.0, description="Per-step slip spread.")
    encoder_counts_per_rev: Annotated[int, Field(ge=0)] = Field(0, description="0: exact encoder.")
    encoder_noise_rad: NonNegativeFloat = Field(0.0, description="Encoder noise, radians of wheel.")
    seed: int = Field(0, description="Seed of the slip and encoder noise: the same seed repeats a run.")


# --- scenarios --------------------------------------------------------------------------


class ScenarioConfig(Model):
    """A lock-step simulation: controller + reference + plant, no I/O."""

    name: str
    description: str = ""
    dt_s: PositiveFloat = Field(0.01, description="Control period (the paper samples at 0.01 s).")
    duration_s: PositiveFloat = Field(description="Longest simulated time; the run ends earlier once the "
                                      "reference is finished and the rover has stopped near its goal.")
    goal_tolerance_m: PositiveFloat = Field(0.05, description="Arrived: within this of the goal.")
    controller: ControllerConfig = ControllerConfig()
    reference: ReferenceConfig
    initial_pose: PoseConfig = PoseConfig()
    rover: RoverConfig = RoverConfig()
    plant: PlantConfig = PlantConfig()
    odometry: bool = Field(False, description="Feed the controller the pose dead-reckoned from the plant's "
                           "(noisy, quantised) encoders instead of the true pose.")


ModelT = TypeVar("ModelT", bound=BaseModel)


def format_validation_error(error: ValidationError, source: str) -> str:
    """One line per problem, each naming the file, the field and what is wrong."""
    lines = []
    for item in error.errors():
        where = ".".join(str(part) for part in item["loc"]) or "(top level)"
        message = str(item["msg"]).removeprefix("Value error, ")
        lines.append(f"{source}: {where}: {message[:300]}")
    return "\n".join(lines)


def parse_model(model: type[ModelT], data: Any, source: str) -> ModelT:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


#: Alias expansion may add at most this many nodes to a YAML document (a "billion laughs"
#: file of a few hundred bytes otherwise expands to gigabytes).
YAML_MAX_ALIAS_EXPANSION = 10_000
#: A configuration file larger than this is refused before it is parsed.
CONFIG_FILE_MAX_BYTES = 1024 * 1024


class _NamingLoader(yaml.SafeLoader):
    """The safe loader, a value it cannot construct raised as a YAML error at the node's line: a date
    that does not exist (``2024-13-01``), an integer of more than 4300 digits, ``!!int abc`` are a
    plain ``ValueError`` in PyYAML. Used only to say where, once a load failed so (it costs a
    try per node: a quarter more on a 4 MB waypoint file)."""

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except (ValueError, OverflowError) as exc:
            text = node.value if isinstance(node.value, str) else node.tag
            shown = text if len(text) <= 40 else text[:40] + "..."
            raise yaml.constructor.ConstructorError(None, None, f"{shown!r}: {exc}", node.start_mark) from None


class _BoundedAliasLoader(yaml.SafeLoader):
    """The safe loader, refusing a document whose aliases expand it by more than the bound."""

    def compose_document(self) -> Any:
        node = super().compose_document()
        unique: set[int] = set()
        expanded: dict[int, int] = {}

        def size(n: yaml.Node, depth: int) -> int:
            if depth > 200:
                raise yaml.YAMLError("nested more than 200 levels deep")
            unique.add(id(n))
            if id(n) in expanded:
                return expanded[id(n)]
            total = 1
            if isinstance(n, yaml.SequenceNode):
                total += sum(size(child, depth + 1) for child in n.value)
            elif isinstance(n, yaml.MappingNode):
                total += sum(size(k, depth + 1) + size(v, depth + 1) for k, v in n.value)
            expanded[id(n)] = total
            if total - len(unique) > YAML_MAX_ALIAS_EXPANSION:
                raise yaml.YAMLError(f"aliases expand the document beyond {YAML_MAX_ALIAS_EXPANSION} extra "
                                     "nodes: refused")
            return total

        if node is not None:
            size(node, 0)
        return node


def _may_have_anchors(text: str) -> bool:
    return "&" in text


def parse_yaml_text(text: str, source: str) -> Any:
    """YAML, safely: libyaml where the text cannot hold an alias (fast for big waypoint
    files), the bounded pure-Python loader otherwise. Raises :class:`ConfigError`."""
    try:
        try:
            if _may_have_anchors(text):
                return yaml.load(text, Loader=_BoundedAliasLoader)
            return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
        except (ValueError, OverflowError) as exc:  # a scalar's own error: load again to say where
            yaml.load(text, Loader=_NamingLoader)
            raise yaml.YAMLError(str(exc)) from None  # not found again: said without a line
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{source}: not valid YAML{where}: {str(problem)[:200]}") from None
    except RecursionError:
        raise ConfigError(f"{source}: not valid YAML: nested too deeply") from None


def read_yaml(path: Path, max_bytes: int | None = None) -> Any:
    """Read and parse a YAML file; any problem is a one-line :class:`ConfigError` naming it."""
    limit = max_bytes if max_bytes is not None else max(CONFIG_FILE_MAX_BYTES, WAYPOINT_FILE_MAX_BYTES)
    try:
        if path.is_dir():
            raise ConfigError(f"{path}: is a directory, not a YAML file")
        size = path.stat().st_size
        if size > limit:
            raise ConfigError(f"{path}: {size / 1e6:.1f} MB; the limit is {limit / 1e6:.1f} MB")
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file: {exc.reason} at byte {exc.start}") from None
    return parse_yaml_text(text, str(path))


def load_scenario(path: Path) -> ScenarioConfig:
    data = read_yaml(path, CONFIG_FILE_MAX_BYTES)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a scenario is a mapping (name, duration_s, reference, ...), "
                          f"got {type(data).__name__}")
    return parse_model(ScenarioConfig, data, str(path))


def find_scenario(name_or_file: str) -> Path:
    """A scenario file path, or the name of one shipped in ``config/scenarios``."""
    candidate = Path(name_or_file)
    if candidate.suffix in (".yaml", ".yml") or candidate.exists():
        if not candidate.exists():
            raise ConfigError(f"{candidate}: no such scenario file")
        return candidate
    shipped = CONFIG_DIR / "scenarios" / f"{name_or_file}.yaml"
    if not shipped.exists():
        names = sorted(p.stem for p in (CONFIG_DIR / "scenarios").glob("*.yaml"))
        raise ConfigError(f"no scenario named {name_or_file!r}; shipped: {', '.join(names)}")
    return shipped


# --- the daemon -------------------------------------------------------------------------


class AxisConfigModel(Model):
    node_id: Annotated[int, Field(ge=0, le=0x3F)] = Field(description="The ODrive axis' CAN node id (0..63).")
    direction: Literal[1, -1] = Field(1, description="+1 if positive motor turns drive the rover forward; -1 for "
                                      "the mirrored motor. Wrong: the rover spins on the spot when told to go.")


class CanConfig(Model):
    """The CAN bus to the two ODrive wheel axes (CANSimple, firmware 0.6)."""

    interface: str = Field("virtual", description="python-can interface: socketcan on a rover, virtual in-process.")
    channel: str = Field("neurotrack-demo", description="can0 on a rover; a virtual channel name otherwise.")
    bitrate: Annotated[int, Field(gt=0)] | None = Field(None, description="Ignored by socketcan (set it with ip link).")
    dbc: str = Field("odrive_cansimple.dbc", description="The DBC file, relative to config/ or absolute.")
    left: AxisConfigModel = Field(AxisConfigModel(node_id=0, direction=1), description="The left wheel's axis.")
    right: AxisConfigModel = Field(AxisConfigModel(node_id=1, direction=-1), description="The right wheel's axis "
                                   "(mirrored: direction -1 by default).")
    gear_ratio: PositiveFloat = Field(1.0, description="Motor turns per wheel turn. Wrong: speed and odometry scale "
                                      "by the error.")
    heartbeat_timeout_s: PositiveFloat = Field(0.5, description="An axis silent this long is lost (failsafe). "
                                               "ODrive heartbeats come at 10 Hz by default.")
    arm_timeout_s: PositiveFloat = Field(3.0, description="How long closed-loop control may take to confirm.")
    max_receive_lag_s: PositiveFloat = Field(
        0.2, description="Failsafe when the mean receive lag (a frame's kernel timestamp to its handling by the "
        "daemon, over half a second) exceeds this: the daemon would be steering on a picture of the axes this "
        "old. Measured per frame and recorded (lag_s on /can/rx, rx_lag_max_ms in the summary).")


class MavlinkConfig(Model):
    """The link to an ArduPilot Rover autopilot."""

    endpoint: str = Field("udpin:127.0.0.1:14550", description="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
                          "or a serial DEVICE:BAUD.")
    source_system: Annotated[int, Field(ge=1, le=255)] = Field(1, description="Our own MAVLink system id.")
    source_component: Annotated[int, Field(ge=1, le=255)] = Field(
        191, description="Our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).")
    target_system: Annotated[int, Field(ge=1, le=255)] = Field(1, description="The autopilot's system id; "
                                                               "messages from any other are ignored.")
    target_component: Annotated[int, Field(ge=0, le=255)] = Field(1, description="The autopilot's component id.")
    stream_rate_hz: PositiveFloat = Field(20.0, description="Rate asked for LOCAL_POSITION_NED and ATTITUDE; "
                                          "ArduPilot caps it at 0.8 x SCHED_LOOP_RATE and says so.")
    heartbeat_timeout_s: PositiveFloat = Field(3.0, description="Autopilot silent this long: failsafe.")
    set_guided_and_arm: bool = Field(False, description="Switch to GUIDED and arm by ourselves. False: wait for "
                                     "a pilot to do it.")
    hold_on_stop: bool = Field(True, description="Switch to HOLD after a stop.")
    command_timeout_s: PositiveFloat = Field(1.5, description="Wait this long for a COMMAND_ACK before resending.")
    command_retries: Annotated[int, Field(ge=0)] = Field(3, description="Resends of an unanswered COMMAND_LONG.")
    mission_timeout_s: PositiveFloat = Field(2.0, description="Mission protocol timeout per item.")
    mission_retries: Annotated[int, Field(ge=0)] = Field(5, description="Resends of an unanswered mission request.")
    signing_key_file: str | None = Field(
        None, description="MAVLink 2 signing: a file holding the 32-byte secret as 64 hex digits (or 32 raw bytes), "
        "owned by the daemon's user and readable by nobody else (chmod 600), else start-up fails. With it, every "
        "frame we send is signed and every unsigned, wrongly signed or replayed frame is refused and counted. "
        "The key is never logged nor recorded (a fingerprint is). Put the same key on the autopilot with "
        "`neurotrack mavlink setup-signing`. None: unsigned (anyone on the network can steer the rover).")
    signing_link_id: Annotated[int, Field(ge=0, le=255)] = Field(
        1, description="Our signing link id. The autopilot keeps a timestamp per (link id, system, component): "
        "two signers sharing our system/component ids need different link ids.")
    peer_address: str | None = Field(
        None, description="udpin only: the vehicle's HOST:PORT. Given: only datagrams from there are read and "
        "replies go only there. None: bind to the address of the first valid autopilot HEARTBEAT (signed when "
        "signing is on). Datagrams from any other address are counted and dropped unread.")
    rebind_after_silence_s: PositiveFloat = Field(
        5.0, description="udpin with signing and no peer_address: a learned binding moves to a new address only "
        "after the bound one has been silent this long and the new one sends a correctly signed, new autopilot "
        "HEARTBEAT (the vehicle's IP changed). Without signing the binding never moves: restart the daemon.")
    link_lost_s: PositiveFloat | None = Field(
        None, description="Nothing valid from the vehicle for this long: the failsafe names the lost link (with "
        "the endpoint and how long) rather than a stale pose. None: 0.8 x failsafe.pose_stale_s when the autopilot "
        "gives the pose, else heartbeat_timeout_s. A TCP or serial link that drops is named at once.")
    min_stream_rate_hz: PositiveFloat | None = Field(
        None, description="The least LOCAL_POSITION_NED and ATTITUDE rate, as measured at the receiver, to start "
        "with: measured below it, start-up fails saying so. None: 0.5 x stream_rate_hz.")
    after_reboot: Literal["refuse_changes", "take_new"] = Field(
        "refuse_changes", description="After an autopilot reboot (with the autopilot's pose) the origin, and the "
        "mission when the path is the mission, are read again and compared with those of the start, before the "
        "pose is trusted again. refuse_changes: a changed one is a failsafe that does not clear, naming what "
        "changed (how far the origin moved, which item differs). take_new: a new origin is taken (a path from a "
        "file is in the autopilot's local frame, so it then follows the new origin); a changed mission is "
        "always refused, since the path was built from the old one.")

    @model_validator(mode="after")
    def _peer_address_is_host_port(self) -> MavlinkConfig:
        if self.peer_address is not None:
            if not self.endpoint.startswith("udpin:"):
                raise ValueError(f"peer_address is for a udpin endpoint, not {self.endpoint!r}")
            host, sep, port = self.peer_address.rpartition(":")
            if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
                raise ValueError(f"peer_address {self.peer_address!r}: expected HOST:PORT")
        return self

    def peer(self) -> tuple[str, int] | None:
        if self.peer_address is None:
            return None
        host, _, port = self.peer_address.rpartition(":")
        return host, int(port)


class MissionReference(Model):
    """Track the autopilot's mission: its NAV_WAYPOINT items as a local NED polyline."""

    kind: Literal["mission"]
    v0_mps: PositiveFloat = Field(1.0, description="Cruise speed v0 along the mission's polyline.")
    tau_s: NonNegativeFloat = Field(0.5, description="Start ramp time constant (s).")
    tau2_m: NonNegativeFloat = Field(0.5, description="Stop ramp constant (m).")
    start_from_robot: bool = Field(True, description="Start the polyline at the rover's position.")
    profile: WaypointProfile = Field("planned", description=PROFILE_DOC)
    corner_tolerance_m: PositiveFloat = Field(0.04, description=CORNER_TOLERANCE_DOC)


DaemonPathConfig = Annotated[TrajectoryReference | WaypointReference | MissionReference, Field(discriminator="kind")]


class ControlConfig(Model):
    rate_hz: Annotated[float, Field(gt=0.0, le=1000.0)] = Field(
        100.0, description="Control loop rate on a drift-free monotonic schedule.")
    react_to_pose: bool = Field(True, description="Run each cycle as soon as a fresh pose arrives within its "
                                "period instead of at the period's end: the command leaves right after the pose "
                                "(lower latency) and the rate stays rate_hz. False: cycles only at the ticks.")
    controller: ControllerConfig = Field(
        ControllerConfig(kind="discrete", A=4.52, B=2.79, D=2.79, k2=5.72, k3=7.09),
        description="The discrete-path law (27)-(30). The defaults are the embedded rover's tuned gains "
        "(neurotrack tune, no --config: the worst cross-track max over the benchmark paths and four rover "
        "variations 0.118 m against the hand-picked A=5, k3=6's 0.197 m, at the same per-step dv and jerk; "
        "re-tuned with the pose predictor on, 10000 candidates: still the best found, worst case 0.137 m, "
        "RMS 0.030 m, dv 0.010 m/s per step, peak jerk 70.5 m/s^3); "
        "they suit a rover with little actuator lag (on bench/bench_tracking.py's 0.4 s-lag plant the hand-picked "
        "ones do better): tune a laggy rover's with neurotrack tune --config. The paper's own gains are in "
        "config/scenarios.")
    path: DaemonPathConfig = Field(
        WaypointReference(kind="waypoints", file="paths/demo.yaml", v0_mps=0.8, tau_s=0.5, tau2_m=0.5),
        description="What to track.")
    goal_tolerance_m: PositiveFloat = Field(0.1, description="The run is done when the path is finished and the "
                                            "rover is this close to its end and at rest by its own measurement.")
    finish_timeout_s: PositiveFloat = Field(15.0, description="After the path is finished, stop anyway after this "
                                            "(a failsafe naming the distance left).")


class FailsafeConfig(Model):
    pose_stale_s: PositiveFloat = Field(0.25, description="A pose older than this: smooth stop.")
    pose_hold_s: PositiveFloat = Field(
        0.1, description="A pose older than this (no new one since) is not tracked from: the commands ramp toward "
        "zero within the acceleration limits until a new pose comes, so they never grow on a frozen pose. Above "
        "the pose source's period (CAN odometry 100 Hz, MAVLink 20 Hz); below pose_stale_s.")
    wheel_follow_tolerance_mps: PositiveFloat = Field(
        0.3, description="A wheel whose measured rim speed differs from its command by more than this ...")
    wheel_follow_time_s: PositiveFloat = Field(0.5, description="... for this long is not following: smooth stop.")
    startup_timeout_s: PositiveFloat = Field(60.0, description="Devices and a first pose must appear within this.")
    stop_timeout_s: PositiveFloat = Field(5.0, description="Longest smooth stop before the axes are idled anyway.")
    resume_after_takeover: bool = Field(False, description="After a pilot takeover ends, re-arm and track the rest "
                                        "of a waypoint path (False: stay idle and end the run).")
    no_progress_s: PositiveFloat | None = Field(
        10.0, description="The rover moved less than 5 cm and turned less than 5 degrees for this long while the "
        "path is not finished (a car facing too far from the path to turn onto it, a rover stuck): smooth stop, "
        "naming where it stands. None: never.")


class RecorderConfig(Model):
    """Recording every signal to MCAP (see service/recording/recorder.py)."""

    enabled: bool = Field(True, description="Record the run to MCAP.")
    directory: str = Field("logs", description="Where MCAP files go (relative to the working directory).")
    rotate_max_bytes: Annotated[int, Field(gt=0)] | None = Field(512 * 1024 * 1024, description="Rotate at this size.")
    rotate_max_duration_s: PositiveFloat | None = Field(3600.0, description="Rotate after this long.")
    flush_interval_s: PositiveFloat = Field(1.0, description="Chunks are closed and flushed this often: a crash "
                                            "loses at most about this much.")
    fsync_interval_s: PositiveFloat = Field(1.0, description="Data reaches the disk (fsync) this often: a power cut "
                                            "loses at most about this much.")
    compression: Literal["zstd", "lz4", "none"] = Field("zstd", description="Chunk compression (zstd: smallest, "
                                                        "as fast as lz4 here).")
    queue_max_messages: Annotated[int, Field(gt=0)] = Field(20000, description="Beyond this, messages are dropped "
                                                             "and counted rather than delay the control loop.")
    stop_on_error: bool = Field(False, description="If recording fails (disk full): stop the rover (True) or keep "
                                "controlling without a log (False).")


class LiveViewConfig(Model):
    """The live view: the run's channels over a Foxglove WebSocket (see service/recording/live.py), to watch
    a run from the Foxglove app (Open connection, Foxglove WebSocket, ws://HOST:PORT) with the shipped layout."""

    enabled: bool = Field(True, description="Serve the live view while the daemon runs. If the address cannot be "
                          "bound (port in use), the daemon logs an error and runs without it.")
    host: str = Field("127.0.0.1", description="Address to listen on. The server has no authentication: anything "
                      "but loopback (127.0.0.1) shows the run to that whole network; for a laptop next to the "
                      "rover prefer an SSH tunnel (ssh -L 8765:127.0.0.1:8765 rover).")
    port: Annotated[int, Field(ge=0, le=65535)] = Field(8765, description="TCP port (Foxglove's default 8765; 0: "
                                                        "any free port, logged at start).")
    queue_max_messages: Annotated[int, Field(gt=0)] = Field(8192, description="Records waiting for the publisher "
                                                             "thread; beyond this they are dropped (and counted) "
                                                             "rather than delay the control loop.")
    client_backlog_messages: Annotated[int, Field(gt=0)] = Field(1024, description="Messages queued per client; a "
                                                                  "client slower than the stream loses its oldest "
                                                                  "ones, and never slows the rover.")

    @field_validator("host")
    @classmethod
    def _an_address(cls, value: str) -> str:
        import ipaddress

        if value == "localhost":
            return value
        try:
            ipaddress.ip_address(value)
        except ValueError:
            raise ValueError(f"{value!r} is not an IP address (e.g. 127.0.0.1, or 0.0.0.0 for every interface)") \
                from None
        return value


class SimConfig(Model):
    """The simulated rover run inside the daemon's process (the embedded demo)."""

    enabled: bool = Field(False, description="Run the simulated ODrive rover in-process on the CAN config's bus.")
    plant: PlantConfig = PlantConfig(motor_time_constant_s=0.05, max_wheel_speed_mps=1.6, max_wheel_accel_mps2=3.0,
                                     slip_fraction=0.005, slip_std=0.002, encoder_counts_per_rev=8192,
                                     encoder_noise_rad=0.0002, seed=1)
    initial_pose: PoseConfig = PoseConfig()


class PoseSourceConfig(Model):
    kind: Literal["wheel_odometry", "mavlink"] = Field(
        "wheel_odometry", description="wheel_odometry: ODrive encoder estimates over CAN; mavlink: the autopilot.")
    initial_pose: PoseConfig = Field(PoseConfig(), description="Where wheel odometry starts.")


class ActuatorConfig(Model):
    kind: Literal["odrive", "mavlink"] = Field(
        "odrive", description="odrive: both wheel axes over CAN; mavlink: guided velocity targets to the autopilot.")


class DaemonConfig(Model):
    """``neurotrack run``: every field has a default, and the defaults are the embedded demo."""

    rover: RoverConfig = RoverConfig(limits=LimitsConfig(max_speed_mps=1.0, max_turn_rate_radps=2.0,
                                                          max_wheel_speed_mps=1.5, max_accel_mps2=1.0,
                                                          max_ang_accel_radps2=3.0))
    control: ControlConfig = ControlConfig()
    pose_source: PoseSourceConfig = PoseSourceConfig()
    actuator: ActuatorConfig = ActuatorConfig()
    can: CanConfig = CanConfig()
    mavlink: MavlinkConfig = MavlinkConfig()
    failsafe: FailsafeConfig = FailsafeConfig()
    recorder: RecorderConfig = RecorderConfig()
    live: LiveViewConfig = LiveViewConfig()
    sim: SimConfig = Field(SimConfig(), description="Off in every config file unless set; on only in the "
                           "embedded default (neurotrack run without --config).")

    @model_validator(mode="after")
    def _consistent(self) -> DaemonConfig:
        lim = self.rover.limits
        if math.isinf(lim.max_accel_mps2) or math.isinf(lim.max_ang_accel_radps2):
            raise ValueError("rover.limits.max_accel_mps2 and max_ang_accel_radps2 must be finite for the daemon: "
                             "every smooth stop decelerates at these rates")
        if math.isinf(lim.max_wheel_speed_mps):
            raise ValueError("rover.limits.max_wheel_speed_mps must be finite for the daemon")
        if self.can.left.node_id == self.can.right.node_id:
            raise ValueError(f"can.left.node_id and can.right.node_id are both {self.can.left.node_id}: each wheel's "
                             "axis needs its own CAN node id")
        if isinstance(self.control.path, MissionReference) and "mavlink" not in (self.pose_source.kind,
                                                                                self.actuator.kind):
            raise ValueError("control.path.kind 'mission' needs a MAVLink link (pose_source or actuator kind mavlink)")
        if self.sim.enabled and self.can.interface != "virtual":
            raise ValueError("sim.enabled emulates ODrive axes on the daemon's own bus: only allowed on the 'virtual' "
                             f"CAN interface, not {self.can.interface!r} (run 'neurotrack sim' for a vcan0 rover)")
        if self.sim.enabled and (self.pose_source.kind, self.actuator.kind) != ("wheel_odometry", "odrive"):
            raise ValueError("sim.enabled runs the simulated ODrive rover: it needs pose_source wheel_odometry and "
                             "actuator odrive (for a MAVLink vehicle run 'neurotrack sim --mavlink' separately)")
        return self


def load_daemon_config(path: Path | None) -> tuple[DaemonConfig, Path, str]:
    """The config at ``path``, or the embedded default; with the folder that names in it
    resolve against, and the text recorded with the run."""
    if path is None:
        config = DaemonConfig(sim=SimConfig(enabled=True))
        return config, CONFIG_DIR, yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
    data = read_yaml(path, CONFIG_FILE_MAX_BYTES)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a daemon config is a mapping of sections (rover, control, can, ...), "
                          f"got {type(data).__name__}")
    return parse_model(DaemonConfig, data, str(path)), path.resolve().parent, path.read_text()
