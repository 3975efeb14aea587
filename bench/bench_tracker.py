"""Benchmark the tracking core; prints figures, asserts nothing.

- Cost of one tracker step (reference + local error + controller + limits +
  wheel speeds) for each controller, and the ratio to backstepping measured in
  the same process, interleaved, best of several rounds.
- Scenario throughput: simulated seconds per wall second at 100 Hz.

Run: python bench/bench_tracker.py [--rounds N]
"""

from __future__ import annotations

import argparse
import time

from service.config import CONFIG_DIR, ControllerConfig, build_reference, find_scenario, load_scenario
from service.scenarios import shipped_scenario
from service.tracking.tracker import Tracker
from service.tracking.types import Pose2D
from sim.scenario import run_scenario

STEPS = 20_000
DT_S = 0.01


def time_tracker_steps(kind: str) -> float:
    """Seconds per tracker step on the realistic discrete path (limits on), pose held fixed."""
    config = load_scenario(find_scenario("realistic-discrete"))
    tracker = Tracker(build_reference(config.reference, CONFIG_DIR / "scenarios"),
                      ControllerConfig(kind=kind).build(), config.rover.rover_limits())  # type: ignore[arg-type]
    pose = Pose2D(5.1, 5.05, 0.1)
    start = time.perf_counter()
    for k in range(STEPS):
        tracker.step(k * DT_S, pose, k * DT_S)
    return (time.perf_counter() - start) / STEPS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    kinds = ["backstepping", "neurodynamic", "discrete"]
    best = {kind: float("inf") for kind in kinds}
    for _ in range(args.rounds):  # interleaved, so machine noise hits all alike
        for kind in kinds:
            best[kind] = min(best[kind], time_tracker_steps(kind))
    print(f"tracker step cost (best of {args.rounds} rounds x {STEPS} steps)")
    for kind in kinds:
        ratio = best[kind] / best["backstepping"]
        print(f"  {kind:<13} {best[kind] * 1e6:8.2f} us/step   ratio to backstepping {ratio:.3f}")
    print(f"  neurodynamic / backstepping = {best['neurodynamic'] / best['backstepping']:.3f}  (goal <= 1.3)")
    print(f"  discrete / backstepping     = {best['discrete'] / best['backstepping']:.3f}")

    print("scenario throughput at 100 Hz (lock-step, ideal and realistic plants)")
    for name in ("paper-discrete", "realistic-discrete", "realistic-figure-eight"):
        wall = float("inf")
        for _ in range(3):
            scenario = shipped_scenario(name)
            start = time.perf_counter()
            result = run_scenario(scenario)
            wall = min(wall, time.perf_counter() - start)
        simulated_s = result.steps[-1].t_s
        print(f"  {name:<24} {simulated_s:6.1f} s simulated in {wall * 1e3:7.1f} ms "
              f"= {simulated_s / wall:8.0f}x real time  (goal >= 1000x)")


if __name__ == "__main__":
    main()
