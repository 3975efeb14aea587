"""The daemon on MAVLink: the whole runtime against the simulated ArduPilot-Rover-like
vehicle over real TCP loopback sockets, in one process."""

from __future__ import annotations

import asyncio
import math
import re
import socket
from typing import Any

import pytest

from service.cli import run_daemon
from service.config import CONFIG_DIR, DaemonConfig, parse_model
from service.runtime import RunSummary
from sim.mavlink_vehicle import FaultSpec, MissionWaypoint, SimulatedRover, VehicleSimOptions, offset_location_e7
from sim.plant import PlantParams
from tests.daemon_harness import Observer, merge

MISSION_LOCAL = [(4.0, 0.0), (4.0, 4.0)]


def free_tcp_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def vehicle_options(port: int, faults: tuple[str, ...] = ()) -> VehicleSimOptions:
    origin = VehicleSimOptions()
    lat_e7, lon_e7 = origin.origin_e7
    mission = tuple(MissionWaypoint(*offset_location_e7(lat_e7, lon_e7, x, y)) for x, y in MISSION_LOCAL)
    return VehicleSimOptions(endpoint=f"tcpin:127.0.0.1:{port}", startup_delay_s=1.0, mission=mission,
                             plant=PlantParams(motor_time_constant_s=0.05), faults=tuple(FaultSpec.parse(f)
                                                                                        for f in faults))


def daemon_config(port: int, **overrides: Any) -> DaemonConfig:
    data: dict[str, Any] = {
        "control": {"rate_hz": 20, "path": {"kind": "mission", "v0_mps": 0.8}},
        "pose_source": {"kind": "mavlink"},
        "actuator": {"kind": "mavlink"},
        "mavlink": {"endpoint": f"tcp:127.0.0.1:{port}", "set_guided_and_arm": True, "stream_rate_hz": 20},
        "failsafe": {"startup_timeout_s": 30, "pose_stale_s": 0.5},
        "recorder": {"enabled": False},
        "live": {"enabled": False},  # tests/test_live.py serves it on a port of its own
    }
    return parse_model(DaemonConfig, merge(data, overrides), "test config")


def run_against_vehicle(faults: tuple[str, ...] = (), **overrides: Any
                        ) -> tuple[RunSummary, Observer, SimulatedRover]:
    port = free_tcp_port()

    async def scenario() -> tuple[RunSummary, Observer, SimulatedRover]:
        vehicle = SimulatedRover(vehicle_options(port, faults))
        observer = Observer()
        async with vehicle:
            summary = await run_daemon(daemon_config(port, **overrides), CONFIG_DIR, "test", "test config",
                                       observer=observer)
        return summary, observer, vehicle

    return asyncio.run(asyncio.wait_for(scenario(), 120.0))


def test_full_run_downloads_the_mission_takes_guided_tracks_it_and_holds() -> None:
    summary, observer, vehicle = run_against_vehicle()
    assert summary.exit_code == 0, summary
    assert summary.ended_by.startswith("path finished")
    x, y = MISSION_LOCAL[-1]
    true_pose = vehicle.plant.pose
    assert math.hypot(true_pose.x_m - x, true_pose.y_m - y) < 0.2
    assert vehicle.mode == 4  # HOLD after the stop (hold_on_stop)
    commands = observer.topic("/wheels/command")
    assert commands[-1]["v_mps"] == 0.0
    assert vehicle.received["SET_POSITION_TARGET_LOCAL_NED"] >= len(observer.steps)


def test_pilot_switching_to_hold_stops_the_commands_and_is_reported() -> None:
    summary, observer, vehicle = run_against_vehicle(faults=("hold@4",))
    assert summary.exit_code == 1
    assert any("pilot took over" in cause for cause in summary.failsafes), summary.failsafes
    # Takeover: straight to idle, no ramp of our own, and nothing sent after it.
    states = [to for _, to, _ in summary.states]
    assert states[-1] == "idle" and "stopping" not in states
    assert all(command["state"] == "tracking" for command in observer.topic("/wheels/command"))
    assert vehicle.mode == 4


def test_vehicle_link_loss_is_a_failsafe_named_as_a_lost_link() -> None:
    summary, _, _ = run_against_vehicle(faults=("linkloss@4",))
    assert summary.exit_code == 1
    # The cause is the link, with its endpoint and how long it has been down, not "pose stale".
    assert summary.failsafes and "MAVLink link lost: tcp:127.0.0.1:" in summary.failsafes[0], summary.failsafes
    assert "down for" in summary.failsafes[0] and "stale" not in summary.failsafes[0]
    assert summary.failsafes[0].count("MAVLink link lost") == 1  # both roles share the link: named once


def test_a_silent_udp_link_is_named_as_a_lost_link_too() -> None:
    port = free_tcp_port()

    async def scenario() -> RunSummary:
        import dataclasses

        options = dataclasses.replace(vehicle_options(port, ("linkloss@4",)), endpoint=f"udpout:127.0.0.1:{port}")
        async with SimulatedRover(options):
            return await run_daemon(daemon_config(port, mavlink={"endpoint": f"udpin:127.0.0.1:{port}"}),
                                    CONFIG_DIR, "test", "test config")

    summary = asyncio.run(asyncio.wait_for(scenario(), 120.0))
    assert summary.exit_code == 1
    cause = summary.failsafes[0]
    assert "MAVLink link lost: nothing valid from system 1 from 127.0.0.1:" in cause, summary.failsafes
    assert f"udpin:127.0.0.1:{port}" in cause and "stale" not in cause


def test_a_pose_that_stops_is_stale() -> None:
    summary, _, _ = run_against_vehicle(faults=("posestop@4",))
    assert summary.exit_code == 1
    assert any("pose stale" in cause for cause in summary.failsafes), summary.failsafes


def test_vehicle_reboot_is_a_failsafe_named_as_a_reboot() -> None:
    summary, _, _ = run_against_vehicle(faults=("reboot@4",))
    assert summary.exit_code == 1
    assert summary.failsafes and "autopilot rebooted" in summary.failsafes[0], summary.failsafes


def test_after_a_reboot_that_moved_the_origin_the_run_does_not_resume() -> None:
    """A pilot hands control back after the reboot: a reboot is not a takeover, so even with
    resume_after_takeover the run has ended on it (the new EKF origin is never driven in)."""
    port = free_tcp_port()

    async def scenario() -> RunSummary:
        vehicle = SimulatedRover(vehicle_options(port, ("reboot@4",)))

        async def pilot_hands_back() -> None:
            while not (vehicle.mode == 15 and vehicle.armed):  # noqa: ASYNC110 (the simulator has no events)
                await asyncio.sleep(0.05)
            while vehicle.mode == 15:  # noqa: ASYNC110 (the reboot resets the mode)
                await asyncio.sleep(0.05)
            while not vehicle.ready:  # noqa: ASYNC110
                await asyncio.sleep(0.05)
            await asyncio.sleep(1.0)
            vehicle.pilot_set_mode(15)
            vehicle.armed = True

        async with vehicle:
            pilot = asyncio.create_task(pilot_hands_back())
            summary = await run_daemon(daemon_config(port, failsafe={"resume_after_takeover": True,
                                                                     "startup_timeout_s": 15}),
                                       CONFIG_DIR, "test", "test config")
            pilot.cancel()
        return summary

    summary = asyncio.run(asyncio.wait_for(scenario(), 120.0))
    states = [to for _, to, _ in summary.states]
    assert states.count("tracking") == 1, summary.states
    assert summary.exit_code != 0
    causes = " | ".join([*summary.failsafes, summary.ended_by])
    assert "autopilot rebooted" in causes and "took over" not in causes, causes


def test_pose_from_the_autopilot_with_wheels_over_can_is_a_valid_combination() -> None:
    config = daemon_config(free_tcp_port(), actuator={"kind": "odrive"}, control={
        "path": {"kind": "waypoints", "points": [[0.0, 0.0], [1.0, 0.0]]}})
    from service.wiring import assemble

    assembly = assemble(config, CONFIG_DIR)
    assert {type(link).__name__ for link in assembly.links} == {"OdriveCanLink", "MavlinkLink"}
    assert type(assembly.pose_source).__name__ == "AutopilotPose"
    assert type(assembly.actuator).__name__ == "OdriveWheels"


def test_after_a_takeover_it_resumes_the_rest_of_the_path_only_when_configured() -> None:
    port = free_tcp_port()

    async def scenario() -> tuple[RunSummary, SimulatedRover]:
        vehicle = SimulatedRover(vehicle_options(port, ("hold@4",)))

        async def pilot_hands_back() -> None:
            while vehicle.mode != 4:  # noqa: ASYNC110 (HOLD, set by the fault; the simulator has no event for it)
                await asyncio.sleep(0.05)
            await asyncio.sleep(1.5)
            vehicle.pilot_set_mode(15)  # GUIDED again

        async with vehicle:
            pilot = asyncio.create_task(pilot_hands_back())
            summary = await run_daemon(daemon_config(port, failsafe={"resume_after_takeover": True}), CONFIG_DIR,
                                       "test", "test config")
            pilot.cancel()
        return summary, vehicle

    summary, vehicle = asyncio.run(asyncio.wait_for(scenario(), 120.0))
    states = [to for _, to, _ in summary.states]
    assert states.count("tracking") == 2, summary.states
    assert any("pilot took over" in cause for cause in summary.failsafes)
    assert summary.ended_by.startswith("path finished"), summary
    x, y = MISSION_LOCAL[-1]
    assert math.hypot(vehicle.plant.pose.x_m - x, vehicle.plant.pose.y_m - y) < 0.2


CAR_ROVER = {"min_turn_radius_m": 0.9, "limits": {"max_speed_mps": 1.0, "max_turn_rate_radps": 1.5,
                                                  "max_wheel_speed_mps": 1.2, "max_accel_mps2": 0.8,
                                                  "max_ang_accel_radps2": 2.0}}


def test_a_mission_the_rover_cannot_turn_is_refused_at_start_naming_the_leg() -> None:
    """A mission comes from the autopilot, so its path is checked only once downloaded: two 135-degree
    turns 3 m apart are more than a car with a 0.9 m turning radius can make. The run ends at
    start-up naming the leg, before arming or a single velocity target."""
    port = free_tcp_port()
    a = math.radians(135.0)
    corner = (8.0 + 3.0 * math.cos(a), 3.0 * math.sin(a))
    mission_local = [(8.0, 0.0), corner, (corner[0] + 8.0, corner[1])]

    async def scenario() -> tuple[RunSummary, SimulatedRover]:
        import dataclasses

        lat_e7, lon_e7 = VehicleSimOptions().origin_e7
        mission = tuple(MissionWaypoint(*offset_location_e7(lat_e7, lon_e7, x, y)) for x, y in mission_local)
        vehicle = SimulatedRover(dataclasses.replace(vehicle_options(port), mission=mission))
        async with vehicle:
            summary = await run_daemon(daemon_config(port, rover=CAR_ROVER), CONFIG_DIR, "test",
                                       "test config")
        return summary, vehicle

    summary, vehicle = asyncio.run(asyncio.wait_for(scenario(), 120.0))
    assert summary.exit_code == 3, summary
    # The waypoints went through the autopilot's degrees-e7: the leg comes back within a centimetre.
    assert re.match(r"the path cannot be tracked: the leg from \(8\.00, 0\.00\) to \(5\.88, 2\.12\) m is "
                    r"3\.0[01] m long", summary.ended_by), summary.ended_by
    assert "lengthen the leg by" in summary.ended_by
    assert vehicle.received.get("SET_POSITION_TARGET_LOCAL_NED", 0) == 0
    assert not vehicle.armed


def test_a_mission_is_planned_off_the_event_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """Planning fits a curve at every corner (a long mission takes seconds): it runs on a thread, so
    the loop keeps serving the links and the watchdog. The planner here waits until a task on the
    loop has run after planning began; on the loop itself it would wait in vain."""
    import threading

    import service.wiring

    planning, loop_ran = threading.Event(), threading.Event()
    real_build = service.wiring.build_waypoint_path

    def build_when_the_loop_runs(*args: Any) -> Any:
        planning.set()
        assert loop_ran.wait(10.0), "the event loop did not run while the mission was planned"
        return real_build(*args)

    monkeypatch.setattr(service.wiring, "build_waypoint_path", build_when_the_loop_runs)
    port = free_tcp_port()

    async def scenario() -> RunSummary:
        async def watch_the_loop() -> None:
            while not planning.is_set():  # noqa: ASYNC110 (a thread sets it; asyncio has no event for that)
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.01)
            loop_ran.set()

        async with SimulatedRover(vehicle_options(port)):
            watcher = asyncio.create_task(watch_the_loop())
            summary = await run_daemon(daemon_config(port), CONFIG_DIR, "test", "test config")
            watcher.cancel()
        return summary

    summary = asyncio.run(asyncio.wait_for(scenario(), 120.0))
    assert planning.is_set() and loop_ran.is_set()
    assert summary.exit_code == 0 and summary.ended_by.startswith("path finished"), summary
