"""The recorder's channels: every topic, its JSON schema, and how a value becomes a message.

One place for the topic list. Messages are JSON (MCAP message encoding
``json``) described by JSON Schemas (schema encoding ``jsonschema``). Where
Foxglove has a well-known schema (poses, transforms, logs) the channel uses it
verbatim, so a log opens in Foxglove with a 3D view; the project's own records
use ``neurotrack.*`` schemas.

Frames, so that Foxglove's 3D panel (z up) shows the path the right way round:

- ``map``: east-north-up (REP 103), the root of the transform tree;
- ``local_ned``: the project's local frame (x north, y east, z down), a fixed
  rotation of ``map`` published on ``/tf``;
- ``base_link``: the rover body (x forward, y right, z down), child of
  ``local_ned`` by the measured pose on ``/tf``.

``/pose`` and ``/desired_pose`` are ``foxglove.PoseInFrame`` in ``local_ned``;
``/path/planned`` is the path the rover is asked to follow, a
``foxglove.PosesInFrame`` in ``local_ned`` (the waypoints, or a curve sampled),
written once the path is known, before tracking starts.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

from service.tracking.paths import Reference, Trajectory, WaypointPath
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, WheelFeedback, WheelSpeeds

JsonObject = dict[str, Any]

SCHEMA_ENCODING: Final = "jsonschema"
MESSAGE_ENCODING: Final = "json"

TOPIC_STEP: Final = "/tracker/step"
TOPIC_POSE: Final = "/pose"
TOPIC_DESIRED_POSE: Final = "/desired_pose"
TOPIC_TF: Final = "/tf"
TOPIC_WHEEL_FEEDBACK: Final = "/wheels/feedback"
TOPIC_WHEEL_COMMAND: Final = "/wheels/command"
TOPIC_STATE: Final = "/state"
TOPIC_FAILSAFE: Final = "/failsafe"
TOPIC_LOG: Final = "/log"
TOPIC_CAN_RX: Final = "/can/rx"
TOPIC_CAN_TX: Final = "/can/tx"
TOPIC_MAVLINK_RX: Final = "/mavlink/rx"
TOPIC_MAVLINK_TX: Final = "/mavlink/tx"
TOPIC_RECORDER_STATS: Final = "/recorder/stats"
TOPIC_SUMMARY: Final = "/summary"
TOPIC_PLANNED_PATH: Final = "/path/planned"

FRAME_MAP: Final = "map"
FRAME_LOCAL_NED: Final = "local_ned"
FRAME_BASE_LINK: Final = "base_link"

#: Metadata record names.
METADATA_CONFIG: Final = "neurotrack.config"
METADATA_RUN: Final = "neurotrack.run"
METADATA_RECOVERY: Final = "neurotrack.recovery"


@dataclass(frozen=True, slots=True)
class ChannelSpec:
    """A topic, the name of its schema, and the JSON Schema of its messages."""

    topic: str
    schema_name: str
    schema: Mapping[str, Any]
    description: str

    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema, indent=1, sort_keys=False).encode()


# --- JSON Schema building blocks -------------------------------------------------------------

_NUMBER: Final[JsonObject] = {"type": "number"}
_NULLABLE_NUMBER: Final[JsonObject] = {"type": ["number", "null"]}
_STRING: Final[JsonObject] = {"type": "string"}
_COUNT: Final[JsonObject] = {"type": "integer", "minimum": 0}


def _object(properties: Mapping[str, Any], *, title: str = "", description: str = "",
            closed: bool = True) -> JsonObject:
    schema: JsonObject = {"type": "object"}
    if title:
        schema["title"] = title
    if description:
        schema["description"] = description
    schema["properties"] = dict(properties)
    schema["required"] = list(properties)
    schema["additionalProperties"] = not closed
    return schema


def _described(base: Mapping[str, Any], description: str) -> JsonObject:
    return {**base, "description": description}


_POSE2D: Final = _object(
    {
        "x_m": _described(_NUMBER, "north, m"),
        "y_m": _described(_NUMBER, "east, m"),
        "theta_rad": _described(_NUMBER, "heading from north, clockwise seen from above, rad"),
    },
    title="neurotrack.Pose2D",
)
_WHEEL_SPEEDS: Final = _object(
    {"left_radps": _NUMBER, "right_radps": _NUMBER},
    title="neurotrack.WheelSpeeds",
    description="wheel angular velocities, positive driving the rover forward, rad/s",
)

# --- Foxglove's well-known schemas ---------------------------------------------------------
# From github.com/foxglove/foxglove-sdk schemas/jsonschema/*.json (same properties as the
# published foxglove/schemas set; the SDK's optional "uuid"/"lineage" fields, which refer to
# another file by "$ref", are left out so each schema stands alone).

_FOXGLOVE_TIME: Final[JsonObject] = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}


def _foxglove_vector3(description: str) -> JsonObject:
    return {
        "title": "foxglove.Vector3",
        "description": description,
        "type": "object",
        "properties": {
            "x": {"type": "number", "description": "x coordinate length"},
            "y": {"type": "number", "description": "y coordinate length"},
            "z": {"type": "number", "description": "z coordinate length"},
        },
        "required": ["x", "y", "z"],
    }


def _foxglove_quaternion(description: str) -> JsonObject:
    return {
        "title": "foxglove.Quaternion",
        "description": description,
        "type": "object",
        "properties": {
            "x": {"type": "number", "description": "x value"},
            "y": {"type": "number", "description": "y value"},
            "z": {"type": "number", "description": "z value"},
            "w": {"type": "number", "description": "w value"},
        },
        "required": ["x", "y", "z", "w"],
    }


FOXGLOVE_POSE_IN_FRAME: Final[JsonObject] = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "$comment": "Generated by https://github.com/foxglove/foxglove-sdk",
    "type": "object",
    "properties": {
        "timestamp": {**_FOXGLOVE_TIME, "description": "Timestamp of pose"},
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "pose": {
            "title": "foxglove.Pose",
            "description": "Pose in 3D space",
            "type": "object",
            "properties": {
                "position": _foxglove_vector3("Point denoting position in 3D space"),
                "orientation": _foxglove_quaternion("Quaternion denoting orientation in 3D space"),
            },
            "required": ["position", "orientation"],
        },
    },
    "required": ["timestamp", "frame_id", "pose"],
}

FOXGLOVE_POSES_IN_FRAME: Final[JsonObject] = {
    "title": "foxglove.PosesInFrame",
    "description": "An array of timestamped poses for an object or reference frame in 3D space",
    "$comment": "Generated by https://github.com/foxglove/foxglove-sdk",
    "type": "object",
    "properties": {
        "timestamp": {**_FOXGLOVE_TIME, "description": "Timestamp of pose"},
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "poses": {
            "type": "array",
            "items": FOXGLOVE_POSE_IN_FRAME["properties"]["pose"],
            "description": "Poses in 3D space",
        },
    },
    "required": ["timestamp", "frame_id", "poses"],
}

FOXGLOVE_FRAME_TRANSFORM: Final[JsonObject] = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "$comment": "Generated by https://github.com/foxglove/foxglove-sdk",
    "type": "object",
    "properties": {
        "timestamp": {**_FOXGLOVE_TIME, "description": "Timestamp of transform"},
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": _foxglove_vector3(
            "Translation component of the transform, representing the position of the child "
            "frame's origin in the parent frame."),
        "rotation": _foxglove_quaternion(
            "Rotation component of the transform, representing the orientation of the child "
            "frame in the parent frame"),
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

FOXGLOVE_LOG: Final[JsonObject] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "$comment": "Generated by https://github.com/foxglove/foxglove-sdk",
    "type": "object",
    "properties": {
        "timestamp": {**_FOXGLOVE_TIME, "description": "Timestamp of log message"},
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0, "description": "Unknown log level"},
                {"title": "DEBUG", "const": 1, "description": "Debug log level"},
                {"title": "INFO", "const": 2, "description": "Info log level"},
                {"title": "WARNING", "const": 3, "description": "Warning log level"},
                {"title": "ERROR", "const": 4, "description": "Error log level"},
                {"title": "FATAL", "const": 5, "description": "Fatal log level"},
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

# --- The project's own schemas -------------------------------------------------------------

TRACKER_STEP_SCHEMA: Final = _object(
    {
        "t_s": _described(_NUMBER, "time since tracking started (monotonic clock), s"),
        "dt_s": _described(_NUMBER, "measured step, s"),
        "pose": _POSE2D,
        "pose_measured_monotonic_s": _described(_NUMBER, "when the pose was measured, monotonic s"),
        "desired": _POSE2D,
        "v_d_mps": _NUMBER,
        "w_d_radps": _NUMBER,
        "e_D_m": _described(_NUMBER, "longitudinal error of (3)"),
        "e_L_m": _described(_NUMBER, "lateral error of (3)"),
        "e_theta_rad": _described(_NUMBER, "heading error of (3)"),
        "v_s_mps": _described(_NULLABLE_NUMBER, "neuron state v_s of (16)/(29)"),
        "beta_rad": _described(_NULLABLE_NUMBER, "neuron state beta of (30)"),
        "v_c_raw_mps": _described(_NUMBER, "controller output before the limits"),
        "w_c_raw_radps": _described(_NUMBER, "controller output before the limits"),
        "v_c_mps": _described(_NUMBER, "command after the limits"),
        "w_c_radps": _described(_NUMBER, "command after the limits"),
        "limited_by": {"type": "array", "items": _STRING, "description": "limits that acted"},
        "wheels": _WHEEL_SPEEDS,
        "finished": {"type": "boolean"},
        "controller": _STRING,
        "path_cross_track_m": _described(_NULLABLE_NUMBER, "signed distance to the path itself, right positive"),
        "corner_outside_m": _described(_NULLABLE_NUMBER, "distance outside the turn while near a corner"),
    },
    title="neurotrack.TrackerStep",
    description="One control step, in the paper's symbols (service.tracking.telemetry.TrackerStep)",
)

WHEEL_FEEDBACK_SCHEMA: Final = _object(
    {
        "measured_monotonic_s": _NUMBER,
        "speeds": _WHEEL_SPEEDS,
        "left_pos_rad": _NULLABLE_NUMBER,
        "right_pos_rad": _NULLABLE_NUMBER,
    },
    title="neurotrack.WheelFeedback",
    description="Measured wheel speeds and positions (service.tracking.types.WheelFeedback)",
)

WHEEL_COMMAND_SCHEMA: Final = _object(
    {
        "t_monotonic_s": _NUMBER,
        "state": _described(_STRING, "the daemon's state when the command was sent"),
        "v_mps": _NUMBER,
        "w_radps": _NUMBER,
        "left_radps": _described(_NUMBER, "wheel speed (25)-(26) of the command"),
        "right_radps": _described(_NUMBER, "wheel speed (25)-(26) of the command"),
    },
    title="neurotrack.WheelCommand",
    description="Every command sent to the actuator (tracking, ramping down, the final zero)",
    closed=False,
)

STATE_SCHEMA: Final = _object(
    {"t_monotonic_s": _NUMBER, "from_state": _STRING, "to_state": _STRING, "reason": _STRING},
    title="neurotrack.StateTransition",
    description="A transition of the daemon's state machine",
)

FAILSAFE_SCHEMA: Final = _object(
    {"t_monotonic_s": _NUMBER, "cause": _STRING, "state": _STRING},
    title="neurotrack.Failsafe",
    description="A failsafe event: why, and the state the daemon went to",
)

RECORDER_STATS_SCHEMA: Final = _object(
    {
        "t_monotonic_s": _NUMBER,
        "run_id": _described(_STRING, "the run these counters belong to (same in every rotated file)"),
        "file_index": _COUNT,
        "messages_written": _described(_COUNT, "messages written in this run so far, every file"),
        "messages_dropped": _described(_COUNT, "messages dropped so far (queue full, recording stopped)"),
        "messages_rejected": _described(_COUNT, "messages refused so far (unknown topic, not JSON)"),
        "bytes_written": _described(_COUNT, "bytes in this run's files so far"),
        "queue_depth": _COUNT,
    },
    title="neurotrack.RecorderStats",
)

SUMMARY_SCHEMA: Final[JsonObject] = {
    "type": "object",
    "title": "neurotrack.Summary",
    "description": "The end-of-run summary: the tracking metrics (service.tracking.metrics) and what the "
                   "writer adds (scenario name, how the run ended, failsafes, counters)",
    "properties": {"t_monotonic_s": _described(_NUMBER, "when the summary was made, monotonic s")},
    "additionalProperties": True,
}

RAW_TRAFFIC_SCHEMA: Final = _object(
    {"t_monotonic_s": _described(_NUMBER, "when the frame was sent or received, monotonic s")},
    title="neurotrack.RawTraffic",
    description="A raw frame or message as a driver saw it; fields beyond the common ones are free",
    closed=False,
)
RAW_TRAFFIC_SCHEMA["properties"].update({
    # CAN (drivers.odrive): one python-can frame
    "arbitration_id": _COUNT,
    "dlc": _COUNT,
    "data_hex": _described(_STRING, "payload bytes as lowercase hex"),
    "is_error_frame": {"type": "boolean"},
    "is_remote_frame": {"type": "boolean"},
    "is_extended_id": {"type": "boolean"},
    "node_id": _described(_COUNT, "ODrive node id (arbitration_id >> 5)"),
    "name": _described(_STRING, "the DBC message name, when decoded"),
    "signals": {"type": "object", "description": "the decoded DBC signals"},
    # MAVLink (drivers.mavlink): one pymavlink message
    "msg_type": _described(_STRING, "MAVLink message name, e.g. HEARTBEAT"),
    "msg_id": _COUNT,
    "sysid": _COUNT,
    "compid": _COUNT,
    "seq": _COUNT,
    "fields": {"type": "object", "description": "the message's fields (NaN as null)"},
})


#: Raw traffic is recorded a batch at a time: one message holds the frames (or MAVLink messages) that
#: came within one look of the writer thread (some 0.2 s), each in the layout of
#: :data:`RAW_TRAFFIC_SCHEMA`, in the order they were seen. A message per frame cost the daemon an
#: MCAP record and a JSON encoding each, some 400 a second on CAN. Logs written before hold one
#: record per message; :func:`raw_records` reads both.
RAW_TRAFFIC_BATCH_SCHEMA: Final = _object(
    {
        "t_monotonic_s": _described(_NUMBER, "when the first frame of the batch was sent or received, monotonic s"),
        "count": _described(_COUNT, "how many frames the batch holds"),
        "frames": {"type": "array", "items": RAW_TRAFFIC_SCHEMA,
                   "description": "the frames or messages, in the order the driver saw them"},
    },
    title="neurotrack.RawTrafficBatch",
    description="Raw frames or messages as a driver saw them, a batch at a time",
)

#: The raw-traffic topics, recorded a batch at a time.
RAW_TOPICS: Final = frozenset({TOPIC_CAN_RX, TOPIC_CAN_TX, TOPIC_MAVLINK_RX, TOPIC_MAVLINK_TX})


def _raw(topic: str, what: str) -> ChannelSpec:
    return ChannelSpec(topic, "neurotrack.RawTrafficBatch", RAW_TRAFFIC_BATCH_SCHEMA, what)


CHANNELS: Final[Mapping[str, ChannelSpec]] = {
    spec.topic: spec
    for spec in (
        ChannelSpec(TOPIC_STEP, "neurotrack.TrackerStep", TRACKER_STEP_SCHEMA, "one record per control step"),
        ChannelSpec(TOPIC_POSE, "foxglove.PoseInFrame", FOXGLOVE_POSE_IN_FRAME, "measured pose, local_ned"),
        ChannelSpec(TOPIC_DESIRED_POSE, "foxglove.PoseInFrame", FOXGLOVE_POSE_IN_FRAME,
                    "desired posture P_d, local_ned"),
        ChannelSpec(TOPIC_TF, "foxglove.FrameTransform", FOXGLOVE_FRAME_TRANSFORM,
                    "map -> local_ned (fixed) and local_ned -> base_link (the pose)"),
        ChannelSpec(TOPIC_WHEEL_FEEDBACK, "neurotrack.WheelFeedback", WHEEL_FEEDBACK_SCHEMA,
                    "measured wheel speeds and positions"),
        ChannelSpec(TOPIC_WHEEL_COMMAND, "neurotrack.WheelCommand", WHEEL_COMMAND_SCHEMA,
                    "every command sent to the wheels"),
        ChannelSpec(TOPIC_STATE, "neurotrack.StateTransition", STATE_SCHEMA, "state machine transitions"),
        ChannelSpec(TOPIC_FAILSAFE, "neurotrack.Failsafe", FAILSAFE_SCHEMA, "failsafe events"),
        ChannelSpec(TOPIC_LOG, "foxglove.Log", FOXGLOVE_LOG, "the daemon's log lines"),
        _raw(TOPIC_CAN_RX, "CAN frames received"),
        _raw(TOPIC_CAN_TX, "CAN frames sent"),
        _raw(TOPIC_MAVLINK_RX, "MAVLink messages received"),
        _raw(TOPIC_MAVLINK_TX, "MAVLink messages sent"),
        ChannelSpec(TOPIC_RECORDER_STATS, "neurotrack.RecorderStats", RECORDER_STATS_SCHEMA,
                    "recorder counters, at least once a second and at the end of each file"),
        ChannelSpec(TOPIC_SUMMARY, "neurotrack.Summary", SUMMARY_SCHEMA, "end-of-run summary"),
        ChannelSpec(TOPIC_PLANNED_PATH, "foxglove.PosesInFrame", FOXGLOVE_POSES_IN_FRAME,
                    "the planned path (waypoints, or the curve sampled), local_ned"),
    )
}


class MessageDecodeError(ValueError):
    """A recorded message does not have the fields its channel's schema requires."""


# --- Values to messages --------------------------------------------------------------------

def foxglove_time(time_ns: int) -> JsonObject:
    """A Foxglove ``time`` object ``{"sec", "nsec"}`` from nanoseconds since the epoch."""
    sec, nsec = divmod(time_ns, 1_000_000_000)
    return {"sec": max(sec, 0), "nsec": nsec if sec >= 0 else 0}


def _yaw_quaternion(theta_rad: float) -> JsonObject:
    half = 0.5 * theta_rad
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def _pose2d(pose: Pose2D) -> JsonObject:
    return {"x_m": pose.x_m, "y_m": pose.y_m, "theta_rad": pose.theta_rad}


def _wheel_speeds(wheels: WheelSpeeds) -> JsonObject:
    return {"left_radps": wheels.left_radps, "right_radps": wheels.right_radps}


def step_message(step: TrackerStep) -> JsonObject:
    """The ``/tracker/step`` message of a step: every field, nested records as objects."""
    return {
        "t_s": step.t_s,
        "dt_s": step.dt_s,
        "pose": _pose2d(step.pose),
        "pose_measured_monotonic_s": step.pose_measured_monotonic_s,
        "desired": _pose2d(step.desired),
        "v_d_mps": step.v_d_mps,
        "w_d_radps": step.w_d_radps,
        "e_D_m": step.e_D_m,
        "e_L_m": step.e_L_m,
        "e_theta_rad": step.e_theta_rad,
        "v_s_mps": step.v_s_mps,
        "beta_rad": step.beta_rad,
        "v_c_raw_mps": step.v_c_raw_mps,
        "w_c_raw_radps": step.w_c_raw_radps,
        "v_c_mps": step.v_c_mps,
        "w_c_radps": step.w_c_radps,
        "limited_by": list(step.limited_by),
        "wheels": _wheel_speeds(step.wheels),
        "finished": step.finished,
        "controller": step.controller,
        "path_cross_track_m": step.path_cross_track_m,
        "corner_outside_m": step.corner_outside_m,
    }


def pose_in_frame_message(pose: Pose2D, time_ns: int) -> JsonObject:
    """A ``foxglove.PoseInFrame`` in ``local_ned``: yaw is a rotation about NED's z (down)."""
    return {
        "timestamp": foxglove_time(time_ns),
        "frame_id": FRAME_LOCAL_NED,
        "pose": {
            "position": {"x": pose.x_m, "y": pose.y_m, "z": 0.0},
            "orientation": _yaw_quaternion(pose.theta_rad),
        },
    }


def base_link_transform_message(pose: Pose2D, time_ns: int) -> JsonObject:
    """``local_ned -> base_link``: the rover body at the measured pose."""
    return {
        "timestamp": foxglove_time(time_ns),
        "parent_frame_id": FRAME_LOCAL_NED,
        "child_frame_id": FRAME_BASE_LINK,
        "translation": {"x": pose.x_m, "y": pose.y_m, "z": 0.0},
        "rotation": _yaw_quaternion(pose.theta_rad),
    }


_HALF_SQRT2: Final = math.sqrt(0.5)


def map_transform_message(time_ns: int) -> JsonObject:
    """``map (ENU) -> local_ned``: the fixed rotation by pi about the axis (1, 1, 0)/sqrt(2),
    which takes east-north-up to north-east-down."""
    return {
        "timestamp": foxglove_time(time_ns),
        "parent_frame_id": FRAME_MAP,
        "child_frame_id": FRAME_LOCAL_NED,
        "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
        "rotation": {"x": _HALF_SQRT2, "y": _HALF_SQRT2, "z": 0.0, "w": 0.0},
    }


#: At most this many points describe a curve on ``/path/planned``.
PLANNED_PATH_MAX_POINTS: Final = 2000
#: An endless trajectory is drawn for this long (its reference time, s).
ENDLESS_TRAJECTORY_SHOWN_S: Final = 120.0


def planned_path_points(reference: Reference) -> list[tuple[float, float]]:
    """The path the rover is asked to follow, as (x north, y east) points in ``local_ned``:
    a waypoint path's waypoints; a trajectory's curve sampled over its duration (an endless one
    over its first :data:`ENDLESS_TRAJECTORY_SHOWN_S`)."""
    if isinstance(reference, WaypointPath):
        return list(reference.points)
    if isinstance(reference, Trajectory):
        duration_s = reference.warp.duration_s or ENDLESS_TRAJECTORY_SHOWN_S
        u_end = reference.warp.u(duration_s)
        n = PLANNED_PATH_MAX_POINTS
        return [reference.curve.position(u_end * i / (n - 1)) for i in range(n)]
    robot = Pose2D(0.0, 0.0, 0.0)
    n = PLANNED_PATH_MAX_POINTS
    return [(p.x_m, p.y_m) for p in (reference.sample(ENDLESS_TRAJECTORY_SHOWN_S * i / (n - 1), robot).pose
                                     for i in range(n))]


def planned_path_message(points: Sequence[tuple[float, float]], time_ns: int) -> JsonObject:
    """``/path/planned``: the points as a ``foxglove.PosesInFrame`` in ``local_ned``, each pose
    facing the next point (Foxglove's 3D panel draws it as a line)."""
    poses = []
    for i, (x, y) in enumerate(points):
        (ax, ay), (bx, by) = (points[i - 1], (x, y)) if i == len(points) - 1 and i > 0 else \
            ((x, y), points[min(i + 1, len(points) - 1)])
        heading = math.atan2(by - ay, bx - ax) if (ax, ay) != (bx, by) else 0.0
        poses.append({"position": {"x": x, "y": y, "z": 0.0}, "orientation": _yaw_quaternion(heading)})
    return {"timestamp": foxglove_time(time_ns), "frame_id": FRAME_LOCAL_NED, "poses": poses}


def planned_path_from_message(message: Mapping[str, Any]) -> list[tuple[float, float]]:
    """The (x, y) points of a ``/path/planned`` message."""
    poses = _field(message, "poses", TOPIC_PLANNED_PATH)
    if not isinstance(poses, list):
        raise MessageDecodeError(f"{TOPIC_PLANNED_PATH}: poses is not a list")
    try:
        return [(float(p["position"]["x"]), float(p["position"]["y"])) for p in poses]
    except (KeyError, TypeError) as exc:
        raise MessageDecodeError(f"{TOPIC_PLANNED_PATH}: a pose without position x, y ({exc})") from exc


def step_messages(step: TrackerStep, time_ns: int) -> list[tuple[str, JsonObject]]:
    """Every message a step writes: ``/tracker/step``, ``/pose``, ``/desired_pose``, ``/tf``."""
    return [
        (TOPIC_STEP, step_message(step)),
        (TOPIC_POSE, pose_in_frame_message(step.pose, time_ns)),
        (TOPIC_DESIRED_POSE, pose_in_frame_message(step.desired, time_ns)),
        (TOPIC_TF, base_link_transform_message(step.pose, time_ns)),
    ]


def raw_batch_message(records: Sequence[Mapping[str, Any]]) -> JsonObject:
    """One raw-traffic message holding ``records`` (at least one), each a driver's tap record."""
    return {"t_monotonic_s": records[0]["t_monotonic_s"], "count": len(records), "frames": list(records)}


def raw_records(message: Mapping[str, Any], topic: str = "raw traffic") -> list[JsonObject]:
    """The frames of a raw-traffic message, in order: a batch's ``frames``, or, from a log written
    before batches, the message itself. :class:`MessageDecodeError` names what is wrong."""
    if "frames" not in message:
        _float(message, "t_monotonic_s", topic)
        return [dict(message)]
    frames = message["frames"]
    if not isinstance(frames, list) or not all(isinstance(frame, dict) for frame in frames):
        raise MessageDecodeError(f"{topic}: field 'frames' is not a list of records")
    for i, frame in enumerate(frames):
        _float(frame, "t_monotonic_s", f"{topic}.frames[{i}]")
    return frames


# The three messages a step adds for Foxglove's 3D view, written straight to JSON text: the same
# messages as pose_in_frame_message and base_link_transform_message through encode(), at a third of
# the cost (the recorder writes them a hundred times a second).
_POSE_IN_FRAME_JSON: Final = (
    '{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"' + FRAME_LOCAL_NED + '","pose":{"position":'
    '{"x":%s,"y":%s,"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":%s,"w":%s}}}')
_BASE_LINK_TRANSFORM_JSON: Final = (
    '{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"' + FRAME_LOCAL_NED + '","child_frame_id":"'
    + FRAME_BASE_LINK + '","translation":{"x":%s,"y":%s,"z":0.0},"rotation":{"x":0.0,"y":0.0,"z":%s,"w":%s}}')


def _finite_pose(pose: Pose2D) -> tuple[str, str, str, str]:
    """x, y and the yaw quaternion's z, w of ``pose`` as JSON numbers (``repr``, as :func:`encode`
    writes a float: made once for the two messages that share them); ``ValueError`` (as
    :func:`encode`) if not finite."""
    x, y, theta = float(pose.x_m), float(pose.y_m), float(pose.theta_rad)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
        raise ValueError(f"Out of range float values are not JSON compliant: {pose}")
    half = 0.5 * theta
    return repr(x), repr(y), repr(math.sin(half)), repr(math.cos(half))


def encoded_step_messages(step: TrackerStep, time_ns: int) -> list[tuple[str, bytes]]:
    """:func:`step_messages`, each message encoded as :func:`encode` would (``ValueError`` for a value
    that is not finite)."""
    stamp = foxglove_time(time_ns)
    sec, nsec = stamp["sec"], stamp["nsec"]
    pose = _finite_pose(step.pose)
    return [
        (TOPIC_STEP, encode(step_message(step))),
        (TOPIC_POSE, (_POSE_IN_FRAME_JSON % (sec, nsec, *pose)).encode()),
        (TOPIC_DESIRED_POSE, (_POSE_IN_FRAME_JSON % (sec, nsec, *_finite_pose(step.desired))).encode()),
        (TOPIC_TF, (_BASE_LINK_TRANSFORM_JSON % (sec, nsec, *pose)).encode()),
    ]


def feedback_message(feedback: WheelFeedback) -> JsonObject:
    return {
        "measured_monotonic_s": feedback.measured_monotonic_s,
        "speeds": _wheel_speeds(feedback.speeds),
        "left_pos_rad": feedback.left_pos_rad,
        "right_pos_rad": feedback.right_pos_rad,
    }


def state_message(t_monotonic_s: float, from_state: str, to_state: str, reason: str) -> JsonObject:
    return {"t_monotonic_s": t_monotonic_s, "from_state": from_state, "to_state": to_state, "reason": reason}


def failsafe_message(t_monotonic_s: float, cause: str, state: str) -> JsonObject:
    return {"t_monotonic_s": t_monotonic_s, "cause": cause, "state": state}


def summary_message(metrics: Mapping[str, Any], t_monotonic_s: float | None = None) -> JsonObject:
    """The ``/summary`` message: the metrics, and when they were made if given."""
    message: JsonObject = dict(metrics)
    if t_monotonic_s is not None:
        message["t_monotonic_s"] = t_monotonic_s
    return message


#: Python logging levels to ``foxglove.LogLevel``.
def foxglove_log_level(levelno: int) -> int:
    if levelno >= 50:
        return 5
    if levelno >= 40:
        return 4
    if levelno >= 30:
        return 3
    if levelno >= 20:
        return 2
    if levelno > 0:
        return 1
    return 0


def log_message(time_ns: int, levelno: int, message: str, name: str, file: str, line: int) -> JsonObject:
    return {
        "timestamp": foxglove_time(time_ns),
        "level": foxglove_log_level(levelno),
        "message": message,
        "name": name,
        "file": file,
        "line": max(int(line), 0),
    }


#: One encoder for every message (``json.dumps`` with options builds a new one per call).
_ENCODER: Final = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def encode(message: Mapping[str, Any]) -> bytes:
    """Compact JSON; NaN and infinity are refused (``ValueError``): they are not JSON."""
    return _ENCODER.encode(message).encode()


# --- Messages back to values ---------------------------------------------------------------

def _field(message: Mapping[str, Any], name: str, where: str) -> Any:
    try:
        return message[name]
    except (KeyError, TypeError):
        raise MessageDecodeError(f"{where}: missing field {name!r}") from None


def _float(message: Mapping[str, Any], name: str, where: str) -> float:
    value = _field(message, name, where)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MessageDecodeError(f"{where}: field {name!r} is {value!r}, not a number")
    return float(value)


def _optional_float(message: Mapping[str, Any], name: str, where: str) -> float | None:
    if _field(message, name, where) is None:
        return None
    return _float(message, name, where)


def _pose2d_from(message: Mapping[str, Any], name: str, where: str) -> Pose2D:
    inner = _field(message, name, where)
    w = f"{where}.{name}"
    return Pose2D(_float(inner, "x_m", w), _float(inner, "y_m", w), _float(inner, "theta_rad", w))


def _wheels_from(message: Mapping[str, Any], name: str, where: str) -> WheelSpeeds:
    inner = _field(message, name, where)
    w = f"{where}.{name}"
    return WheelSpeeds(_float(inner, "left_radps", w), _float(inner, "right_radps", w))


def step_from_message(message: Mapping[str, Any]) -> TrackerStep:
    """The :class:`TrackerStep` of a ``/tracker/step`` message; :class:`MessageDecodeError`
    names the field that is missing or of the wrong type."""
    where = TOPIC_STEP
    limited_by = _field(message, "limited_by", where)
    if not isinstance(limited_by, list) or not all(isinstance(item, str) for item in limited_by):
        raise MessageDecodeError(f"{where}: field 'limited_by' is {limited_by!r}, not a list of strings")
    finished = _field(message, "finished", where)
    controller = _field(message, "controller", where)
    if not isinstance(finished, bool) or not isinstance(controller, str):
        raise MessageDecodeError(f"{where}: fields 'finished'/'controller' are {finished!r}/{controller!r}")
    return TrackerStep(
        t_s=_float(message, "t_s", where),
        dt_s=_float(message, "dt_s", where),
        pose=_pose2d_from(message, "pose", where),
        pose_measured_monotonic_s=_float(message, "pose_measured_monotonic_s", where),
        desired=_pose2d_from(message, "desired", where),
        v_d_mps=_float(message, "v_d_mps", where),
        w_d_radps=_float(message, "w_d_radps", where),
        e_D_m=_float(message, "e_D_m", where),
        e_L_m=_float(message, "e_L_m", where),
        e_theta_rad=_float(message, "e_theta_rad", where),
        v_s_mps=_optional_float(message, "v_s_mps", where),
        beta_rad=_optional_float(message, "beta_rad", where),
        v_c_raw_mps=_float(message, "v_c_raw_mps", where),
        w_c_raw_radps=_float(message, "w_c_raw_radps", where),
        v_c_mps=_float(message, "v_c_mps", where),
        w_c_radps=_float(message, "w_c_radps", where),
        limited_by=tuple(limited_by),
        wheels=_wheels_from(message, "wheels", where),
        finished=finished,
        controller=controller,
        # Absent from logs written before these were recorded.
        path_cross_track_m=_optional_float(message, "path_cross_track_m", where) if "path_cross_track_m" in message
        else None,
        corner_outside_m=_optional_float(message, "corner_outside_m", where) if "corner_outside_m" in message
        else None,
    )


def feedback_from_message(message: Mapping[str, Any]) -> WheelFeedback:
    where = TOPIC_WHEEL_FEEDBACK
    return WheelFeedback(
        speeds=_wheels_from(message, "speeds", where),
        left_pos_rad=_optional_float(message, "left_pos_rad", where),
        right_pos_rad=_optional_float(message, "right_pos_rad", where),
        measured_monotonic_s=_float(message, "measured_monotonic_s", where),
    )
