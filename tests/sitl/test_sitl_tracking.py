"""The daemon against real ArduPilot Rover SITL: a mission flown in GUIDED, the same mission in
ArduPilot's own AUTO for comparison (both measured here), a pilot takeover, an autopilot restart.

Every test uploads its mission with the MAVLink mission protocol from the test itself and prints
the figures it measured: cross-track error against the mission's polyline (RMS, max), the
largest overshoot past the corner, the rest distance from the last waypoint and the time to
complete. They assert behaviour (the run ends, where, and how); the figures are for reading.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from service.cli import run_daemon
from service.config import CONFIG_DIR, DaemonConfig, parse_model, read_yaml
from service.runtime import RunSummary
from service.tracking.geometry import PathTracker, Polyline
from sim.mavlink_vehicle import offset_location_e7
from tests.daemon_harness import merge
from tests.sitl.conftest import Sitl, start_sitl

#: One 90-degree corner, 25 m, local NED about the vehicle's start (north, east).
Mission = list[tuple[float, float]]
MISSION_NE: Mission = [(15.0, 0.0), (15.0, 10.0)]
CRUISE_MPS = 1.0
MODE_MANUAL, MODE_HOLD, MODE_AUTO, MODE_GUIDED = 0, 4, 10, 15
_results: dict[str, dict[str, float]] = {}


@dataclass
class Track:
    """What the observer saw: poses (t, north, east, speed) and mode changes (t, mode)."""

    poses: list[tuple[float, float, float, float]] = field(default_factory=list)
    modes: list[tuple[float, int]] = field(default_factory=list)
    reached: set[int] = field(default_factory=set)


class Watcher(threading.Thread):
    """Reads the observer link in a thread while the daemon runs on the test's event loop."""

    def __init__(self, link: Any) -> None:
        super().__init__(daemon=True)
        self.link = link
        self.track = Track()
        self.stop_event = threading.Event()
        self.lock = threading.Lock()
        self.disconnects = 0

    def run(self) -> None:
        while not self.stop_event.is_set():
            try:
                with self.lock:
                    msg = self.link.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT", "MISSION_ITEM_REACHED"],
                                               blocking=True, timeout=0.2)
            except OSError:  # the autopilot restarted: pymavlink reconnects (autoreconnect) and re-raises
                self.disconnects += 1
                time.sleep(0.2)
                continue
            if msg is None:
                continue
            now = time.monotonic()
            kind = msg.get_type()
            if kind == "LOCAL_POSITION_NED":
                self.track.poses.append((now, msg.x, msg.y, math.hypot(msg.vx, msg.vy)))
            elif kind == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER:
                if not self.track.modes or self.track.modes[-1][1] != msg.custom_mode:
                    self.track.modes.append((now, msg.custom_mode))
            elif kind == "MISSION_ITEM_REACHED":
                self.track.reached.add(msg.seq)

    def finish(self) -> Track:
        self.stop_event.set()
        self.join(timeout=2.0)
        return self.track


def request_streams(link: Any) -> None:
    for message_id in (mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                       mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        link.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, message_id, 50_000,
                                   0, 0, 0, 0, 0)


def upload_mission(link: Any, north_east_m: list[tuple[float, float]]) -> None:
    """The MAVLink mission protocol: MISSION_COUNT, answer each MISSION_REQUEST(_INT) with a
    MISSION_ITEM_INT, until MISSION_ACK. Item 0 is home (ArduPilot keeps its own)."""
    position = link.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=10.0)
    assert position is not None, "no GLOBAL_POSITION_INT from the autopilot"
    lat0, lon0 = position.lat, position.lon
    items = [(lat0, lon0)] + [offset_location_e7(lat0, lon0, n, e) for n, e in north_east_m]
    link.mav.mission_count_send(1, 1, len(items), mavutil.mavlink.MAV_MISSION_TYPE_MISSION)
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        msg = link.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True,
                              timeout=1.0)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            assert msg.type == mavutil.mavlink.MAV_MISSION_ACCEPTED, f"mission refused: {msg}"
            return
        lat, lon = items[msg.seq]
        link.mav.mission_item_int_send(
            1, 1, msg.seq, mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavutil.mavlink.MAV_CMD_NAV_WAYPOINT,
            0, 1, 0, 0, 0, 0, lat, lon, 0.0, mavutil.mavlink.MAV_MISSION_TYPE_MISSION)
    raise AssertionError("mission upload: no MISSION_ACK")


def command(link: Any, cmd: int, *params: float) -> None:
    padded = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    for _ in range(10):
        link.mav.command_long_send(1, 1, cmd, 0, *padded)
        ack = link.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        if ack is not None and ack.command == cmd and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED:
            return
        time.sleep(0.5)
    raise AssertionError(f"command {cmd} not accepted")


def set_param(link: Any, name: str, value: float) -> None:
    for _ in range(10):
        link.mav.param_set_send(1, 1, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        echo = link.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
        if echo is not None and echo.param_id == name and abs(echo.param_value - value) < 1e-4:
            return
    raise AssertionError(f"parameter {name} not set")


def path_figures(track: Track, start_ne: tuple[float, float], t_start: float, t_end: float,
                 mission: Mission = MISSION_NE) -> dict[str, float]:
    """Cross-track RMS/max against the mission's polyline, corner overshoot, rest distance, time."""
    polyline = Polyline([start_ne, *mission])
    follower = PathTracker(polyline)
    errors, overshoot, sign, sign_changes = [], 0.0, 0, 0
    for t, north, east, _ in track.poses:
        if t_start <= t <= t_end:
            projection = follower.project(north, east)
            errors.append(projection.distance_m)
            corner = follower.corner_overshoot_m(projection)
            if corner is not None:
                overshoot = max(overshoot, corner[1])
                now = 1 if projection.distance_m > 0.01 else -1 if projection.distance_m < -0.01 else 0
                if now != 0:
                    sign_changes += int(sign != 0 and now != sign)
                    sign = now
    assert errors, "no poses while tracking"
    # Where it rests: the end of the second at rest that ends the window.
    last = [p for p in track.poses if p[0] <= t_end + 1.0][-1]
    goal = mission[-1]
    return {"cross_track_rms_m": math.sqrt(sum(e * e for e in errors) / len(errors)),
            "cross_track_max_m": max(abs(e) for e in errors), "corner_overshoot_m": overshoot,
            "corner_sign_changes": float(sign_changes),
            "rest_distance_m": math.hypot(goal[0] - last[1], goal[1] - last[2]),
            "time_to_complete_s": t_end - t_start}


def print_figures(name: str, figures: dict[str, float]) -> None:
    _results[name] = figures
    print(f"\n{name}: " + ", ".join(f"{key} {value:.3f}" for key, value in figures.items()))
    if "guided" in _results and "auto" in _results:
        g, a = _results["guided"], _results["auto"]
        print("GUIDED (neurotrack) vs AUTO (ArduPilot), same mission, skid-steer SITL: "
              + ", ".join(f"{key} {g[key]:.3f} / {a[key]:.3f}" for key in g))


def guided_config(sitl: Sitl, **overrides: Any) -> DaemonConfig:
    base = read_yaml(CONFIG_DIR / "ardupilot-guided.yaml")
    data = merge(base, {"mavlink": {"endpoint": sitl.daemon_endpoint, "set_guided_and_arm": True},
                        "recorder": {"enabled": False}, "failsafe": {"startup_timeout_s": 60}})
    return parse_model(DaemonConfig, merge(data, overrides), "sitl test config")


def at_start(link: Any) -> tuple[float, float]:
    position = link.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=10.0)
    assert position is not None
    return position.x, position.y


def run_guided(sitl: Sitl, config: DaemonConfig, during: Any = None,
               mission: Mission = MISSION_NE) -> tuple[RunSummary, Track, float, float, tuple[float, float]]:
    link = sitl.observer()
    request_streams(link)
    upload_mission(link, mission)
    start_ne = at_start(link)
    watcher = Watcher(link)
    watcher.start()

    async def daemon() -> RunSummary:
        task = asyncio.create_task(run_daemon(config, CONFIG_DIR, "sitl", "sitl test config"))
        if during is not None:
            await during(watcher)
        return await asyncio.wait_for(task, 180.0)

    t0 = time.monotonic()
    try:
        summary = asyncio.run(daemon())
        t1 = time.monotonic()
        time.sleep(1.5)  # the HOLD heartbeat and the last poses
    finally:
        track = watcher.finish()
        link.close()
    return summary, track, t0, t1, start_ne


def tracking_window(track: Track, t0: float, rest_s: float = 1.0, mission: Mission = MISSION_NE) -> tuple[float, float]:
    """From the first movement to the first moment, within 3 m of the last waypoint, after which
    the rover stays below 0.08 m/s for ``rest_s`` (the same rule for GUIDED and for AUTO)."""
    poses = [p for p in track.poses if p[0] >= t0]
    moving = [t for t, _, _, speed in poses if speed > 0.1]
    assert moving, "the rover never moved"
    goal = mission[-1]
    for i, (t, north, east, _) in enumerate(poses):
        if t < moving[0] or math.hypot(goal[0] - north, goal[1] - east) > 3.0:
            continue
        after = [p for p in poses[i:] if p[0] <= t + rest_s]
        if after[-1][0] >= t + rest_s - 0.1 and all(p[3] < 0.08 for p in after):
            return moving[0], t
    raise AssertionError("the rover never came to rest near the last waypoint")


def test_a_mission_flown_to_the_end_in_guided(sitl: Sitl) -> None:
    summary, track, t0, _, start_ne = run_guided(sitl, guided_config(sitl))
    assert summary.exit_code == 0, (summary.ended_by, summary.failsafes)
    assert "at rest" in summary.ended_by
    assert summary.metrics is not None
    begin, end = tracking_window(track, t0)
    figures = path_figures(track, start_ne, begin, end)
    print_figures("guided", figures)
    print("daemon summary: " + ", ".join(f"{k} {v}" for k, v in summary.metrics.items()))
    # At rest within the goal tolerance, measured by the observer, not the daemon.
    assert figures["rest_distance_m"] < guided_config(sitl).control.goal_tolerance_m + 0.05
    # HOLD came after the rover was at rest, not before.
    holds = [t for t, mode in track.modes if mode == MODE_HOLD and t > t0]
    assert holds, track.modes
    moving_after_hold = [speed for t, _, _, speed in track.poses if t >= holds[0]]
    assert all(speed < 0.1 for speed in moving_after_hold), moving_after_hold[:10]


def came_to_rest_past_the_corner(track: Track, rest_s: float = 2.0, mission: Mission = MISSION_NE) -> bool:
    """The rover has reached every corner's waypoint, then moved on, and stayed at rest ``rest_s``
    near the last waypoint (not pivoting at a corner)."""
    if not set(range(1, len(mission))) <= track.reached or not track.poses:
        return False
    now, north, east, _ = track.poses[-1]
    if math.hypot(mission[-1][0] - north, mission[-1][1] - east) > 3.0:
        return False
    recent = [speed for t, _, _, speed in track.poses if t >= now - rest_s]
    moved = any(speed > 0.3 for t, _, _, speed in track.poses if t < now - rest_s)
    # (AUTO holds its last waypoint by creeping at a few cm/s: below 0.08 m/s counts as at rest.)
    return moved and bool(recent) and max(recent) < 0.08 and track.poses[0][0] < now - 3 * rest_s


def fly_auto(sitl: Sitl, name: str, mission: Mission = MISSION_NE) -> dict[str, float]:
    """The mission in ArduPilot's own AUTO at the same cruise speed, measured as GUIDED is."""
    link = sitl.observer()
    try:
        request_streams(link)
        set_param(link, "WP_SPEED", CRUISE_MPS)
        set_param(link, "CRUISE_SPEED", CRUISE_MPS)
        upload_mission(link, mission)
        start_ne = at_start(link)
        command(link, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        command(link, mavutil.mavlink.MAV_CMD_DO_SET_MODE, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                MODE_AUTO)
        watcher = Watcher(link)
        t0 = time.monotonic()
        watcher.start()
        deadline = t0 + 90.0
        while time.monotonic() < deadline and not came_to_rest_past_the_corner(watcher.track, mission=mission):
            time.sleep(0.2)
        track = watcher.finish()
    finally:
        link.close()
    assert came_to_rest_past_the_corner(track, mission=mission), ("AUTO did not finish the mission", track.reached,
                                                 track.poses[-1], track.modes)
    begin, end = tracking_window(track, t0, mission=mission)
    figures = path_figures(track, start_ne, begin, end, mission)
    print_figures(name, figures)
    return figures


def assert_at_least_as_tight_as_auto(guided: dict[str, float], auto: dict[str, float]) -> None:
    """The daemon's promise against the autopilot's own navigation on the same mission: a path
    followed at least as tightly (cross-track max and RMS), ending nearer the goal."""
    for key in ("cross_track_max_m", "cross_track_rms_m", "rest_distance_m"):
        assert guided[key] <= auto[key], (f"GUIDED (neurotrack) {key} {guided[key]:.3f} m against AUTO's "
                                          f"{auto[key]:.3f} m", guided, auto)


def test_the_same_mission_in_auto_for_comparison(sitl: Sitl, tmp_path: Path) -> None:
    auto = fly_auto(sitl, "auto")
    if "guided" not in _results:  # run on its own: fly GUIDED too, on a fresh autopilot
        sitl.stop()
        (tmp_path / "guided").mkdir()
        fresh = start_sitl(tmp_path / "guided")
        try:
            summary, track, t0, _, start_ne = run_guided(fresh, guided_config(fresh))
            assert summary.exit_code == 0, (summary.ended_by, summary.failsafes)
            begin, end = tracking_window(track, t0)
            print_figures("guided", path_figures(track, start_ne, begin, end))
        finally:
            fresh.stop()
    assert_at_least_as_tight_as_auto(_results["guided"], auto)


async def in_guided(watcher: Watcher) -> None:
    """Until the observer has seen the vehicle in GUIDED (the watcher thread has no event to await)."""
    while not any(mode == MODE_GUIDED for _, mode in watcher.track.modes):  # noqa: ASYNC110
        await asyncio.sleep(0.2)


def test_a_pilot_taking_over_by_a_mode_change_ends_the_run_at_once(sitl: Sitl) -> None:
    async def take_over(watcher: Watcher) -> None:
        await in_guided(watcher)
        await asyncio.sleep(4.0)  # tracking, under way
        with watcher.lock:
            watcher.link.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                               mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_MANUAL,
                                               0, 0, 0, 0, 0)

    summary, track, _, _, _ = run_guided(sitl, guided_config(sitl), during=take_over)
    assert summary.exit_code == 1
    assert any("MANUAL" in cause for cause in summary.failsafes), summary.failsafes
    # Nobody switched it back: the pilot keeps it.
    assert track.modes[-1][1] == MODE_MANUAL, track.modes


class Router(threading.Thread):
    """A TCP relay between the daemon and the autopilot, as a telemetry router (mavlink-router,
    MAVProxy) or a serial radio is on a rover: the daemon's connection stays up while the autopilot
    behind it restarts, so a restart reaches the daemon as a fresh boot, not as a closed socket."""

    def __init__(self, upstream_port: int) -> None:
        super().__init__(daemon=True)
        self.upstream_port = upstream_port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.server.getsockname()[1])
        self.stop_event = threading.Event()
        self.upstream: socket.socket | None = None
        self.reconnects = 0

    def _connect_upstream(self) -> socket.socket:
        while not self.stop_event.is_set():
            try:
                return socket.create_connection(("127.0.0.1", self.upstream_port), timeout=0.5)
            except OSError:
                time.sleep(0.05)
        raise ConnectionAbortedError("router stopped")

    def run(self) -> None:
        with contextlib.suppress(ConnectionAbortedError, OSError):
            daemon_side, _ = self.server.accept()
            daemon_side.settimeout(0.05)
            self.upstream = self._connect_upstream()
            self.upstream.settimeout(0.05)
            while not self.stop_event.is_set():
                for source, sink in ((daemon_side, self.upstream), (self.upstream, daemon_side)):
                    try:
                        data = source.recv(65536)
                    except TimeoutError:
                        continue
                    if not data and source is daemon_side:
                        return
                    if not data:  # the autopilot went away: reconnect behind the daemon's back
                        self.upstream.close()
                        self.upstream = self._connect_upstream()
                        self.upstream.settimeout(0.05)
                        self.reconnects += 1
                        break
                    with contextlib.suppress(OSError):
                        sink.sendall(data)
            daemon_side.close()

    def close(self) -> None:
        self.stop_event.set()
        self.server.close()
        if self.upstream is not None:
            self.upstream.close()
        self.join(timeout=2.0)


def test_an_autopilot_restart_mid_run_is_a_failsafe_named_as_a_reboot(tmp_path: Path) -> None:
    (tmp_path / "vehicle").mkdir()
    sitl = start_sitl(tmp_path / "vehicle")
    router = Router(sitl.port(1))
    router.start()
    try:
        async def restart(watcher: Watcher) -> None:
            await in_guided(watcher)
            await asyncio.sleep(4.0)
            sitl.stop()
            await asyncio.to_thread(sitl.start)

        config = guided_config(sitl, mavlink={"endpoint": f"tcp:127.0.0.1:{router.port}"})
        summary, track, _, _, _ = run_guided(sitl, config, during=restart)
        print("after the restart: " + "; ".join(summary.failsafes))
        assert router.reconnects == 1  # the daemon's own connection stayed up
        # The run ends on a failsafe named as the reboot (not as a pilot taking over); the daemon
        # neither re-arms the fresh autopilot nor puts it in GUIDED.
        assert summary.exit_code == 1
        assert len(summary.failsafes) == 1, summary.failsafes
        assert "autopilot rebooted" in summary.failsafes[0], summary.failsafes
        assert "took over" not in summary.failsafes[0], summary.failsafes
        restarted_at = max(t for t, mode in track.modes if mode == MODE_GUIDED)
        # The observer reconnected to the fresh autopilot and saw its modes, none of them GUIDED.
        assert any(t > restarted_at for t, _ in track.modes), track.modes
        assert all(mode != MODE_GUIDED for t, mode in track.modes if t > restarted_at), track.modes
    finally:
        router.close()
        sitl.stop()


@pytest.fixture(autouse=True)
def _print_comparison(capsys: pytest.CaptureFixture[str]) -> Any:
    yield
    with capsys.disabled():
        for name, figures in _results.items():
            print(f"\n[sitl] {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in figures.items()))


#: ArduPilot's Ackermann car model, measured on its SITL (bench/sitl_step_response.py --model rover, and
#: yaw-rate targets beyond it): its yaw rate follows a target with a mean delay of 0.23 s, and it turns
#: no tighter than 0.9 m (at 0.5 and at 1 m/s).
CAR_ROVER = {"actuator_lag_s": 0.23, "min_turn_radius_m": 0.9}


def fly_the_car_in_guided(tmp_path: Path, name: str = "guided-car", mission: Mission = MISSION_NE) -> dict[str, float]:
    (tmp_path / "car").mkdir(parents=True)
    car = start_sitl(tmp_path / "car", model="rover")
    try:
        config = guided_config(car, rover=CAR_ROVER)
        summary, track, t0, _, start_ne = run_guided(car, config, mission=mission)
        assert summary.exit_code == 0, (summary.ended_by, summary.failsafes)
        assert "at rest" in summary.ended_by
        begin, end = tracking_window(track, t0, mission=mission)
        figures = path_figures(track, start_ne, begin, end, mission)
        print_figures(name, figures)
        assert figures["rest_distance_m"] < config.control.goal_tolerance_m + 0.05
        return figures
    finally:
        car.stop()


def test_the_car_model_flies_the_mission_in_guided_to_rest(tmp_path: Path) -> None:
    fly_the_car_in_guided(tmp_path)


def test_the_same_mission_in_auto_on_the_car_for_comparison(tmp_path: Path) -> None:
    """A car cannot turn tighter than its radius: the planned corner swings wide first, so the car
    cuts the corner less than AUTO swings past it."""
    (tmp_path / "auto").mkdir()
    car = start_sitl(tmp_path / "auto", model="rover")
    try:
        auto = fly_auto(car, "auto-car")
    finally:
        car.stop()
    guided = _results.get("guided-car") or fly_the_car_in_guided(tmp_path)  # run on its own: fly GUIDED too
    assert_at_least_as_tight_as_auto(guided, auto)


#: A zigzag with 90- and 135-degree corners on 6 and 8.5 m legs: the 135-degree one needs more
#: than half of its legs to swing wide.
ZIGZAG_NE: Mission = [(10.0, 0.0), (10.0, 6.0), (16.0, 0.0), (22.0, 6.0), (22.0, 12.0)]


def test_the_car_on_a_zigzag_tracks_at_least_as_tightly_as_auto(tmp_path: Path) -> None:
    guided = fly_the_car_in_guided(tmp_path / "guided", "guided-car-zigzag", ZIGZAG_NE)
    (tmp_path / "auto").mkdir()
    car = start_sitl(tmp_path / "auto", model="rover")
    try:
        auto = fly_auto(car, "auto-car-zigzag", ZIGZAG_NE)
    finally:
        car.stop()
    assert_at_least_as_tight_as_auto(guided, auto)
