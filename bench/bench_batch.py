"""The batch simulator's speed, against the scalar runner in the same process.

Prints:

1. the scalar lock-step runner (sim/scenario.py) on paper-discrete: simulated time over wall time,
   best of 5 (target >= 1000x real time), and its steps per second: the baseline;
2. the batch runner (sim/batch.py) on the first 4 s of paper-discrete (section V's reference, the
   ideal plant) for N = 1 ... 100,000 candidates: candidate-steps per second (candidate-steps =
   candidates x 10 ms steps; target >= 10 million on one core) and the ratio to the scalar baseline,
   and the same per second of CPU time (less moved by the load of a shared machine);
3. the same on the daemon's own setting: the planned reference (speed profile) on the demo loop,
   the realistic plant (50 ms lag, wheel limits, slip, encoder noise, odometry);
4. with ``--tune``: ``neurotrack tune`` on config/rover-can.yaml (target: >= 10,000 candidates x
   the benchmark paths in under a minute), its wall and CPU time (the CPU time moves less with the
   load of a shared machine) and candidate-steps per second.

numpy runs on one thread here (``OPENBLAS_NUM_THREADS=1`` is set below before numpy loads; the batch
math is element-wise and uses no BLAS anyway). Run: python bench/bench_batch.py [--tune]
[--max-n 100000]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import bisect
import dataclasses
import itertools
import math
import time
from pathlib import Path

from service.config import CONFIG_DIR, load_daemon_config, load_waypoints
from service.scenarios import shipped_scenario
from service.tracking.control import DiscretePathController, NeurodynamicGains, ShuntingParams
from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath
from service.tracking.speed_profile import ProfileLimits
from service.tracking.types import Pose2D
from sim.batch import batch_run_of, run_batch
from sim.plant import PlantParams
from sim.scenario import Scenario, run_scenario

WINDOW_S = 4.0


def bare_paper_discrete(points: list[tuple[float, float]], v0_mps: float, tau_s: float, tau2_m: float,
                        k2: float, k3: float, A: float, B: float, D: float, start: Pose2D, dt_s: float,
                        duration_s: float, goal_tolerance_m: float) -> tuple[int, float, float, float]:
    """The scalar runner's paper-discrete run as bare floats, no records, no checks: the desired
    point along the polyline with section V's ramps, the robot's closest point on it, (3), the
    neurons (29)-(30), (27)-(28), the ideal plant's exact arc, and the cross-track error against the
    path with the per-step velocity change. A floor for what the runner's own work costs in Python.
    Returns (steps, final x, final y, cross-track max)."""
    segments = [(a[0], a[1], (b[0] - a[0]) / math.dist(a, b), (b[1] - a[1]) / math.dist(a, b), math.dist(a, b))
                for a, b in itertools.pairwise(points)]
    starts = [0.0]
    for *_, length in segments[:-1]:
        starts.append(starts[-1] + length)
    headings = [math.atan2(uy, ux) for _, _, ux, uy, _ in segments]
    total_m = math.fsum(length for *_, length in segments)
    x, y, theta = start.x_m, start.y_m, start.theta_rad
    s_d = s_robot = v_r = v_s = beta = e_D_held = e_theta_held = v_prev = w_prev = 0.0
    robot_segment = 0
    xt_max = sum_sq = max_dv = 0.0
    n_steps = math.floor(duration_s / dt_s + 1e-9)
    k = 0
    for k in range(n_steps + 1):
        t = k * dt_s
        dt = 0.0 if k == 0 else dt_s
        s_d = min(total_m, s_d + v_r * dt)
        last = max(bisect.bisect_right(starts, s_d) - 1, robot_segment)
        best_sq = math.inf
        for i in range(robot_segment, last + 1):  # the robot's closest point, and its distance
            ax, ay, ux, uy, length = segments[i]
            along = min(max((x - ax) * ux + (y - ay) * uy, 0.0), length)
            dx, dy = x - ax - along * ux, y - ay - along * uy
            if dx * dx + dy * dy < best_sq:
                best_sq, s_robot, robot_segment = dx * dx + dy * dy, starts[i] + along, i
        if min(total_m - s_d, total_m - s_robot) < 0.01:
            s_d = total_m
        v_r = v0_mps * (1.0 - math.exp(-t / tau_s)) * (1.0 - math.exp(-(total_m - s_robot) / tau2_m))
        i = max(bisect.bisect_right(starts, s_d) - 1, 0)
        ax, ay, ux, uy, length = segments[i]
        along = min(s_d - starts[i], length)
        x_d, y_d, theta_d = ax + along * ux, ay + along * uy, headings[i]
        cos_c, sin_c = math.cos(theta), math.sin(theta)  # (3)
        e_D = cos_c * (x_d - x) + sin_c * (y_d - y)
        e_L = -sin_c * (x_d - x) + cos_c * (y_d - y)
        e_theta = (theta_d - theta + math.pi) % (2.0 * math.pi) - math.pi
        for u in (e_D_held, e_theta_held):  # (29)-(30), exact over the step with the input held
            excitation, inhibition = max(u, 0.0), max(-u, 0.0)
            rate = A + excitation + inhibition
            x_inf = (B * excitation - D * inhibition) / rate
            if u is e_D_held:
                v_s = x_inf + (v_s - x_inf) * math.exp(-rate * dt)
            else:
                beta = x_inf + (beta - x_inf) * math.exp(-rate * dt)
        e_D_held, e_theta_held = e_D, e_theta
        v_c = v_s + v_r * math.cos(beta)  # (27)
        w_c = k2 * v_r * e_L + k3 * v_r * math.sin(beta)  # (28), w_d = 0 on a polyline
        xt_max, sum_sq = max(xt_max, math.sqrt(best_sq)), sum_sq + best_sq
        max_dv = max(max_dv, abs(v_c - v_prev))
        # Arrived: the reference finished, near the goal, this command and the wheels' (the last one's) at rest.
        if (s_d >= total_m and math.hypot(points[-1][0] - x, points[-1][1] - y) < goal_tolerance_m
                and abs(v_c) < 1e-3 and abs(v_prev) < 1e-3 and abs(w_prev) < 1e-3):
            break
        v_prev, w_prev = v_c, w_c
        half = 0.5 * w_c * dt_s  # the ideal plant: the exact arc of (2)
        chord = 1.0 - half * half / 6.0 if abs(half) < 1e-6 else math.sin(half) / half
        x, y = x + v_c * dt_s * chord * math.cos(theta + half), y + v_c * dt_s * chord * math.sin(theta + half)
        theta = (theta + 2.0 * half + math.pi) % (2.0 * math.pi) - math.pi
    return k + 1, x, y, xt_max


def scalar_baseline() -> tuple[float, float, float]:
    """(x real time, steps/s) of the scalar runner on paper-discrete, best of 5; and its time over
    the bare-float loop's (:func:`bare_paper_discrete`), timed interleaved with it."""
    best_s, bare_s, steps, simulated = float("inf"), float("inf"), 0, 0.0
    points = load_waypoints(CONFIG_DIR / "paths" / "paper-discrete.yaml")
    for _ in range(5):
        scenario = shipped_scenario("paper-discrete")
        started = time.perf_counter()
        result = run_scenario(scenario)
        best_s = min(best_s, time.perf_counter() - started)
        steps, simulated = len(result.steps), result.steps[-1].t_s
        started = time.perf_counter()
        bare = bare_paper_discrete(points, 1.0, 0.5, 0.5, 2.0, 2.0, 10.0, 3.0, 3.0, scenario.initial_pose,
                                   scenario.dt_s, scenario.duration_s, scenario.goal_tolerance_m)
        bare_s = min(bare_s, time.perf_counter() - started)
    rest = result.true_poses[-1]
    print(f"bare-float loop of the same run: {bare[0]} steps (runner {steps}), ends "
          f"{math.hypot(bare[1] - rest.x_m, bare[2] - rest.y_m):.1e} m from the runner's end, cross-track max "
          f"{bare[3]:.4f} m (runner {result.metrics['path_cross_track_max_m']:.4f} m)")
    return simulated / best_s, steps / best_s, best_s / bare_s


def planned_demo() -> Scenario:
    limits = RoverLimits(max_speed_mps=1.2, max_turn_rate_radps=2.5, max_wheel_speed_radps=15.0, max_accel_mps2=2.0,
                         max_ang_accel_radps2=6.0, wheel_radius_m=0.1, track_width_m=0.5)
    points = load_waypoints(CONFIG_DIR / "paths" / "demo.yaml")
    reference = PlannedWaypointPath(points, 1.0, 0.5, ProfileLimits.from_rover(limits, 1.0, 0.05, 0.05))
    plant = PlantParams(wheel_radius_m=0.1, track_width_m=0.5, motor_time_constant_s=0.05, max_wheel_speed_radps=15.0,
                        max_wheel_accel_radps2=25.0, slip_fraction=0.01, slip_std=0.005, encoder_counts_per_rev=4096,
                        encoder_noise_rad=0.0005, seed=1)
    return Scenario(name="planned-demo", reference=reference,
                    controller=DiscretePathController(NeurodynamicGains(2.0, 6.0, ShuntingParams(5.0, 3.0, 3.0))),
                    limits=limits, plant=plant, initial_pose=Pose2D(*points[0], 0.0), dt_s=0.01, duration_s=60.0,
                    goal_tolerance_m=0.05, odometry=True)


def batch_rate(make: object, n: int) -> tuple[float, float]:
    """Candidate-steps per second of wall time and of CPU time (the CPU time moves less with the
    load of a shared machine) of N identical candidates over the first WINDOW_S seconds, best of 3
    (of 1 for the largest N)."""
    assert callable(make)
    best, best_cpu = 0.0, 0.0
    for _ in range(3 if n <= 10_000 else 1):
        run = dataclasses.replace(batch_run_of(make(), n), duration_s=WINDOW_S)
        started, cpu_started = time.perf_counter(), time.process_time()
        result = run_batch(run)
        elapsed, cpu_s = time.perf_counter() - started, time.process_time() - cpu_started
        best = max(best, result.candidate_steps / elapsed)
        best_cpu = max(best_cpu, result.candidate_steps / max(cpu_s, 1e-9))
    return best, best_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tune", action="store_true", help="also time neurotrack tune on config/rover-can.yaml")
    parser.add_argument("--candidates", type=int, default=10_000, help="for --tune (default 10000)")
    parser.add_argument("--max-n", type=int, default=100_000, help="largest batch (default 100000)")
    args = parser.parse_args()

    print("load average (1, 5, 15 min): {:.2f} {:.2f} {:.2f} on {} cores".format(*os.getloadavg(), os.cpu_count()))
    realtime, scalar_steps_per_s, over_bare = scalar_baseline()
    print(f"scalar runner, paper-discrete: {realtime:7.0f}x real time ({scalar_steps_per_s / 1e3:.1f} k steps/s), "
          f"target >= 1000x: {'met' if realtime >= 1000 else f'missed by {1000 / realtime:.2f}x'}; "
          f"{over_bare:.2f}x the bare-float loop's time (the bare loop: {realtime * over_bare:.0f}x real time)")
    print()
    sizes = [n for n in (1, 10, 100, 1_000, 10_000, 100_000) if n <= args.max_n]
    def paper_discrete() -> Scenario:
        return shipped_scenario("paper-discrete")

    for title, make in (("paper-discrete (section V reference, ideal plant)", paper_discrete),
                        ("demo loop, planned reference, realistic plant + odometry", planned_demo)):
        print(f"batch runner, {title}, first {WINDOW_S:g} s:")
        print(f"{'N':>8} {'M cand-steps/s':>15} {'x scalar':>10} {'(per CPU s)':>12}")
        best_n, best_rate = 1, 0.0
        for n in sizes:
            rate, cpu_rate = batch_rate(make, n)
            if rate > best_rate:
                best_n, best_rate = n, rate
            print(f"{n:>8} {rate / 1e6:>15.4f} {rate / scalar_steps_per_s:>10.2f} {cpu_rate / 1e6:>12.4f}")
        verdict = "met" if best_rate >= 10e6 else f"missed by {10e6 / best_rate:.1f}x"
        bare_steps_per_s = scalar_steps_per_s * over_bare
        over_bare_verdict = "met" if best_rate >= 20 * bare_steps_per_s else "missed"
        print(f"best: {best_rate / 1e6:.2f} M candidate-steps/s at N = {best_n}; target >= 10 M: {verdict}; "
              f"{best_rate / bare_steps_per_s:.1f}x the bare-float scalar loop of this run "
              f"({bare_steps_per_s / 1e6:.2f} M steps/s), target >= 20x: {over_bare_verdict}")
        print()

    if args.tune:
        from service.tune import benchmark_paths, tune
        config, _, _ = load_daemon_config(Path(CONFIG_DIR / "rover-can.yaml"))
        started, cpu_started = time.perf_counter(), time.process_time()
        result, *_ = tune(config, "config/rover-can.yaml", benchmark_paths(), args.candidates, 0, None, None, False)
        elapsed, cpu_s = time.perf_counter() - started, time.process_time() - cpu_started
        print(f"neurotrack tune config/rover-can.yaml: {result.candidates_evaluated} candidates x "
              f"{len(result.paths)} paths ({result.ruled_out_early} stopped part-way as hopeless) + "
              f"{len(result.variations)} variations of the finalists: {elapsed:.1f} s ({cpu_s:.1f} s of CPU), "
              f"{result.candidate_steps / 1e6:.1f} M candidate-steps at "
              f"{result.candidate_steps / elapsed / 1e6:.2f} M/s "
              f"({result.candidate_steps / elapsed / scalar_steps_per_s:.1f}x the scalar runner's steps/s); "
              f"target < 60 s: {'met' if elapsed < 60 else f'missed by {elapsed / 60:.1f}x'}")


if __name__ == "__main__":
    main()
