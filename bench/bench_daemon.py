"""What the daemon costs and how fast it answers: CPU, CAN receive throughput, pose->wire latency, loop rate.

    python bench/bench_daemon.py [--seconds 15] [--only cpu,rx,latency,loop]

Where the CPU goes: ``NEUROTRACK_BENCH_PROFILE=/tmp/daemon.prof python bench/bench_daemon.py --child
can-daemon 100 1 10 cpu`` runs one CAN child (100 Hz, recording on, 10 s) with a cProfile of the event
loop's thread on its CPU-time clock over the measurement window, writes it to that file (``pstats``) and
prints the top functions and the profiled CPU per cycle to stderr. The profiler makes every call
dearer (about 3x here): read the shares, not the absolute figures.

Every figure is printed beside a baseline measured in the same run, and as a
ratio to it; nothing is asserted (the machine is shared: read the figures
with the load in mind; the script prints the load average it started with).

1. **CPU of the daemon alone** at 100 Hz, recording off and on, as a fraction
   of one core, over ``--seconds`` of tracking (an endless circle):
   - CAN: the daemon (``run_daemon``, the code ``neurotrack run`` runs) and the
     simulated ODrive rover share a child process, because python-can's
     ``virtual`` bus does not cross processes (this host's kernel has no
     SocketCAN). The simulator runs on a thread and event loop of its own; the
     CPU time of its threads (``/proc/self/task/<tid>/schedstat``) is taken
     off the process's (``getrusage``).
   - MAVLink: ``neurotrack run`` and ``neurotrack sim --mavlink`` as two
     processes over UDP loopback, the daemon's CPU from ``/proc/<pid>/stat``.
   - Baseline: a bare asyncio loop sleeping to a 100 Hz absolute schedule.
   - First, why a cycle costs what it costs: each one starts cold after the loop's sleep (on a busy
     machine most of all), where a code path costs several times its cost in a tight loop. The
     MAVLink target's frame, made as each cycle makes it (right after a 10 ms sleep) and in a tight
     loop, through pymavlink and through the daemon's ``FramePacker``.
2. **CAN receive throughput**: encoder-estimate frames of both axes sent by a
   thread at 220, 1,000 and 4,000 frames/s, then higher until the lag bound
   breaks, into the daemon's receive path (``OdriveCanLink`` + ``WheelOdometry``);
   the lag is the frame's timestamp to the odometry handling it. Baseline: a
   bare python-can ``Notifier`` + ``AsyncBufferedReader`` that only reads.
3. **Pose -> wire latency**, p50/p99/max, beside the floor of a bare asyncio
   echo on the same transport:
   - CAN: encoder estimates from a light stand-in for the axes (the right
     wheel's completes a pose) to the next ``Set_Input_Vel`` frame, both as
     stamped by the ``virtual`` bus and seen by a passive listener; the floor:
     an asyncio task answering each such estimate with a frame at once.
   - MAVLink: a UDP relay in this process between ``neurotrack sim --mavlink``
     and ``neurotrack run`` (both child processes) stamps each
     LOCAL_POSITION_NED it passes to the daemon and the next
     SET_POSITION_TARGET_LOCAL_NED coming back; the floor: the same relay in
     front of a bare asyncio UDP echo process.
4. **Loop rate** at 100, 500 and 1,000 Hz with recording on: the CAN daemon
   (against a light stand-in for the axes on a thread) and the MAVLink daemon
   (vehicle in its own process, cycle times read back from the daemon's MCAP
   log): periods left without a cycle and the spread of the period between
   cycles; baselines: a bare asyncio absolute schedule at the same rate (it
   catches up rather than skipping, so it never misses by this count), and the
   daemon's own schedule and event loop doing nothing, which skips as the
   daemon does: its misses are what the machine's load alone costs.

Targets (printed next to the figures): daemon with recording <= 3 % of a core;
CAN receive >= 10,000 frames/s with lag p99 < 2 ms; pose->wire p50 <= 2x the
floor and p99 < 1 ms; 1 kHz loop with < 0.1 % missed deadlines.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import itertools
import json
import math
import os
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

REPO = Path(__file__).resolve().parent.parent
CLK_TCK = os.sysconf("SC_CLK_TCK")

#: CANSimple ids (node << 5 | cmd) used here: node 0 left, node 1 right.
CMD_ENCODER_ESTIMATES = 0x09
CMD_SET_INPUT_VEL = 0x0D
LEFT_NODE, RIGHT_NODE = 0, 1
MAVLINK_MSG_ID_LOCAL_POSITION_NED = 32
MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED = 84


# --- figures ---------------------------------------------------------------------------------------------------


def percentile(values: Sequence[float], q: float) -> float:
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def ratio(value: float, baseline: float) -> str:
    if not (math.isfinite(value) and math.isfinite(baseline)) or baseline <= 0.0:
        return "   n/a"
    return f"{value / baseline:6.2f}x"


def ms(seconds: float) -> str:
    return f"{1e3 * seconds:7.3f} ms"


@dataclass
class LatencyFigures:
    samples: list[float]
    superseded: int = 0

    @property
    def p50(self) -> float:
        return percentile(self.samples, 0.50)

    @property
    def p99(self) -> float:
        return percentile(self.samples, 0.99)

    @property
    def max(self) -> float:
        return max(self.samples) if self.samples else math.nan


def pair_latency(stimuli: Sequence[float], responses: Sequence[float]) -> LatencyFigures:
    """For each stimulus time, the first response at or after it and before the next stimulus."""
    result = LatencyFigures([])
    responses = sorted(responses)
    j = 0
    for i, t in enumerate(stimuli):
        while j < len(responses) and responses[j] < t:
            j += 1
        if j == len(responses):
            break
        next_stimulus = stimuli[i + 1] if i + 1 < len(stimuli) else math.inf
        if responses[j] < next_stimulus:
            result.samples.append(responses[j] - t)
        else:
            result.superseded += 1
    return result


# --- CPU time --------------------------------------------------------------------------------------------------


def process_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def thread_cpu_s(native_id: int) -> float:
    """CPU time of one thread of this process (ns resolution), 0 once it has gone."""
    try:
        with open(f"/proc/self/task/{native_id}/schedstat") as f:
            return int(f.read().split()[0]) / 1e9
    except (FileNotFoundError, ProcessLookupError):
        return 0.0


def daemon_threads_cpu_s(excluded: set[int]) -> dict[str, float]:
    """CPU time of this process's threads by name (the daemon's: the ``excluded`` simulator's are left out)."""
    times: dict[str, float] = {}
    for thread in threading.enumerate():
        if thread.native_id is None or thread.native_id in excluded:
            continue
        name = "event loop" if thread is threading.main_thread() else thread.name.split(" for ")[0]
        times[name] = times.get(name, 0.0) + thread_cpu_s(thread.native_id)
    return times


def pid_cpu_s(pid: int) -> float:
    """CPU time of a whole process, its finished threads included (clock-tick resolution)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


# --- the daemon's configuration used here ------------------------------------------------------------------------


def circle_path() -> dict[str, Any]:
    """An endless circle from the rover's start: tracking never finishes on its own."""
    return {"kind": "circle", "center_x_m": 0.0, "center_y_m": 1.5, "radius_m": 1.5,
            "start_angle_rad": -math.pi / 2, "w0_radps": 0.3}


def can_daemon_data(channel: str, rate_hz: float, record_dir: Path | None) -> dict[str, Any]:
    return {
        "control": {"rate_hz": rate_hz, "path": circle_path()},
        "can": {"interface": "virtual", "channel": channel},
        "recorder": {"enabled": record_dir is not None, "directory": str(record_dir or "logs")},
        "sim": {"enabled": False},
        "failsafe": {"startup_timeout_s": 20.0},
        "live": {"enabled": False},
    }


def mavlink_daemon_yaml(port: int, rate_hz: float, record_dir: Path | None, live: bool = False) -> str:
    data = {
        "control": {"rate_hz": rate_hz, "path": circle_path()},
        "pose_source": {"kind": "mavlink"},
        "actuator": {"kind": "mavlink"},
        "mavlink": {"endpoint": f"udpin:127.0.0.1:{port}", "set_guided_and_arm": True, "stream_rate_hz": 40,
                    "hold_on_stop": False},
        "recorder": {"enabled": record_dir is not None, "directory": str(record_dir or "logs")},
        "failsafe": {"startup_timeout_s": 30.0, "pose_stale_s": 0.5},
        "live": {"enabled": live, "port": 0},
    }
    return json.dumps(data)  # JSON is YAML


class _Watcher:
    """A telemetry sink that notes when tracking starts and the time of each wheel command; nearly free."""

    def __init__(self) -> None:
        self.tracking_since: float | None = None
        self.tracking = asyncio.Event()
        self.command_times: list[float] = []
        self.keep_commands = False
        self.cycles_seen = 0

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None:
        if topic == "/wheels/command":
            if self.keep_commands:
                self.command_times.append(message["t_monotonic_s"])
                self.cycles_seen += 1
        elif topic == "/state" and message["to_state"] == "tracking":
            self.tracking_since = time.monotonic()
            self.tracking.set()

    def write_step(self, step: Any) -> None:
        pass

    @property
    def failed(self) -> object | None:
        return None


class SimulatorThread:
    """The simulated ODrive rover on a thread and event loop of its own, on a virtual CAN channel."""

    def __init__(self, channel: str, rate_hz: float = 200.0) -> None:
        self.channel = channel
        self.plant_rate_hz = rate_hz
        self.native_ids: set[int] = set()
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="bench-odrive-sim", daemon=True)

    def start(self) -> None:
        before = {t.native_id for t in threading.enumerate()}
        self._thread.start()
        if not self._ready.wait(20.0) or self._error is not None:
            raise RuntimeError(f"the simulated rover did not start: {self._error}")
        # Everything that appeared meanwhile is the simulator's: its loop, its CAN receive thread, its executor.
        self.native_ids = {t.native_id for t in threading.enumerate() if t.native_id is not None} - before

    def cpu_s(self) -> float:
        return sum(thread_cpu_s(tid) for tid in self.native_ids)

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)

    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        from service.cli import embedded_simulator
        from service.config import CONFIG_DIR, DaemonConfig, parse_model

        config = parse_model(DaemonConfig, can_daemon_data(self.channel, 100.0, None), "bench")
        rover = embedded_simulator(config, CONFIG_DIR)
        rover.options = dataclasses.replace(rover.options, plant_rate_hz=self.plant_rate_hz)
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with rover:
            task = asyncio.create_task(rover.run())
            await asyncio.sleep(0.2)
            self._ready.set()
            await self._stop.wait()
            task.cancel()
            with _suppress_cancel():
                await task


class LightAxes:
    """A light stand-in for the two ODrive axes on one thread, for the latency and loop figures: heartbeats
    at 10 Hz with the state last requested, encoder estimates of both axes at 100 Hz that report the
    velocity last commanded (so the wheels follow), frames through the project's DBC. Unlike the full
    simulator it has no event loop and no plant, so it holds the GIL for microseconds, not for a plant
    step: the daemon's figures are its own, not the simulator's. It stands beside the bare echo's sender,
    which is just as light."""

    def __init__(self, channel: str) -> None:
        import cantools

        from service.config import CONFIG_DIR

        self.db = cantools.database.load_file(str(CONFIG_DIR / "odrive_cansimple.dbc"), database_format="dbc")
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.state = {LEFT_NODE: 1, RIGHT_NODE: 1}  # IDLE
        self.vel_turns_per_s = {LEFT_NODE: 0.0, RIGHT_NODE: 0.0}
        self.pos_turns = {LEFT_NODE: 0.0, RIGHT_NODE: 0.0}
        self.native_ids: set[int] = set()
        self._running = True
        self._thread = threading.Thread(target=self._main, name="bench-light-axes", daemon=True)

    def start(self) -> None:
        self._thread.start()
        assert self._thread.native_id is not None
        self.native_ids = {self._thread.native_id}

    def cpu_s(self) -> float:
        return sum(thread_cpu_s(tid) for tid in self.native_ids)

    def stop(self) -> None:
        self._running = False
        self._thread.join(2.0)
        self.bus.shutdown()

    def _frame(self, node: int, name: str, signals: dict[str, float]) -> can.Message:
        message = self.db.get_message_by_name(name)
        return can.Message(arbitration_id=node << 5 | message.frame_id, data=message.encode(signals),
                           is_extended_id=False)

    def _on_command(self, msg: can.Message) -> None:
        node, cmd = msg.arbitration_id >> 5, msg.arbitration_id & 0x1F
        if node not in self.state or msg.is_remote_frame:
            return
        if cmd == CMD_SET_INPUT_VEL:
            signals = self.db.get_message_by_frame_id(cmd).decode(msg.data, decode_choices=False)
            self.vel_turns_per_s[node] = float(signals["Input_Vel"])
        elif cmd == 0x07:  # Set_Axis_State
            signals = self.db.get_message_by_frame_id(cmd).decode(msg.data, decode_choices=False)
            self.state[node] = int(signals["Axis_Requested_State"])

    def _main(self) -> None:
        period_s = 0.01
        next_estimate_s = next_heartbeat_s = time.monotonic()
        while self._running:
            msg = self.bus.recv(max(0.0, min(next_estimate_s, next_heartbeat_s) - time.monotonic()))
            if msg is not None:
                self._on_command(msg)
                continue
            now = time.monotonic()
            if now >= next_estimate_s:
                for node in (LEFT_NODE, RIGHT_NODE):
                    self.pos_turns[node] += self.vel_turns_per_s[node] * period_s
                    self.bus.send(self._frame(node, "Get_Encoder_Estimates", {
                        "Pos_Estimate": self.pos_turns[node], "Vel_Estimate": self.vel_turns_per_s[node]}))
                next_estimate_s += period_s
            if now >= next_heartbeat_s:
                for node in (LEFT_NODE, RIGHT_NODE):
                    self.bus.send(self._frame(node, "Heartbeat", {
                        "Axis_Error": 0, "Axis_State": self.state[node], "Procedure_Result": 0,
                        "Trajectory_Done_Flag": 0}))
                next_heartbeat_s += 0.1


class _suppress_cancel:
    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> bool:
        return exc_type is asyncio.CancelledError


# --- children: one measurement per process, a JSON line on stdout ---------------------------------------------------

#: A file to write a cProfile of the event loop's thread to, over a child's measurement window (the
#: ``--profile`` option; the profiler's own cost inflates every figure of that run: for where, not how much).
PROFILE_ENV = "NEUROTRACK_BENCH_PROFILE"


def start_profile() -> Any:
    path = os.environ.get(PROFILE_ENV)
    if not path:
        return None
    import cProfile

    profiler = cProfile.Profile(time.thread_time)  # CPU time of this thread: GIL and select waits left out
    profiler.enable()
    return profiler


def stop_profile(profiler: Any, cycles: int) -> None:
    """Write the profile (``pstats`` format) and print its top functions per control cycle to stderr."""
    if profiler is None:
        return
    import pstats

    profiler.disable()
    path = os.environ[PROFILE_ENV]
    profiler.dump_stats(path)
    stats = pstats.Stats(profiler, stream=sys.stderr)
    total_s = sum(entry[2] for entry in stats.stats.values())  # type: ignore[attr-defined]
    print(f"profile: {path}; {cycles} cycles, {1e6 * total_s / max(cycles, 1):.0f} us of own time per "
          "cycle on the event loop's thread (profiled)", file=sys.stderr)
    stats.sort_stats("cumulative").print_stats(45)




def child_can_daemon(rate_hz: float, record: bool, seconds: float, measure: str) -> dict[str, Any]:
    """The CAN daemon with the simulator on its own thread: its CPU, or its loop's cycles, or pose->wire."""
    from service.cli import run_daemon
    from service.config import CONFIG_DIR, DaemonConfig, parse_model

    channel = f"bench-daemon-{os.getpid()}"
    with tempfile.TemporaryDirectory(prefix="bench-daemon-") as tmp:
        config = parse_model(DaemonConfig, can_daemon_data(channel, rate_hz, Path(tmp) if record else None), "bench")
        # CPU: the full simulator, its threads' time taken off; latency and loop: the light stand-in, so
        # that the simulator's work holding the GIL does not show as the daemon's delays.
        simulator: SimulatorThread | LightAxes = SimulatorThread(channel) if measure == "cpu" else LightAxes(channel)
        simulator.start()
        listener = WireListener(channel) if measure == "latency" else None
        watcher = _Watcher()
        result: dict[str, Any] = {}

        async def measure_while_tracking() -> None:
            await watcher.tracking.wait()
            await asyncio.sleep(1.0)  # past the start ramp
            threads0 = daemon_threads_cpu_s(simulator.native_ids)
            profiler = start_profile()
            cpu0, sim0, t0 = process_cpu_s(), simulator.cpu_s(), time.monotonic()
            watcher.keep_commands = True
            if listener is not None:
                listener.recording = True
            await asyncio.sleep(seconds)
            watcher.keep_commands = False
            if listener is not None:
                listener.recording = False
            cpu1, sim1, t1 = process_cpu_s(), simulator.cpu_s(), time.monotonic()
            threads1 = daemon_threads_cpu_s(simulator.native_ids)
            stop_profile(profiler, watcher.cycles_seen)
            result["threads"] = {name: (threads1[name] - threads0.get(name, 0.0)) / (t1 - t0) for name in threads1}
            result["cpu_fraction"] = ((cpu1 - cpu0) - (sim1 - sim0)) / (t1 - t0)
            result["simulator_fraction"] = (sim1 - sim0) / (t1 - t0)
            result["command_times"] = watcher.command_times
            os.kill(os.getpid(), signal.SIGTERM)  # the daemon's own smooth stop

        async def main() -> Any:
            measuring = asyncio.create_task(measure_while_tracking())
            summary = await run_daemon(config, CONFIG_DIR, "bench", "bench", observer=watcher)
            if not measuring.done():
                measuring.cancel()
                raise RuntimeError(f"the daemon ended before the measurement: {summary.ended_by}")
            return summary

        import contextlib
        import io

        from service import schedule

        with contextlib.redirect_stdout(io.StringIO()):
            summary = schedule.run(main())  # the event loop neurotrack run makes
        simulator.stop()
        if listener is not None:
            listener.stop()
            result["latency"] = listener.pose_to_command().samples
            result["superseded"] = listener.pose_to_command().superseded
        result["cycles"] = summary.cycles
        result["overruns"] = summary.overruns
        result["ended_by"] = summary.ended_by
    return result


def child_bare_loop(rate_hz: float, seconds: float) -> dict[str, Any]:
    """The floor: an asyncio loop sleeping to an absolute schedule and doing nothing."""

    async def main() -> dict[str, Any]:
        period_s = 1.0 / rate_hz
        starts: list[float] = []
        next_s = time.monotonic() + 0.5
        cpu0 = t0 = None
        end_s = next_s + 1.0 + seconds
        while True:
            next_s += period_s
            delay = next_s - time.monotonic()
            await asyncio.sleep(max(0.0, delay))
            now = time.monotonic()
            if cpu0 is None and now > end_s - seconds:
                cpu0, t0 = process_cpu_s(), now
            if cpu0 is not None:
                starts.append(now)
            if now >= end_s:
                break
        assert cpu0 is not None and t0 is not None
        return {"cpu_fraction": (process_cpu_s() - cpu0) / (time.monotonic() - t0), "command_times": starts}

    return asyncio.run(main())


def child_bare_schedule(rate_hz: float, seconds: float, fine: bool = True) -> dict[str, Any]:
    """The loop floor: the daemon's own schedule on the daemon's event loop, doing nothing per cycle. Like
    the daemon it skips (and counts) the periods a late cycle overran, so its misses are the machine's.
    ``fine=False``: on asyncio's default loop instead (epoll, whose timeouts are whole milliseconds)."""
    from service import schedule
    from service.systemd import SystemdNotifier

    async def main() -> dict[str, Any]:
        clock = schedule.FixedRateSchedule(1.0 / rate_hz, time.monotonic, SystemdNotifier({}))
        starts: list[float] = []
        clock.restart(time.monotonic())
        begin_s = time.monotonic() + 1.0
        end_s = begin_s + seconds
        while True:
            now = await clock.wait_for_deadline()
            if now >= begin_s:
                starts.append(now)
            if now >= end_s:
                break
        return {"command_times": starts}

    return schedule.run(main()) if fine else asyncio.run(main())


def run_child(args: list[str], timeout_s: float = 180.0) -> dict[str, Any]:
    done = subprocess.run([sys.executable, __file__, "--child", *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=REPO)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"child {args} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    result: dict[str, Any] = json.loads(lines[-1])
    return result


# --- the CAN wire as seen by a passive listener ------------------------------------------------------------------


class WireListener:
    """A third node on the virtual channel that notes when estimates and wheel commands were put on the bus."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self.recording = False
        self.poses: list[float] = []
        self.commands: list[float] = []
        self._running = True
        self._thread = threading.Thread(target=self._main, name="bench-wire-listener", daemon=True)
        self._thread.start()

    def _main(self) -> None:
        pose_id = RIGHT_NODE << 5 | CMD_ENCODER_ESTIMATES  # the right wheel's estimate completes a pose
        command_id = LEFT_NODE << 5 | CMD_SET_INPUT_VEL  # the first of the two wheel commands
        while self._running:
            msg = self.bus.recv(0.1)
            if msg is None or not self.recording:
                continue
            if msg.arbitration_id == pose_id:
                self.poses.append(msg.timestamp)
            elif msg.arbitration_id == command_id:
                self.commands.append(msg.timestamp)

    def stop(self) -> None:
        self._running = False
        self._thread.join(2.0)
        self.bus.shutdown()

    def pose_to_command(self) -> LatencyFigures:
        return pair_latency(self.poses, self.commands)


def child_can_echo(seconds: float) -> dict[str, Any]:
    """The CAN floor: an asyncio task on a python-can Notifier answers every estimate at once."""
    channel = f"bench-echo-{os.getpid()}"
    sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    listener = WireListener(channel)
    stop = threading.Event()

    def send_estimates() -> None:  # like the simulated rover: both wheels every 10 ms
        data = bytes(8)
        next_s = time.monotonic()
        while not stop.is_set():
            next_s += 0.01
            time.sleep(max(0.0, next_s - time.monotonic()))
            for node in (LEFT_NODE, RIGHT_NODE):
                sender.send(can.Message(arbitration_id=node << 5 | CMD_ENCODER_ESTIMATES, data=data,
                                        is_extended_id=False, timestamp=time.time()))

    async def echo() -> None:
        bus = can.Bus(interface="virtual", channel=channel)
        reader = can.AsyncBufferedReader()
        notifier = can.Notifier(bus, [reader], timeout=0.1, loop=asyncio.get_running_loop())
        reply = can.Message(arbitration_id=LEFT_NODE << 5 | CMD_SET_INPUT_VEL, data=bytes(8), is_extended_id=False)
        pose_id = RIGHT_NODE << 5 | CMD_ENCODER_ESTIMATES
        deadline = time.monotonic() + seconds + 1.0
        listener_started = False
        try:
            while time.monotonic() < deadline:
                try:
                    msg = await asyncio.wait_for(reader.get_message(), 0.5)
                except TimeoutError:
                    continue
                if not listener_started and time.monotonic() > deadline - seconds:
                    listener.recording = listener_started = True
                if msg.arbitration_id == pose_id:
                    bus.send(reply)
        finally:
            listener.recording = False
            notifier.stop()
            bus.shutdown()

    thread = threading.Thread(target=send_estimates, daemon=True)
    thread.start()
    asyncio.run(echo())
    stop.set()
    thread.join()
    listener.stop()
    sender.shutdown()
    figures = listener.pose_to_command()
    return {"latency": figures.samples, "superseded": figures.superseded}


# --- CAN receive throughput ---------------------------------------------------------------------------------------


class FrameSender:
    """A thread that puts encoder-estimate frames of both axes on a virtual channel at a given rate."""

    def __init__(self, channel: str, rate_hz: float, seconds: float) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.rate_hz = rate_hz
        self.seconds = seconds
        self.sent = 0
        self.elapsed_s = 0.0
        self._thread = threading.Thread(target=self._main, name="bench-frame-sender", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def wait_sent(self) -> None:
        self._thread.join()

    def join(self) -> None:
        self._thread.join()
        self.bus.shutdown()

    def _main(self) -> None:
        import struct

        frames = []
        for node, sign in ((LEFT_NODE, 1.0), (RIGHT_NODE, -1.0)):
            frames.append(can.Message(arbitration_id=node << 5 | CMD_ENCODER_ESTIMATES,
                                      data=struct.pack("<ff", 0.0, 0.5 * sign), is_extended_id=False))
        start = time.monotonic()
        tick_s = 0.001
        due = 0.0
        while True:
            now = time.monotonic()
            elapsed = now - start
            if elapsed >= self.seconds:
                break
            due = self.rate_hz * elapsed
            while self.sent < due:
                self.bus.send(frames[self.sent % 2])
                self.sent += 1
            time.sleep(tick_s)
        self.elapsed_s = time.monotonic() - start


@dataclass
class RxFigures:
    rate_hz: float
    sent: int
    handled: int
    send_rate_hz: float
    lags_s: list[float] = field(default_factory=list)

    @property
    def sustained(self) -> bool:
        return self.handled >= self.sent and percentile(self.lags_s, 0.99) < 2e-3


async def _drain(count: Callable[[], int], target: int, timeout_s: float) -> None:
    """Until ``count()`` reaches ``target`` (a frame counter, polled: the path under test has no event)."""
    deadline = time.monotonic() + timeout_s
    while count() < target and time.monotonic() < deadline:  # noqa: ASYNC110
        await asyncio.sleep(0.01)


async def rx_bare(rate_hz: float, seconds: float) -> RxFigures:
    channel = f"bench-rx-bare-{os.getpid()}-{rate_hz:.0f}"
    bus = can.Bus(interface="virtual", channel=channel)
    reader = can.AsyncBufferedReader()
    notifier = can.Notifier(bus, [reader], timeout=0.1, loop=asyncio.get_running_loop())
    offset_s = time.monotonic() - time.time()
    lags: list[float] = []

    async def read() -> None:
        while True:
            msg = await reader.get_message()
            lags.append(time.monotonic() - (msg.timestamp + offset_s))

    sender = FrameSender(channel, rate_hz, seconds)
    task = asyncio.create_task(read())
    sender.start()
    await asyncio.to_thread(sender.wait_sent)
    await _drain(lambda: len(lags), sender.sent, 5.0)
    task.cancel()
    notifier.stop()
    bus.shutdown()
    sender.join()
    return RxFigures(rate_hz, sender.sent, len(lags), sender.sent / max(sender.elapsed_s, 1e-9), lags)


async def rx_driver(rate_hz: float, seconds: float, tap: Any = None) -> RxFigures:
    """The daemon's CAN receive path: the ODrive link's dispatch and the wheel odometry behind it."""
    from drivers.odrive import AxisConfig, OdriveCanLink, WheelOdometry
    from service.config import CONFIG_DIR
    from service.tracking.types import Pose2D

    channel = f"bench-rx-driver-{os.getpid()}-{rate_hz:.0f}"
    link = OdriveCanLink(interface="virtual", channel=channel, bitrate=None,
                         dbc_path=CONFIG_DIR / "odrive_cansimple.dbc", left=AxisConfig(LEFT_NODE, 1),
                         right=AxisConfig(RIGHT_NODE, -1), gear_ratio=1.0, heartbeat_timeout_s=0.5, tap=tap)
    WheelOdometry(link, wheel_radius_m=0.1, track_width_m=0.5, initial_pose=Pose2D(0.0, 0.0, 0.0))
    lags: list[float] = []

    def on_estimate(side: str, pos_rad: float, vel_radps: float, t_s: float) -> None:
        lags.append(time.monotonic() - t_s)

    link.add_estimate_listener(on_estimate)  # after the odometry's: the lag includes its work
    async with link:
        task = asyncio.create_task(link.run())
        sender = FrameSender(channel, rate_hz, seconds)
        sender.start()
        await asyncio.to_thread(sender.wait_sent)
        await _drain(lambda: len(lags), sender.sent, 5.0)
        task.cancel()
        with _suppress_cancel():
            await task
    sender.join()
    return RxFigures(rate_hz, sender.sent, len(lags), sender.sent / max(sender.elapsed_s, 1e-9), lags)


def codec_figures(frames: int = 20000) -> None:
    """The codec's cost per frame: the layouts compiled from the DBC, beside cantools (the baseline)."""
    import struct

    from drivers.odrive import CanSimpleCodec
    from service.config import CONFIG_DIR

    codec = CanSimpleCodec.load(CONFIG_DIR / "odrive_cansimple.dbc")
    payloads = [bytearray(struct.pack("<ff", 0.001 * i, -0.5 + 1e-4 * i)) for i in range(frames)]
    message = codec.message(CMD_SET_INPUT_VEL)
    rows = []
    for name, work in (
        ("decode, cantools", lambda: [codec.decode_with_cantools(CMD_ENCODER_ESTIMATES, p) for p in payloads]),
        ("decode, layout", lambda: [codec.decode(CMD_ENCODER_ESTIMATES, p) for p in payloads]),
        ("encode, cantools", lambda: [
            can.Message(arbitration_id=LEFT_NODE << 5 | CMD_SET_INPUT_VEL, is_extended_id=False, data=message.encode(
                {"Input_Vel": 0.001 * i, "Input_Torque_FF": 0.0}, scaling=True, strict=True)) for i in range(frames)]),
        ("encode, layout", lambda: [codec.encode(LEFT_NODE, CMD_SET_INPUT_VEL, {"Input_Vel": 0.001 * i,
                                                                                 "Input_Torque_FF": 0.0})
                                    for i in range(frames)]),
    ):
        best = math.inf
        for _ in range(3):
            start = time.thread_time()
            work()
            best = min(best, (time.thread_time() - start) / frames)
        rows.append((name, best))
    print("   the codec per frame (Get_Encoder_Estimates in, Set_Input_Vel out; best of 3, thread CPU; both encodes "
          "include making the can.Message):")
    for i, (name, value) in enumerate(rows):
        print(f"   {name:<17} {1e6 * value:6.2f} us  {ratio(value, rows[i - i % 2][1])} of cantools")


def stage_rx(seconds: float) -> None:
    print("\n== CAN receive throughput: encoder estimates in, lag = frame timestamp to handling ==")
    codec_figures()
    print("   (sender, receive thread and event loop share this process and its GIL: the virtual bus is "
          "in-process; median of 3 runs by lag p99)")
    print(f"   {'rate/s':>8} {'path':>8} {'sent/s':>9} {'handled':>9} {'lag p50':>11} {'lag p99':>11} "
          f"{'lag max':>11}  p99 vs bare")
    best_bare = best_driver = 0.0
    fixed = [220.0, 1000.0, 4000.0]
    search = [8000.0, 12000.0, 16000.0, 24000.0, 32000.0, 48000.0]
    for rate in fixed + search:
        # Each path three times, interleaved; the run with the median lag p99 is shown (a shared machine
        # stalls now and then, for either path).
        runs: dict[str, list[RxFigures]] = {"bare": [], "daemon": []}
        for _ in range(3):
            runs["bare"].append(asyncio.run(rx_bare(rate, seconds)))
            runs["daemon"].append(asyncio.run(rx_driver(rate, seconds)))
        bare, driver = (sorted(runs[name], key=lambda f: percentile(f.lags_s, 0.99))[1] for name in ("bare", "daemon"))
        for name, figures in (("bare", bare), ("daemon", driver)):
            lags = figures.lags_s
            extra = ratio(percentile(driver.lags_s, 0.99), percentile(bare.lags_s, 0.99)) if name == "daemon" else ""
            print(f"   {rate:8.0f} {name:>8} {figures.send_rate_hz:9.0f} {figures.handled:9d} "
                  f"{ms(percentile(lags, 0.5))} {ms(percentile(lags, 0.99))} {ms(max(lags, default=math.nan))}  "
                  f"{extra}")
        if bare.sustained:
            best_bare = max(best_bare, bare.send_rate_hz)
        if driver.sustained:
            best_driver = max(best_driver, driver.send_rate_hz)
        if rate in search and not driver.sustained and not bare.sustained:
            break
    print(f"   highest rate sustained (all handled, lag p99 < 2 ms): daemon {best_driver:.0f}/s, bare "
          f"{best_bare:.0f}/s ({ratio(best_driver, best_bare)} of bare); target >= 10,000/s")


# --- MAVLink: relay, daemon and vehicle processes ------------------------------------------------------------------


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def mavlink_ids(data: bytes) -> list[int]:
    """Message ids of the MAVLink 1/2 frames in a datagram (header only, no decoding)."""
    ids: list[int] = []
    pos = 0
    while pos + 8 <= len(data):
        if data[pos] == 0xFD:
            ids.append(data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16)
            pos += 12 + data[pos + 1] + (13 if data[pos + 2] & 0x01 else 0)
        elif data[pos] == 0xFE:
            ids.append(data[pos + 5])
            pos += 8 + data[pos + 1]
        else:
            break
    return ids


class Relay:
    """Between the vehicle (which sends to ``vehicle_port``) and the daemon (listening on ``daemon_port``):
    forwards both ways and stamps LOCAL_POSITION_NED towards the daemon and SET_POSITION_TARGET_LOCAL_NED
    (or, for the echo, anything) coming back."""

    def __init__(self, vehicle_port: int, daemon_port: int, reply_ids: set[int] | None) -> None:
        self.vehicle_port = vehicle_port
        self.daemon_port = daemon_port
        self.reply_ids = reply_ids
        self.recording = False
        self.poses: list[float] = []
        self.replies: list[float] = []
        self.replies_seen = 0
        self._vehicle_addr: Any = None
        self._to_vehicle: asyncio.DatagramTransport | None = None
        self._to_daemon: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        relay = self

        class FromVehicle(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: Any) -> None:
                relay._vehicle_addr = addr
                assert relay._to_daemon is not None
                relay._to_daemon.sendto(data)
                if relay.recording and MAVLINK_MSG_ID_LOCAL_POSITION_NED in mavlink_ids(data):
                    relay.poses.append(time.monotonic())

        class FromDaemon(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: Any) -> None:
                now = time.monotonic()
                if relay._vehicle_addr is not None and relay._to_vehicle is not None:
                    relay._to_vehicle.sendto(data, relay._vehicle_addr)
                if relay.reply_ids is None or relay.reply_ids & set(mavlink_ids(data)):
                    relay.replies_seen += 1
                    if relay.recording:
                        relay.replies.append(now)

            def error_received(self, exc: Exception) -> None:
                pass

        self._to_vehicle, _ = await loop.create_datagram_endpoint(FromVehicle,
                                                                  local_addr=("127.0.0.1", self.vehicle_port))
        self._to_daemon, _ = await loop.create_datagram_endpoint(FromDaemon,
                                                                 remote_addr=("127.0.0.1", self.daemon_port))

    async def send_poses(self, rate_hz: float) -> None:
        """For the floor: LOCAL_POSITION_NED frames straight from here (one hop each way, as for the daemon)."""
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        frame = bytes(mav.local_position_ned_encode(0, 1.0, 2.0, 0.0, 0.5, 0.0, 0.0).pack(mav))
        assert self._to_daemon is not None
        next_s = time.monotonic()
        while True:
            next_s += 1.0 / rate_hz
            await asyncio.sleep(max(0.0, next_s - time.monotonic()))
            self._to_daemon.sendto(frame)
            if self.recording:
                self.poses.append(time.monotonic())

    def close(self) -> None:
        for transport in (self._to_vehicle, self._to_daemon):
            if transport is not None:
                transport.close()

    def latency(self) -> LatencyFigures:
        return pair_latency(self.poses, self.replies)


ECHO_SOURCE = """
import asyncio, sys
class Echo(asyncio.DatagramProtocol):
    def connection_made(self, transport): self.transport = transport
    def datagram_received(self, data, addr): self.transport.sendto(data, addr)
async def main():
    loop = asyncio.get_running_loop()
    await loop.create_datagram_endpoint(Echo, local_addr=("127.0.0.1", int(sys.argv[1])))
    await asyncio.Event().wait()
asyncio.run(main())
"""


class MavlinkRun:
    """``neurotrack sim --mavlink`` and ``neurotrack run`` (or the bare echo) as child processes."""

    def __init__(self, rate_hz: float, record_dir: Path | None, relay: bool, echo: bool = False,
                 live: bool = False) -> None:
        self.rate_hz = rate_hz
        self.live = live
        self.record_dir = record_dir
        self.echo = echo
        self.daemon_port = free_udp_port()
        self.vehicle_port = free_udp_port() if relay else self.daemon_port
        self.relay: Relay | None = None
        if relay:
            self.relay = Relay(self.vehicle_port, self.daemon_port,
                               None if echo else {MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED})
        self.daemon: subprocess.Popen[str] | None = None
        self.vehicle: subprocess.Popen[str] | None = None
        self._tmp = tempfile.TemporaryDirectory(prefix="bench-mavlink-")
        self._stderr_lines: list[str] = []
        self.tracking = threading.Event()
        self._pose_task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        if self.relay is not None:
            await self.relay.open()
        self._spawn()
        if self.echo:
            assert self.relay is not None
            self._pose_task = asyncio.create_task(self.relay.send_poses(40.0))
        assert self.daemon is not None
        deadline = time.monotonic() + 40.0
        while not self.tracking.is_set():
            if time.monotonic() > deadline or self.daemon.poll() is not None:
                raise RuntimeError("the MAVLink daemon did not start tracking:\n" + "".join(self._stderr_lines[-30:]))
            await asyncio.sleep(0.05)

    def _spawn(self) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if self.echo:
            self.daemon = subprocess.Popen([sys.executable, "-c", ECHO_SOURCE, str(self.daemon_port)], text=True,
                                           env=env)
            self.tracking.set()
        else:
            config = Path(self._tmp.name) / "daemon.yaml"
            config.write_text(mavlink_daemon_yaml(self.daemon_port, self.rate_hz, self.record_dir, self.live))
            self.daemon = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--config", str(config)],
                                           cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                           env=env)
            threading.Thread(target=self._read_stderr, daemon=True).start()
        if not self.echo:
            self.vehicle = subprocess.Popen(
                [sys.executable, "-m", "service.cli", "sim", "--mavlink", f"udpout:127.0.0.1:{self.vehicle_port}",
                 "--startup-delay", "0.5", "--log-level", "WARNING"],
                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True, env=env)

    def _read_stderr(self) -> None:
        assert self.daemon is not None and self.daemon.stderr is not None
        for line in self.daemon.stderr:
            self._stderr_lines.append(line)
            if "-> tracking" in line:
                self.tracking.set()

    def stop(self) -> None:
        if self._pose_task is not None:
            self._pose_task.cancel()
        for process in (self.daemon, self.vehicle):
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in (self.daemon, self.vehicle):
            if process is not None:
                try:
                    process.wait(15.0)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
        if self.relay is not None:
            self.relay.close()
        self._tmp.cleanup()


def pid_rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return math.nan


async def mavlink_cpu(rate_hz: float, record: bool, seconds: float, live: bool = False) -> tuple[float, float]:
    """(CPU fraction, resident MB) of the MAVLink daemon process."""
    with tempfile.TemporaryDirectory(prefix="bench-mavlink-rec-") as tmp:
        run = MavlinkRun(rate_hz, Path(tmp) if record else None, relay=False, live=live)
        try:
            await run.start()
            assert run.daemon is not None
            await asyncio.sleep(1.0)
            cpu0, t0 = pid_cpu_s(run.daemon.pid), time.monotonic()
            await asyncio.sleep(seconds)
            cpu1, t1 = pid_cpu_s(run.daemon.pid), time.monotonic()
            rss_mb = pid_rss_mb(run.daemon.pid)
        finally:
            run.stop()
    return (cpu1 - cpu0) / (t1 - t0), rss_mb


def sitl_cpu(seconds: float) -> tuple[float, float] | None:
    """(CPU fraction, messages received per second) of ``neurotrack run`` at 100 Hz with recording, against
    the real ArduPilot Rover SITL over TCP (found as the SITL tests find it); None when there is none."""
    if str(REPO) not in sys.path:
        sys.path.append(str(REPO))  # the SITL harness lives with the tests
    from tests.sitl.conftest import Sitl, _free_instance, sitl_folder

    folder = sitl_folder()
    if folder is None:
        return None
    with tempfile.TemporaryDirectory(prefix="bench-sitl-") as tmp:
        work = Path(tmp)
        sitl = Sitl(folder, work, "rover-skid", _free_instance())
        daemon: subprocess.Popen[str] | None = None
        try:
            sitl.start()
            sitl.wait_ready_then_real_time()
            data = json.loads(mavlink_daemon_yaml(0, 100.0, work / "logs"))
            data["mavlink"]["endpoint"] = sitl.daemon_endpoint
            config = work / "daemon.yaml"
            config.write_text(json.dumps(data))
            daemon = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--config", str(config)], cwd=REPO,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            assert daemon.stderr is not None
            for line in daemon.stderr:
                if "-> tracking" in line:
                    break
            threading.Thread(target=daemon.stderr.read, daemon=True).start()  # keep the pipe drained
            time.sleep(1.0)
            cpu0, t0 = pid_cpu_s(daemon.pid), time.monotonic()
            time.sleep(seconds)
            cpu1, t1 = pid_cpu_s(daemon.pid), time.monotonic()
        finally:
            if daemon is not None and daemon.poll() is None:
                daemon.send_signal(signal.SIGTERM)
                daemon.wait(20.0)
            sitl.stop()
        received = 0
        from mcap.reader import make_reader

        from service.recording.channels import raw_records

        for path in sorted((work / "logs").glob("*.mcap")):
            with path.open("rb") as f:
                for _, _, message in make_reader(f).iter_messages(topics=["/mavlink/rx"]):
                    received += sum(t0 <= record["t_monotonic_s"] <= t1
                                    for record in raw_records(json.loads(message.data), "/mavlink/rx"))
    return (cpu1 - cpu0) / (t1 - t0), received / (t1 - t0)


async def mavlink_loop(rate_hz: float, seconds: float) -> list[float]:
    """The MAVLink daemon's cycle times over ``seconds`` of tracking, read back from its own MCAP log."""
    with tempfile.TemporaryDirectory(prefix="bench-mavlink-loop-") as tmp:
        run = MavlinkRun(rate_hz, Path(tmp), relay=False)
        try:
            await run.start()
            await asyncio.sleep(1.0)
            t0 = time.monotonic()
            await asyncio.sleep(seconds)
            t1 = time.monotonic()
        finally:
            run.stop()
        return read_command_times(Path(tmp), t0, t1)


def read_command_times(directory: Path, t0: float, t1: float) -> list[float]:
    """The ``/wheels/command`` times while tracking between ``t0`` and ``t1``, from the MCAP files there."""
    from mcap.reader import make_reader

    times: list[float] = []
    for path in sorted(directory.glob("*.mcap")):
        with path.open("rb") as f:
            for _, _, message in make_reader(f).iter_messages(topics=["/wheels/command"]):
                record = json.loads(message.data)
                if record["state"] == "tracking" and t0 <= record["t_monotonic_s"] <= t1:
                    times.append(record["t_monotonic_s"])
    return sorted(times)


async def mavlink_latency(rate_hz: float, seconds: float, echo: bool) -> LatencyFigures:
    run = MavlinkRun(rate_hz, None, relay=True, echo=echo)
    try:
        await run.start()
        assert run.relay is not None
        await asyncio.sleep(1.0)
        run.relay.recording = True
        await asyncio.sleep(seconds)
        run.relay.recording = False
        return run.relay.latency()
    finally:
        run.stop()


# --- the stages -----------------------------------------------------------------------------------------------------


def cold_send_figures(samples: int = 200) -> None:
    """The MAVLink target's send path as each control cycle meets it: right after a 10 ms sleep (cold
    caches), this thread's CPU for one SET_POSITION_TARGET_LOCAL_NED made into a frame plus its tap
    fields, through pymavlink (``*_encode``, ``pack``, ``tap_fields``: the baseline) and through the
    daemon's :class:`drivers.mavlink.packing.FramePacker`; the two interleaved, medians. A tight loop
    of the same work (``hot``) shows how much of a cycle's cost is its start from cold."""
    import statistics

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from drivers.mavlink.link import tap_fields
    from drivers.mavlink.packing import FramePacker

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    packer = FramePacker(mavlink.MAVLink_set_position_target_local_ned_message)
    values = (1234, 1, 1, 8, 3527, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1)

    def by_pymavlink() -> None:
        msg = mav.set_position_target_local_ned_encode(*values)
        msg.pack(mav)
        tap_fields(msg)

    def by_packer() -> None:
        packer.pack(mav, values)
        dict(zip(packer.field_names, values, strict=True))

    paths = {"pymavlink": by_pymavlink, "FramePacker": by_packer}
    cold: dict[str, list[float]] = {name: [] for name in paths}
    for _ in range(samples):
        for name, work in paths.items():
            time.sleep(0.01)
            start = time.thread_time()
            work()
            cold[name].append(time.thread_time() - start)
    hot: dict[str, float] = {}
    for name, work in paths.items():
        start = time.thread_time()
        for _ in range(2000):
            work()
        hot[name] = (time.thread_time() - start) / 2000
    print("   MAVLink target frame + tap fields, thread CPU (cold: right after a 10 ms sleep, median of "
          f"{samples}; hot: a tight loop):")
    base = statistics.median(cold["pymavlink"])
    for name in paths:
        value = statistics.median(cold[name])
        print(f"   {name:<12} cold {1e6 * value:6.1f} us  {ratio(value, base)} of pymavlink   hot "
              f"{1e6 * hot[name]:5.1f} us")


def stage_cpu(seconds: float) -> None:
    print(f"\n== CPU of the daemon alone at 100 Hz, fraction of one core over {seconds:.0f} s of tracking ==")
    cold_send_figures()
    bare = run_child(["bare-loop", "100", str(seconds)])["cpu_fraction"]
    print(f"   baseline: a bare asyncio loop sleeping at 100 Hz     {100 * bare:6.2f} %")
    rows: list[tuple[str, float, str]] = []
    for record in (False, True):
        figures = run_child(["can-daemon", "100", "1" if record else "0", str(seconds), "cpu"])
        threads = ", ".join(f"{name} {100 * value:.2f} %" for name, value in sorted(figures["threads"].items())
                            if value >= 0.0005)
        rows.append((f"CAN, recording {'on' if record else 'off'}", figures["cpu_fraction"],
                     f"(simulator threads' {100 * figures['simulator_fraction']:.1f} % taken off; {threads})"))
    for record in (False, True):
        fraction, rss_mb = asyncio.run(mavlink_cpu(100.0, record, seconds))
        rows.append((f"MAVLink, recording {'on' if record else 'off'}", fraction,
                     f"(vehicle in its own process; daemon resident {rss_mb:.0f} MB)"))
    fraction, rss_mb = asyncio.run(mavlink_cpu(100.0, True, seconds, live=True))
    rows.append(("MAVLink, rec on + live view", fraction,
                 f"(the live view served, no client connected; daemon resident {rss_mb:.0f} MB)"))
    sitl = sitl_cpu(seconds)
    if sitl is None:
        print("   (no ArduPilot Rover SITL found for the row against the real autopilot: set NEUROTRACK_SITL)")
    else:
        rows.append(("MAVLink SITL, recording on", sitl[0],
                     f"(the real ArduPilot Rover over TCP, {sitl[1]:.0f} messages/s received)"))
    for name, fraction, note in rows:
        print(f"   {name:<27} {100 * fraction:6.2f} %  {ratio(fraction, bare)} of bare  "
              f"{ratio(fraction, 0.03)} of the 3 % target  {note}")
    print(f"   recording costs: CAN {ratio(rows[1][1], rows[0][1])}, MAVLink {ratio(rows[3][1], rows[2][1])} "
          "of recording off")


def print_latency(name: str, figures: LatencyFigures, floor: LatencyFigures) -> None:
    print(f"   {name:<22} p50 {ms(figures.p50)} p99 {ms(figures.p99)} max {ms(figures.max)}  "
          f"n={len(figures.samples)}  p50 {ratio(figures.p50, floor.p50)} of floor  "
          f"p99 {ratio(figures.p99, floor.p99)} of floor  superseded {figures.superseded}")


def stage_latency(seconds: float) -> None:
    print("\n== pose -> wire latency at 100 Hz (target: p50 <= 2x floor, p99 < 1 ms) ==")
    echo = run_child(["can-echo", str(seconds)])
    can_floor = LatencyFigures(echo["latency"], echo["superseded"])
    daemon = run_child(["can-daemon", "100", "0", str(seconds), "latency"])
    can_daemon = LatencyFigures(daemon["latency"], daemon["superseded"])
    print("   CAN (virtual bus stamps: right wheel's encoder estimate -> left Set_Input_Vel)")
    print_latency("bare asyncio echo", can_floor, can_floor)
    print_latency("daemon", can_daemon, can_floor)
    mav_floor = asyncio.run(mavlink_latency(100.0, seconds, echo=True))
    mav_daemon = asyncio.run(mavlink_latency(100.0, seconds, echo=False))
    print("   MAVLink over UDP loopback (relay stamps: LOCAL_POSITION_NED out -> SET_POSITION_TARGET_LOCAL_NED back)")
    print_latency("bare asyncio echo", mav_floor, mav_floor)
    print_latency("daemon", mav_daemon, mav_floor)


def loop_figures(times: Sequence[float], rate_hz: float) -> tuple[int, int, float, float, float]:
    """(cycles, missed periods, period p1, p99, std) from the cycles' start times.

    The schedule owes one cycle per period (a cycle that reacts to a fresh pose runs early in its period,
    one at its deadline at the end), so the periods between the first and the last cycle that hold no
    cycle are the misses: a late cycle makes the schedule skip whole periods."""
    period_s = 1.0 / rate_hz
    periods = [b - a for a, b in itertools.pairwise(times)]
    if not periods:
        return 0, 0, math.nan, math.nan, math.nan
    owed = round((times[-1] - times[0]) / period_s) + 1
    misses = max(0, owed - len(times))
    mean = sum(periods) / len(periods)
    std = math.sqrt(sum((p - mean) ** 2 for p in periods) / len(periods))
    return len(times), misses, percentile(periods, 0.01), percentile(periods, 0.99), std


def stage_loop(seconds: float) -> None:
    print("\n== loop rate with recording on: deadline misses and period spread ==")
    print("   CAN: a light stand-in for the axes on a thread of the daemon's process (it shares the GIL);\n"
          "   MAVLink: the vehicle in its own process, the cycle times read back "
          "from the daemon's MCAP log;\n   missed: periods without a cycle (the schedule skips the periods a "
          "late cycle overran); a cycle reacting to a pose runs early in its period, so periods spread up to 2x;\n"
          "   bare sleep: asyncio.sleep to each deadline, catching up late cycles back to back (it never skips, so\n"
          "   never misses by this count); bare schedule: the daemon's schedule and event loop with no work, which\n"
          "   skips like the daemon: its misses are what the machine's load alone costs, the daemon's baseline;\n"
          "   ... on epoll: the same on asyncio's default loop, whose epoll timeouts are whole milliseconds\n"
          "   rounded up (the daemon's loop waits to the microsecond: service.schedule.FineTimeoutSelector)")
    print(f"   {'rate':>6} {'loop':>14} {'cycles':>7} {'missed':>7} {'miss %':>7} {'period p1':>11} "
          f"{'period p99':>11} {'period std':>11}  misses vs bare schedule   (target at 1 kHz: < 0.1 %)")
    for rate in (100.0, 500.0, 1000.0):
        rows = [("bare sleep", run_child(["bare-loop", str(rate), str(seconds)])["command_times"]),
                ("bare schedule", run_child(["bare-schedule", str(rate), str(seconds)])["command_times"]),
                ("... on epoll", run_child(["bare-schedule-epoll", str(rate), str(seconds)])["command_times"]),
                ("CAN daemon", run_child(["can-daemon", str(rate), "1", str(seconds), "loop"])["command_times"]),
                ("MAVLink daemon", asyncio.run(mavlink_loop(rate, seconds)))]
        bare_misses = math.nan
        for name, times in rows:
            cycles, misses, p1, p99, std = loop_figures(times, rate)
            fraction = misses / max(cycles + misses, 1)
            if name == "bare schedule":
                bare_misses = fraction
            extra = (f"{ratio(fraction, bare_misses)}  ({100 * (fraction - bare_misses):+.2f} points)"
                     if name not in ("bare sleep", "bare schedule") else "")
            print(f"   {rate:6.0f} {name:>14} {cycles:7d} {misses:7d} {100 * fraction:6.2f}% "
                  f"{ms(p1)} {ms(p99)} {ms(std)}  {extra}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=15.0, help="measurement window of each CPU run")
    parser.add_argument("--only", default="cpu,rx,latency,loop", help="stages to run, comma separated")
    parser.add_argument("--child", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        kind, *rest = args.child
        if kind == "can-daemon":
            result = child_can_daemon(float(rest[0]), rest[1] == "1", float(rest[2]), rest[3])
        elif kind == "bare-loop":
            result = child_bare_loop(float(rest[0]), float(rest[1]))
        elif kind == "bare-schedule":
            result = child_bare_schedule(float(rest[0]), float(rest[1]))
        elif kind == "bare-schedule-epoll":
            result = child_bare_schedule(float(rest[0]), float(rest[1]), fine=False)
        elif kind == "can-echo":
            result = child_can_echo(float(rest[0]))
        else:
            raise SystemExit(f"unknown child {kind!r}")
        print(json.dumps(result))
        return 0
    stages = set(args.only.split(","))
    print(f"bench_daemon: python {sys.version.split()[0]}, {os.cpu_count()} cores, load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    short = max(3.0, args.seconds / 3.0)
    if "cpu" in stages:
        stage_cpu(args.seconds)
    if "rx" in stages:
        stage_rx(min(1.5, short))
    if "latency" in stages:
        stage_latency(short * 2)
    if "loop" in stages:
        stage_loop(short)
    return 0


if __name__ == "__main__":
    sys.exit(main())
