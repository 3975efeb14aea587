"""Recorder benchmark: throughput, and what recording costs a 100 Hz asyncio control loop.

    python bench/bench_recorder.py [--seconds 10] [--steps 20000]

1. Throughput, per compression: ``--steps`` control steps (four messages each)
   written as fast as the caller can, until ``close()`` has finished the file;
   the caller's cost per ``write_step``; bytes per step.
2. A simulated 100 Hz control loop on asyncio (absolute schedule, like the
   daemon's), for ``--seconds`` with the recorder off and then on. Each cycle
   does a step's worth of arithmetic; with the recorder on it also writes
   what the daemon writes per cycle: a step, wheel feedback, two CAN frames
   each way, and a log line a second. Printed: the wake-up lateness (period
   error) p50/p99/max, deadline misses (waking after the next cycle was due),
   cycles later than 1 ms, the on/off ratios, and the process CPU time (which
   a busy machine disturbs far less than it disturbs wake-up times).

3. The writer thread's CPU per control cycle: a 100 Hz daemon's records of one cycle (a step, the
   wheel command and feedback, two CAN frames each way on the raw tap), taken twenty cycles at a
   time as the thread takes them, encoded and written on this thread (``time.thread_time``, which a
   busy machine disturbs little), through the project's MCAP writer
   (:class:`service.recording.message_writer.MessageWriter`) and, as the baseline, ``mcap``'s own
   ``Writer``; the median of three interleaved runs each.

Prints figures, asserts nothing: the machine is shared, read the numbers with that in mind.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

from service.recording import run_files, writer_thread
from service.recording.recorder import Compression, Recorder
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, WheelFeedback, WheelSpeeds

PERIOD_S = 0.01


def make_step(i: int) -> TrackerStep:
    t = i * PERIOD_S
    return TrackerStep(
        t_s=t, dt_s=PERIOD_S, pose=Pose2D(math.cos(t), math.sin(t), t), pose_measured_monotonic_s=t,
        desired=Pose2D(math.cos(t), math.sin(t) + 0.01, t), v_d_mps=1.0, w_d_radps=1.0, e_D_m=0.01,
        e_L_m=-0.02, e_theta_rad=0.003, v_s_mps=0.1, beta_rad=0.02, v_c_raw_mps=1.1, w_c_raw_radps=1.05,
        v_c_mps=1.0, w_c_radps=1.0, limited_by=(), wheels=WheelSpeeds(12.5, 7.5), finished=False,
        controller="discrete",
    )


def throughput(directory: Path, compression: Compression, steps: int) -> None:
    recorder = Recorder(directory / compression, compression=compression, queue_max_messages=steps + 100,
                        recover_on_start=False)
    prepared = [make_step(i) for i in range(steps)]
    recorder.open()
    start = time.perf_counter()
    for step in prepared:
        recorder.write_step(step)
    enqueued = time.perf_counter()
    recorder.close()
    done = time.perf_counter()
    stats = recorder.stats()
    size = sum(f.stat().st_size for f in recorder.files)
    print(f"  {compression:>5}: {stats.messages_written / (done - start):9.0f} messages/s "
          f"({steps / (done - start):7.0f} steps/s), caller {1e6 * (enqueued - start) / steps:5.1f} us/step, "
          f"{size / steps:6.1f} bytes/step on disk, dropped {stats.messages_dropped}")


def cycle_records(k: int) -> list[writer_thread.Item]:
    """What a 100 Hz CAN daemon queues for the writer in one cycle, as queue items."""
    t = 1000.0 + k * PERIOD_S
    now_ns = time.time_ns()
    items: list[writer_thread.Item] = [
        (writer_thread.KIND_STEP, "/tracker/step", make_step(k), now_ns, 4),
        (writer_thread.KIND_MESSAGE, "/wheels/command", {"t_monotonic_s": t, "state": "tracking", "v_mps": 0.31234,
                                                          "w_radps": 0.21234, "left_radps": 2.51234,
                                                          "right_radps": 3.51234}, now_ns, 1),
        (writer_thread.KIND_MESSAGE, "/wheels/feedback", {
            "measured_monotonic_s": t, "speeds": {"left_radps": 2.4123, "right_radps": 3.6123},
            "left_pos_rad": 1.0 + t, "right_pos_rad": 2.0 + t}, now_ns, 1),
    ]
    for side in (0, 1):
        items.append((writer_thread.KIND_MESSAGE, "/can/rx", {
            "t_monotonic_s": t, "lag_s": 0.000123, "arbitration_id": side << 5 | 0x09, "dlc": 8,
            "data_hex": "0000803f0000803f", "is_error_frame": False, "is_remote_frame": False, "node_id": side,
            "name": "Get_Encoder_Estimates", "signals": {"Pos_Estimate": 1.2345 + t, "Vel_Estimate": -0.51234}},
            now_ns, 1))
        items.append((writer_thread.KIND_MESSAGE, "/can/tx", {
            "t_monotonic_s": t, "arbitration_id": side << 5 | 0x0D, "dlc": 8, "data_hex": "0000803f00000000",
            "is_error_frame": False, "is_remote_frame": False, "node_id": side, "name": "Set_Input_Vel",
            "signals": {"Input_Vel": 0.81234, "Input_Torque_FF": 0.0}}, now_ns, 1))
    return items


def writer_cpu_per_cycle(directory: Path, cycles: int) -> float:
    """Seconds of this thread's CPU per cycle's records, taken and written as the writer thread does."""
    recorder = Recorder(directory, recover_on_start=False)
    recorder.open()
    writer = recorder._writer  # the writer thread is stopped at once; its work is done on this thread
    writer.stop()
    writer.join()
    opened = recorder._run_files.open(1)
    prepared = [cycle_records(k) for k in range(cycles)]
    yields = writer_thread.time.sleep
    writer_thread.time.sleep = lambda _s: None  # type: ignore[assignment]  # no GIL to hand over here
    try:
        start = time.thread_time()
        for look in range(0, cycles, 20):
            for records in prepared[look:look + 20]:
                writer.queue.extend(records)
            while writer.queue:
                writer._take_batch(opened, None)
        opened.flush()
        spent = time.thread_time() - start
    finally:
        writer_thread.time.sleep = yields  # type: ignore[assignment]
    opened.finish()
    return spent / cycles


def writer_figures(directory: Path, cycles: int = 3000) -> None:
    from mcap.writer import Writer

    print(f"writer thread CPU per 100 Hz control cycle's records ({cycles} cycles, 20 per look, median of 3):")
    runs: dict[str, list[float]] = {"mcap Writer": [], "MessageWriter": []}
    ours = run_files.MessageWriter
    for i in range(3):
        for name in runs:
            run_files.MessageWriter = Writer if name == "mcap Writer" else ours  # type: ignore[misc]
            try:
                runs[name].append(writer_cpu_per_cycle(directory / f"writer-{name.replace(' ', '')}-{i}", cycles))
            finally:
                run_files.MessageWriter = ours  # type: ignore[misc]
    base = statistics.median(runs["mcap Writer"])
    for name, values in runs.items():
        value = statistics.median(values)
        print(f"  {name:>13}: {1e6 * value:6.1f} us per cycle ({100 * value / PERIOD_S:.2f} % of a core at 100 Hz), "
              f"{value / base:4.2f}x of mcap's Writer")


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


async def control_loop(seconds: float, recorder: Recorder | None) -> list[float]:
    """Lateness of each wake-up against its absolute deadline, seconds."""
    loop = asyncio.get_running_loop()
    log = logging.getLogger("bench.control")
    cycles = round(seconds / PERIOD_S)
    lateness: list[float] = []
    start = loop.time() + 0.05
    acc = 0.0
    for k in range(cycles):
        deadline = start + k * PERIOD_S
        delay = deadline - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        woke = loop.time()
        lateness.append(woke - deadline)
        # a control step's worth of arithmetic
        for j in range(200):
            acc += math.sin(j * 0.001 + k) * math.exp(-j * 1e-3)
        if recorder is not None:
            t_mono = time.monotonic()
            recorder.write_step(make_step(k))
            recorder.write_feedback(WheelFeedback(WheelSpeeds(12.4, 7.6), 1.0 * k, 0.6 * k, t_mono))
            for side in (1, 2):
                recorder.tap("/can/tx", {"t_monotonic_s": t_mono, "arbitration_id": side << 5 | 0x0D, "dlc": 8,
                                         "data_hex": "0000803f00000000", "is_error_frame": False,
                                         "is_remote_frame": False, "node_id": side, "name": "Set_Input_Vel"})
                recorder.tap("/can/rx", {"t_monotonic_s": t_mono, "arbitration_id": side << 5 | 0x09, "dlc": 8,
                                         "data_hex": "0000803f0000803f", "is_error_frame": False,
                                         "is_remote_frame": False, "node_id": side, "name": "Get_Encoder_Estimates",
                                         "signals": {"Pos_Estimate": 1.0, "Vel_Estimate": 1.0}})
            if k % 100 == 0:
                log.info("cycle %d", k)
    return lateness


def report(name: str, lateness: list[float]) -> dict[str, float]:
    figures = {
        "p50_ms": 1e3 * statistics.median(lateness),
        "p99_ms": 1e3 * _percentile(lateness, 0.99),
        "max_ms": 1e3 * max(lateness),
        "misses": float(sum(1 for x in lateness if x > PERIOD_S)),
        "late_1ms": float(sum(1 for x in lateness if x > 1e-3)),
    }
    print(f"  recorder {name:>3}: period error p50 {figures['p50_ms']:6.3f} ms, p99 {figures['p99_ms']:6.3f} ms, "
          f"max {figures['max_ms']:7.3f} ms; deadline misses {figures['misses']:.0f}/{len(lateness)}, "
          f"> 1 ms late {figures['late_1ms']:.0f}")
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each control-loop run")
    parser.add_argument("--steps", type=int, default=20000, help="steps for the throughput run")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-recorder-") as tmp:
        directory = Path(tmp)
        writer_figures(directory)
        print(f"throughput ({args.steps} steps = {4 * args.steps} messages, until close() returns):")
        for compression in ("zstd", "lz4", "none"):
            throughput(directory, compression, args.steps)

        print(f"100 Hz asyncio control loop, {args.seconds:.0f} s each:")
        cpu_start = time.process_time()
        off = report("off", asyncio.run(control_loop(args.seconds, None)))
        cpu_off = time.process_time() - cpu_start
        recorder = Recorder(directory / "loop", recover_on_start=False)
        handler = recorder.log_handler()
        logging.getLogger().setLevel(logging.INFO)
        with recorder:
            logging.getLogger().addHandler(handler)
            try:
                cpu_start = time.process_time()
                on = report("on", asyncio.run(control_loop(args.seconds, recorder)))
            finally:
                logging.getLogger().removeHandler(handler)
        cpu_on = time.process_time() - cpu_start  # includes the writer thread's closing work
        stats = recorder.stats()
        print(f"  recorder on wrote {stats.messages_written} messages ({stats.bytes_written} bytes), "
              f"dropped {stats.messages_dropped}")
        print(f"  process CPU: off {100 * cpu_off / args.seconds:.1f} % of one core, "
              f"on {100 * cpu_on / args.seconds:.1f} % (recording costs "
              f"{1e6 * (cpu_on - cpu_off) / max(stats.messages_written, 1):.1f} us of CPU per message)")
        for key in ("p50_ms", "p99_ms", "max_ms"):
            ratio = on[key] / off[key] if off[key] > 0 else math.inf
            print(f"  ratio on/off {key[:-3]}: {ratio:5.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
