"""Review benchmark: peak memory and time per MB of log, streaming review against the one before it.

    python bench/bench_review.py [--gigabytes 1.0] [--baseline-megabytes 100] [--keep DIR | --reuse DIR]

1. Writes a daemon-like run (100 Hz steps, wheel feedback and commands, a
   state change a minute, recorder stats; zstd chunks as the daemon writes
   them, rotated at the default 512 MiB) of ``--gigabytes`` on disk, and a
   shorter one of ``--baseline-megabytes`` the same way.
2. Reviews each in a fresh process (``neurotrack review --no-plots --json``
   and, for the baseline, the review as it was before it streamed: the module
   at git commit 3256781, loaded from git) and prints their peak RSS and
   seconds per MB of log, and the ratios. The streaming review also reviews
   the large log with plots (decimated) to show what plotting a long run costs.

Targets: the large log reviewed in <= 300 MB RSS, and time per MB at most the old review's.
Prints figures, asserts nothing: the machine is shared, read the numbers with that in mind.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from service.recording import channels
from service.recording.recorder import Recorder
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, WheelFeedback, WheelSpeeds

OLD_REVIEW_COMMIT = "3256781"
PERIOD_S = 0.01
T0_NS = 1_800_000_000 * 10**9


def make_step(i: int) -> TrackerStep:
    t = i * PERIOD_S
    e = 0.3 * math.exp(-0.05 * (t % 600.0))
    return TrackerStep(
        t_s=t, dt_s=PERIOD_S, pose=Pose2D(math.cos(0.05 * t), math.sin(0.05 * t) + e, 0.05 * t),
        pose_measured_monotonic_s=1000.0 + t, desired=Pose2D(math.cos(0.05 * t), math.sin(0.05 * t), 0.05 * t),
        v_d_mps=1.0, w_d_radps=0.05, e_D_m=0.01 * math.sin(t), e_L_m=-e, e_theta_rad=0.02 * math.cos(t),
        v_s_mps=0.01 * e, beta_rad=0.02 * e, v_c_raw_mps=1.0 + e, w_c_raw_radps=0.05 + e, v_c_mps=1.0 + 0.5 * e,
        w_c_radps=0.05 + 0.5 * e, limited_by=("accel",) if (i // 500) % 7 == 0 else (),
        wheels=WheelSpeeds(9.9, 10.1), finished=False, controller="discrete")


def write_log(directory: Path, target_bytes: int) -> tuple[list[Path], float]:
    """A run of about ``target_bytes``: what the daemon writes per cycle, with lock-step log times."""
    started = time.perf_counter()
    recorder = Recorder(directory, backpressure=True, rotate_max_bytes=512 * 1024 * 1024,
                        rotate_max_duration_s=None, metadata={channels.METADATA_CONFIG: {
                            "yaml": "rover: {wheel_radius_m: 0.1, track_width_m: 0.5}\n", "source": "bench"}})
    with recorder:
        recorder.write(channels.TOPIC_PLANNED_PATH, channels.planned_path_message(
            [(math.cos(a / 50), math.sin(a / 50)) for a in range(315)], T0_NS), T0_NS)
        recorder.write_state(999.0, "arming", "tracking", "armed", log_time_ns=T0_NS)
        i = 0
        while True:
            t_ns = T0_NS + i * 10_000_000
            step = make_step(i)
            recorder.write_step(step, log_time_ns=t_ns)
            recorder.write_feedback(WheelFeedback(WheelSpeeds(9.8, 10.2), 0.1 * i, 0.1 * i, 1000.0 + i * PERIOD_S),
                                    log_time_ns=t_ns)
            recorder.write(channels.TOPIC_WHEEL_COMMAND, {
                "t_monotonic_s": 1000.0 + i * PERIOD_S, "state": "tracking", "v_mps": step.v_c_mps,
                "w_radps": step.w_c_radps, "left_radps": 9.9, "right_radps": 10.1}, t_ns)
            if i % 6000 == 5999:
                recorder.write_state(1000.0 + i * PERIOD_S, "tracking", "tracking", "checkpoint", log_time_ns=t_ns)
            i += 1
            if i % 20000 == 0 and recorder.stats().bytes_written >= target_bytes:
                break
    return recorder.files, time.perf_counter() - started


_CHILD = r"""
import json, resource, sys, time
from pathlib import Path
mode, out_dir, *paths = sys.argv[1:]
started = time.perf_counter()
if mode == "old":
    import importlib.util
    spec = importlib.util.spec_from_file_location("old_review", out_dir + "/old_review.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["old_review"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    result = module.review([Path(p) for p in paths], write_plots=False)
    steps = len(result.run.steps)
else:
    from service.recording.review import review
    result = review([Path(p) for p in paths], write_plots=(mode == "plots"), out_dir=Path(out_dir) / "review")
    steps = result.run.steps
print(json.dumps({"seconds": time.perf_counter() - started, "steps": steps,
                  "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def review_in_child(mode: str, work: Path, files: list[Path]) -> dict[str, float]:
    done = subprocess.run([sys.executable, "-c", _CHILD, mode, str(work), *map(str, files)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"review ({mode}) failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gigabytes", type=float, default=1.0)
    parser.add_argument("--baseline-megabytes", type=float, default=100.0)
    parser.add_argument("--keep", type=Path, default=None, help="write the logs here and keep them")
    parser.add_argument("--reuse", type=Path, default=None,
                        help="review the logs a run with --keep left in this folder (its small/ and large/)")
    args = parser.parse_args()
    with contextlib.ExitStack() as stack:
        work = args.reuse or Path(stack.enter_context(tempfile.TemporaryDirectory(dir=args.keep)))
        old = subprocess.run(["git", "show", f"{OLD_REVIEW_COMMIT}:service/recording/review.py"],
                             check=True, capture_output=True, text=True, cwd=Path(__file__).resolve().parent).stdout
        (work / "old_review.py").write_text(old)
        if args.reuse:
            small, small_s = sorted((work / "small").glob("*.mcap")), math.nan
            large, large_s = sorted((work / "large").glob("*.mcap")), math.nan
        else:
            small, small_s = write_log(work / "small", int(args.baseline_megabytes * 1024 * 1024))
            large, large_s = write_log(work / "large", int(args.gigabytes * 1024**3))
        small_mb = sum(f.stat().st_size for f in small) / 1e6
        large_mb = sum(f.stat().st_size for f in large) / 1e6
        print(f"logs: baseline {small_mb:.0f} MB in {len(small)} file(s) (written in {small_s:.0f} s); "
              f"large {large_mb:.0f} MB in {len(large)} file(s) (written in {large_s:.0f} s)")
        rows = [
            ("old review (3256781), baseline log", review_in_child("old", work, small), small_mb),
            ("streaming review, baseline log", review_in_child("new", work, small), small_mb),
            ("streaming review, large log", review_in_child("new", work, large), large_mb),
            ("streaming review + plots, large log", review_in_child("plots", work, large), large_mb),
        ]
        print(f"{'review':40s} {'MB':>7s} {'steps':>9s} {'s':>7s} {'s/MB':>7s} {'peak RSS MB':>12s}")
        for name, figures, mb in rows:
            print(f"{name:40s} {mb:7.0f} {figures['steps']:9.0f} {figures['seconds']:7.1f} "
                  f"{figures['seconds'] / mb:7.3f} {figures['max_rss_mb']:12.0f}")
        old_s_per_mb = rows[0][1]["seconds"] / small_mb
        new_s_per_mb = rows[2][1]["seconds"] / large_mb
        print(f"target: large log RSS {rows[2][1]['max_rss_mb']:.0f} MB (<= 300 MB), with plots "
              f"{rows[3][1]['max_rss_mb']:.0f} MB")
        print(f"target: time per MB, streaming (large) / old (baseline) = {new_s_per_mb / old_s_per_mb:.2f} (<= 1.0)")
        print(f"old review RSS per MB of log: {rows[0][1]['max_rss_mb'] / small_mb:.1f} MB/MB "
              f"(a {large_mb:.0f} MB log would need about {rows[0][1]['max_rss_mb'] / small_mb * large_mb:.0f} MB)")


if __name__ == "__main__":
    main()
