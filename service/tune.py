"""``neurotrack tune``: gains for this rover, searched with the batch simulator.

The rover is the daemon config's: its limits, its actuator lag, its control rate, its cruise speed.
It drives the benchmark paths (or the paths given) on a simulated plant built from that config
(the actuator lag as a first-order motor lag, the wheel limits, slip and encoder noise, the pose
dead-reckoned from the encoders), over variations of it: the nominal rover, a slower actuator,
a weaker acceleration, other noise seeds.

The objective, printed with every result: minimise the worst case over the paths and the
variations of ``cross-track max + cross-track RMS`` against the path itself, subject to every run
reaching its goal at rest, and to the worst per-step velocity change and the worst peak jerk of
the command staying within bounds (by default: the current config's own worst figures, so a
tuned result is never rougher than what the rover has now).

The search: random candidates (log-uniform gains ``A, B = D, k2, k3`` of (27)-(30), and the
speed profile's ``corner_tolerance_m`` from a few values), the current config's own among them.
Stage 1 runs every candidate on every path on the nominal rover; stage 2 runs the best of those
within the bounds over every variation and picks the worst-case best. Ctrl-C stops the search cleanly: the best
found so far is reported, with what it was (and was not) checked on.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import numpy.typing as npt

from service.config import (
    CONFIG_DIR,
    ConfigError,
    DaemonConfig,
    MissionReference,
    WaypointReference,
    load_daemon_config,
    load_waypoints,
)
from service.tracking.batch import BatchGains, BatchLimits
from service.tracking.paths import PlannedWaypointPath, WaypointPath
from service.tracking.speed_profile import ProfileLimits
from service.tracking.types import Pose2D
from sim.batch import BatchPlantParams, BatchResult, BatchRun, run_batches

CORNER_TOLERANCES_M = (0.03, 0.05, 0.1, 0.2)
GAIN_RANGES = {"A": (1.0, 20.0), "B": (1.0, 6.0), "k2": (0.5, 10.0), "k3": (0.5, 12.0)}
STAGE2_CANDIDATES = 48
#: Stage 1 runs this many candidates (or a tenth, if more) in full first: the 48th best of them
#: bounds what a finalist can score, and the others stop once their cross-track alone is above it.
FIRST_SAMPLE = 500
FIRST_SAMPLE_FRACTION = 0.1
#: The rest follow in rounds, each this many times the size of all before it (and the last takes
#: what is left): each round's bound is the 48th best of every candidate run in full before it, so
#: the bound tightens as the search goes and more of the later rounds stop early.
ROUND_GROWTH = 3
OBJECTIVE = ("minimise the worst case, over the paths and the rover variations, of cross-track max + "
             "cross-track RMS against the path itself (a path that starts far off it counts for arrival and "
             "smoothness only); subject to: every run reaches its goal at rest, "
             "worst per-step dv <= {dv:.4f} m/s, worst peak jerk <= {jerk:.1f} m/s^3")


#: Arrays of any dtype (gains, figures, masks, row indices).
Array = npt.NDArray[Any]


# --- the paths ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TunePath:
    name: str
    points: list[tuple[float, float]]
    start: Pose2D
    #: The rover starts far off the path (a recovery): its cross-track error says where it started,
    #: not how it tracks, so the path counts for arrival and smoothness only.
    starts_off_path: bool = False


def figure_eight_points(size_m: float = 3.0, n: int = 64) -> list[tuple[float, float]]:
    """A figure-eight (lemniscate of Gerono) as a polyline, traced once from its centre."""
    return [(size_m * math.sin(2 * math.pi * i / n), size_m * math.sin(2 * math.pi * i / n)
             * math.cos(2 * math.pi * i / n)) for i in range(n + 1)]


def benchmark_paths() -> list[TunePath]:
    """The tracking benchmark's paths (bench/bench_tracking.py): the demo loop, section V's path,
    90 and 135 degree corners, a figure-eight polyline, and a start 2 m off facing away."""
    demo = load_waypoints(CONFIG_DIR / "paths" / "demo.yaml")
    discrete = load_waypoints(CONFIG_DIR / "paths" / "paper-discrete.yaml")
    zigzag = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (8.0, 4.0), (5.17, 1.17), (9.17, 1.17)]
    return [
        TunePath("demo-loop", demo, Pose2D(*demo[0], 0.0)),
        TunePath("paper-discrete", discrete, Pose2D(*discrete[0], 0.0)),
        TunePath("zigzag-90-135", zigzag, Pose2D(0.0, 0.0, 0.0)),
        TunePath("figure-eight", figure_eight_points(), Pose2D(0.0, 0.0, math.atan2(1.0, 1.0))),
        TunePath("large-error", [(0.0, 0.0), (12.0, 0.0)], Pose2D(-2.0, 1.5, math.pi), starts_off_path=True),
    ]


def path_from_file(path: Path) -> TunePath:
    points = load_waypoints(path)
    heading = math.atan2(points[1][1] - points[0][1], points[1][0] - points[0][0])
    return TunePath(path.stem, points, Pose2D(*points[0], heading))


# --- the rover and its variations -------------------------------------------------------------


@dataclass(frozen=True)
class Variation:
    name: str
    lag_s: float
    accel_factor: float
    seed: int


def variations(lag_s: float, extra_lag_s: float = 0.1) -> list[Variation]:
    """The nominal rover, a slower actuator (by ``extra_lag_s``, the reference not told of it), a
    weaker acceleration, another noise seed."""
    return [Variation("nominal", lag_s, 1.0, 1), Variation("slow-actuator", lag_s + extra_lag_s, 1.0, 2),
            Variation("weak-accel", lag_s, 0.7, 3), Variation("seed", lag_s, 1.0, 4)]


@dataclass(frozen=True)
class Rover:
    config: DaemonConfig

    @property
    def dt_s(self) -> float:
        return 1.0 / self.config.control.rate_hz

    @property
    def lag_s(self) -> float:
        return self.config.rover.actuator_lag_s

    @property
    def v0_mps(self) -> float:
        path = self.config.control.path
        return path.v0_mps if isinstance(path, WaypointReference | MissionReference) else 1.0

    @property
    def tau_s(self) -> float:
        path = self.config.control.path
        return path.tau_s if isinstance(path, WaypointReference | MissionReference) else 0.5

    @property
    def profile(self) -> str:
        path = self.config.control.path
        return path.profile if isinstance(path, WaypointReference | MissionReference) else "planned"

    @property
    def corner_tolerance_m(self) -> float:
        path = self.config.control.path
        return path.corner_tolerance_m if isinstance(path, WaypointReference | MissionReference) else 0.05

    def plant(self, variation: Variation, n: int) -> BatchPlantParams:
        rover = self.config.rover
        R = rover.wheel_radius_m
        ones = np.ones(n)
        wheel_accel_mps2 = 1.25 * rover.limits.max_accel_mps2 * variation.accel_factor
        return BatchPlantParams(
            wheel_radius_m=R, track_width_m=rover.track_width_m, motor_time_constant_s=variation.lag_s * ones,
            max_wheel_speed_radps=rover.limits.max_wheel_speed_mps / R * ones,
            max_wheel_accel_radps2=wheel_accel_mps2 / R * ones, slip_fraction=0.01 * ones, slip_std=0.005 * ones,
            encoder_counts_per_rev=4096.0 * ones, encoder_noise_rad=0.0005 * ones, seed=float(variation.seed) * ones)

    def limits(self, n: int) -> BatchLimits:
        lim = self.config.rover.rover_limits()
        ones = np.ones(n)
        return BatchLimits(lim.max_speed_mps * ones, lim.max_turn_rate_radps * ones,
                           lim.max_wheel_speed_radps * ones, lim.max_accel_mps2 * ones,
                           lim.max_ang_accel_radps2 * ones, lim.wheel_radius_m, lim.track_width_m,
                           lim.min_turn_radius_m)

    def reference(self, path: TunePath, corner_tolerance_m: float) -> WaypointPath:
        if self.profile == "paper":
            return WaypointPath(path.points, self.v0_mps, self.tau_s, 0.5)
        limits = ProfileLimits.from_rover(self.config.rover.rover_limits(), self.v0_mps, self.lag_s,
                                          corner_tolerance_m)
        return PlannedWaypointPath(path.points, self.v0_mps, self.tau_s, limits)


# --- candidates and their figures ---------------------------------------------------------------


@dataclass
class Candidates:
    A: Array
    B: Array
    k2: Array
    k3: Array
    corner_tolerance_m: Array

    @property
    def n(self) -> int:
        return int(self.A.size)

    def take(self, rows: Array) -> Candidates:
        return Candidates(self.A[rows], self.B[rows], self.k2[rows], self.k3[rows], self.corner_tolerance_m[rows])

    def row(self, i: int) -> dict[str, float]:
        return {"A": float(self.A[i]), "B": float(self.B[i]), "D": float(self.B[i]), "k2": float(self.k2[i]),
                "k3": float(self.k3[i]), "corner_tolerance_m": float(self.corner_tolerance_m[i])}


def random_candidates(n: int, current: dict[str, float], rng: np.random.Generator) -> Candidates:
    """``n`` candidates, the first the current config's gains; log-uniform gains."""
    def draw(name: str) -> Array:
        lo, hi = GAIN_RANGES[name]
        return np.exp(rng.uniform(math.log(lo), math.log(hi), n))

    c = Candidates(draw("A"), draw("B"), draw("k2"), draw("k3"), rng.choice(CORNER_TOLERANCES_M, n))
    c.A[0], c.B[0], c.k2[0], c.k3[0] = current["A"], current["B"], current["k2"], current["k3"]
    c.corner_tolerance_m[0] = current["corner_tolerance_m"]
    return c


@dataclass
class Figures:
    """Worst cases per candidate over what it was run on."""

    xt_max_m: Array
    xt_rms_m: Array
    dv_mps: Array
    jerk_mps3: Array
    complete_s: Array
    arrived: Array
    #: How many runs (path x variation) each candidate has finished.
    runs: Array
    #: Stopped part-way: its cross-track error alone was already worse than the finalists' (its
    #: figures are those so far; it counts as not arrived).
    ruled_out: Array

    @staticmethod
    def empty(n: int) -> Figures:
        return Figures(np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.ones(n, dtype=bool),
                       np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool))

    def put(self, rows: Array, other: Figures) -> None:
        """The figures of these candidates, from a search of them alone."""
        for name, value in vars(other).items():
            getattr(self, name)[rows] = value

    def add(self, rows: Array, result: BatchResult, cross_track: bool) -> None:
        figures = [("dv_mps", result.max_dv_per_step_mps), ("jerk_mps3", result.peak_jerk_mps3),
                   ("complete_s", result.end_t_s)]
        if cross_track:
            figures += [("xt_max_m", result.path_cross_track_max_m), ("xt_rms_m", result.path_cross_track_rms_m)]
        for name, value in figures:
            target = getattr(self, name)
            target[rows] = np.maximum(target[rows], np.nan_to_num(value, nan=np.inf))
        self.arrived[rows] &= result.arrived & ~result.failed
        if result.gave_up is not None:
            self.ruled_out[rows] |= result.gave_up
        self.runs[rows] += 1

    @property
    def objective_m(self) -> Array:
        return np.asarray(self.xt_max_m + self.xt_rms_m, dtype=np.float64)

    def feasible(self, dv_bound: float, jerk_bound: float) -> Array:
        return np.asarray(self.arrived & (self.dv_mps <= dv_bound) & (self.jerk_mps3 <= jerk_bound))

    def of(self, i: int) -> dict[str, float | bool]:
        return {"cross_track_max_m": float(self.xt_max_m[i]), "cross_track_rms_m": float(self.xt_rms_m[i]),
                "objective_m": float(self.objective_m[i]), "max_dv_per_step_mps": float(self.dv_mps[i]),
                "peak_jerk_mps3": float(self.jerk_mps3[i]), "slowest_complete_s": float(self.complete_s[i]),
                "all_arrived": bool(self.arrived[i])}


# --- the search ---------------------------------------------------------------------------------


class Progress:
    """A one-line progress bar on stderr: candidate-steps done of the estimate, rate, time left."""

    def __init__(self, total: float, enabled: bool) -> None:
        self.total = max(total, 1.0)
        self.done = 0.0
        self.enabled = enabled
        self.started = time.perf_counter()
        self.label = ""

    def update(self, done_in_batch: float) -> None:
        if not self.enabled:
            return
        done = min(self.done + done_in_batch, self.total)
        elapsed = time.perf_counter() - self.started
        rate = done / elapsed if elapsed > 0 else 0.0
        left = (self.total - done) / rate if rate > 0 else math.inf
        width = 30
        filled = int(width * done / self.total)
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {100 * done / self.total:5.1f}% "
                         f"{rate / 1e6:5.2f} M cand-steps/s, ~{left:4.0f} s left  {self.label:<28}")
        sys.stderr.flush()

    def finish_batch(self, steps: float) -> None:
        self.done += steps
        self.update(0.0)

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


@dataclass
class TuneResult:
    objective: str
    config: str
    current: dict[str, Any]
    chosen: dict[str, Any]
    checked: str
    stopped_early: bool
    candidates_evaluated: int
    paths: list[str]
    variations: list[str]
    candidate_steps: int
    elapsed_s: float
    stage1: dict[str, list[float]] = field(default_factory=dict)
    #: Of the candidates evaluated, those stopped part-way once they could not be finalists: a
    #: cross-track max (plus a floor under their RMS: the run's squares so far, or the worst RMS of
    #: their runs already finished) above the 48th best of those run in full before them, a dv or
    #: jerk past the bounds, or a run that failed or timed out.
    ruled_out_early: int = 0


def _duration_s(path: TunePath, rover: Rover) -> float:
    length = sum(math.dist(a, b) for a, b in zip(path.points, path.points[1:], strict=False))
    return 2.0 * length / rover.v0_mps + 20.0


@dataclass(frozen=True)
class Search:
    """Candidates to run on every path and each of some variations, and the bounds past which one
    stops part-way (it cannot be a finalist): its cross-track error against one path above
    ``give_up_above_m`` (on the paths where it counts), or its per-step dv or peak jerk on any run
    above ``dv_bound``/``jerk_bound`` (those of the choice's feasibility: they only grow as a run goes)."""

    candidates: Candidates
    variations: Sequence[Variation]
    give_up_above_m: float = math.inf
    dv_bound: float = math.inf
    jerk_bound: float = math.inf


def evaluate(rover: Rover, candidates: Candidates, paths: Sequence[TunePath], variation_set: Sequence[Variation],
             progress: Progress, stop: list[bool], references: dict[tuple[int, float], WaypointPath] | None = None,
             give_up_above_m: float = math.inf) -> tuple[Figures, bool, int]:
    """Every candidate on every path and variation; worst cases (:func:`evaluate_together` of one
    search). Returns the figures, whether every run finished (False when stopped), and the
    candidate-steps simulated."""
    figures, complete, steps = evaluate_together(rover, [Search(candidates, variation_set, give_up_above_m)], paths,
                                                 progress, stop, references)
    return figures[0], complete, steps


def evaluate_together(rover: Rover, searches: Sequence[Search], paths: Sequence[TunePath], progress: Progress,
                      stop: list[bool], references: dict[tuple[int, float], WaypointPath] | None = None,
                      ) -> tuple[list[Figures], bool, int]:
    """Every search's candidates on every path and its variations, worst cases; all of it in one
    lock step. One run per search, corner tolerance and path, the variations stacked as rows of it
    (each row its own plant); the runs advance together (:func:`sim.batch.run_batches`: measured
    ~12 % less CPU than a lock step per tolerance, whose fixed cost per step is paid once per lock
    step). ``references`` keeps the planned paths between calls (building one plans every corner;
    the batch only reads it). A candidate stops, on every path, once one of its runs passes one of
    its search's bounds. Returns the figures per search, whether every run finished (False when
    stopped), and the candidate-steps simulated."""
    figures = [Figures.empty(search.candidates.n) for search in searches]
    steps_total = 0
    references = {} if references is None else references
    group_runs: list[tuple[int, Array, BatchRun, TunePath, int]] = []
    first_id = 0  # candidates of different searches give up apart
    for which, search in enumerate(searches):
        candidates, n_var = search.candidates, len(search.variations)
        for tolerance in sorted(set(candidates.corner_tolerance_m.tolist())):
            rows = np.flatnonzero(candidates.corner_tolerance_m == tolerance)
            group = candidates.take(rows)
            n = group.n
            stacked = np.tile(np.arange(n), n_var)
            gains = BatchGains.neuro("discrete", group.k2[stacked], group.k3[stacked], group.A[stacked],
                                     group.B[stacked], group.B[stacked])
            plants = [rover.plant(variation, n) for variation in search.variations]
            plant = BatchPlantParams(plants[0].wheel_radius_m, plants[0].track_width_m, *(
                np.concatenate([getattr(p, name) for p in plants]) for name in (
                    "motor_time_constant_s", "max_wheel_speed_radps", "max_wheel_accel_radps2", "slip_fraction",
                    "slip_std", "encoder_counts_per_rev", "encoder_noise_rad", "seed")))
            for index, path in enumerate(paths):
                key = (index, tolerance)
                if key not in references:
                    references[key] = rover.reference(path, tolerance)
                run = BatchRun(reference=references[key], gains=gains, limits=rover.limits(n * n_var),
                               plant=plant, initial_pose=path.start, dt_s=rover.dt_s,
                               duration_s=_duration_s(path, rover),
                               goal_tolerance_m=rover.config.control.goal_tolerance_m, odometry=True,
                               give_up_above_m=math.inf if path.starts_off_path else search.give_up_above_m,
                               give_up_dv_above_mps=search.dv_bound, give_up_jerk_above_mps3=search.jerk_bound,
                               give_up_together=first_id + rows[stacked])
                group_runs.append((which, rows, run, path, n_var))
        first_id += candidates.n
    if stop[0]:
        return figures, False, steps_total
    sizes = [(math.floor(run.duration_s / run.dt_s + 1e-9), run.gains.n) for _, _, run, _, _ in group_runs]
    progress.label = ", ".join(sorted({p.name for _, _, _, p, _ in group_runs}))[:28]

    def on_progress(k: int, _total: int) -> None:
        progress.update(sum(min(k, steps) * n for steps, n in sizes))

    results = run_batches([run for _, _, run, _, _ in group_runs], on_progress=on_progress,
                          should_stop=lambda: stop[0])
    if stop[0]:
        return figures, False, steps_total
    for (which, rows, _, path, n_var), result in zip(group_runs, results, strict=True):
        n = rows.size
        for v in range(n_var):
            figures[which].add(rows, _rows_of(result, slice(v * n, (v + 1) * n)), not path.starts_off_path)
        steps_total += result.candidate_steps
    progress.finish_batch(sum(steps * n for steps, n in sizes))
    return figures, True, steps_total


def _rows_of(result: BatchResult, rows: slice) -> BatchResult:
    """The figures of some rows of a batch."""
    fields: dict[str, Any] = {name: (value[rows] if isinstance(value, np.ndarray) else value)
              for name, value in vars(result).items() if name != "trace"}
    return BatchResult(**fields)


def current_gains(config: DaemonConfig) -> dict[str, float]:
    c = config.control.controller
    tolerance = Rover(config).corner_tolerance_m
    return {"A": c.A, "B": c.B, "D": c.D, "k2": c.k2, "k3": c.k3, "corner_tolerance_m": tolerance}


def tune(config: DaemonConfig, config_name: str, paths: Sequence[TunePath], n_candidates: int, seed: int,
         dv_bound: float | None, jerk_bound: float | None, show_progress: bool,
         extra_lag_s: float = 0.1) -> tuple[TuneResult, Candidates,
                                                                                         Figures, int, Array]:
    if config.control.controller.kind != "discrete":
        raise ConfigError(f"{config_name}: control.controller.kind is {config.control.controller.kind!r}; "
                          "tune searches the gains of the discrete-path law (27)-(30)")
    rover = Rover(config)
    rng = np.random.default_rng(seed)
    current = current_gains(config)
    candidates = random_candidates(n_candidates, current, rng)
    variation_set = variations(rover.lag_s, extra_lag_s)
    per_candidate = sum(_duration_s(p, rover) / rover.dt_s for p in paths)
    estimate = per_candidate * (n_candidates + (STAGE2_CANDIDATES + 1) * len(variation_set))
    progress = Progress(estimate, show_progress)
    stop = [False]

    def on_sigint(_signum: int, _frame: FrameType | None) -> None:
        stop[0] = True
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C ends at once

    previous = signal.signal(signal.SIGINT, on_sigint)
    print(f"neurotrack tune: searching {n_candidates} candidates over {len(paths)} path(s), then the best "
          f"{STAGE2_CANDIDATES} over {len(variation_set)} rover variations; Ctrl-C stops with the best so far",
          file=sys.stderr, flush=True)
    started = time.perf_counter()
    try:
        references: dict[tuple[int, float], WaypointPath] = {}
        # Stage 1: a first sample in full, and beside it the current gains over every variation: their
        # worst dv and jerk are the bounds of the choice's feasibility (unless given). A finalist must
        # meet them on the nominal rover (its worst case over the variations can only be higher), so in
        # the rounds that follow a candidate stops as soon as its dv or jerk passes them. The first
        # sample's 48th best objective of those within the bounds bounds every finalist's (the objective
        # is at least the cross-track max), so the others stop once their cross-track is above it: the
        # finalists are the same as with every candidate run to its end. The rest run in rounds, each
        # bounded by the 48th best of all run in full before it (a tighter bound, as good candidates come
        # in); a candidate stopped above a bound is above the final 48th best too.
        stage1 = Figures.empty(candidates.n)
        done, steps1, complete1 = 0, 0, True
        dv_stop = jerk_stop = math.inf
        while complete1 and done < candidates.n:
            if done == 0:
                size, bound = max(FIRST_SAMPLE, int(FIRST_SAMPLE_FRACTION * candidates.n)), math.inf
            else:
                size = ROUND_GROWTH * done
                full = (stage1.feasible(dv_stop, jerk_stop)[:done] & ~stage1.ruled_out[:done]
                        & (stage1.runs[:done] == len(paths)))
                ranked = np.sort(stage1.objective_m[:done][full])
                bound = float(ranked[STAGE2_CANDIDATES - 1]) if ranked.size >= STAGE2_CANDIDATES else math.inf
            rows = np.arange(done, min(candidates.n, done + size))
            searches = [Search(candidates.take(rows), variation_set[:1], bound, dv_stop, jerk_stop)]
            if done == 0:
                searches.append(Search(candidates.take(np.array([0])), variation_set))
            figures_r, complete1, steps_r = evaluate_together(rover, searches, paths, progress, stop, references)
            stage1.put(rows, figures_r[0])
            if done == 0 and complete1:
                current_worst = figures_r[1]
                dv_stop = dv_bound if dv_bound is not None else float(current_worst.dv_mps[0]) + 1e-9
                jerk_stop = jerk_bound if jerk_bound is not None else float(current_worst.jerk_mps3[0]) + 1e-9
            steps1 += steps_r
            done = int(rows[-1]) + 1
        # Candidates stopped part-way have no figures for some path: they do not count.
        evaluated1 = stage1.runs == len(paths)
        # The finalists: the best within the bounds on the nominal rover, and the current gains (stage 2
        # checks all of them over every variation).
        order = np.argsort(np.where(stage1.feasible(dv_stop, jerk_stop) & evaluated1, stage1.objective_m, np.inf))
        top = np.unique(np.concatenate([[0], order[:STAGE2_CANDIDATES]]))
        finalists = candidates.take(top)
        steps2 = 0
        stage2: Figures | None = None
        if complete1:
            stage2, complete2, steps2 = evaluate(rover, finalists, paths, variation_set, progress, stop, references)
            if not complete2:
                stage2 = None
    finally:
        signal.signal(signal.SIGINT, previous)
        progress.close()
    elapsed = time.perf_counter() - started
    if stage2 is not None:
        figures, pool, checked = stage2, finalists, (f"every path x {len(variation_set)} rover variations "
                                                     f"({', '.join(v.name for v in variation_set)})")
        current_index = int(np.flatnonzero(top == 0)[0])
    else:
        figures, pool, checked = stage1, candidates, ("every path on the nominal rover only (stopped before "
                                                      "the check over the rover variations)")
        current_index = 0
    dv = dv_bound if dv_bound is not None else float(figures.dv_mps[current_index]) + 1e-9
    jerk = jerk_bound if jerk_bound is not None else float(figures.jerk_mps3[current_index]) * 1.0 + 1e-9
    feasible = figures.feasible(dv, jerk)
    if stage2 is None:
        feasible &= evaluated1
    score = np.where(feasible, figures.objective_m, np.inf)
    best = int(np.argmin(score)) if np.isfinite(score).any() else current_index
    result = TuneResult(
        objective=OBJECTIVE.format(dv=dv, jerk=jerk), config=config_name,
        current={"gains": current, "figures": figures.of(current_index)},
        chosen={"gains": pool.row(best), "figures": figures.of(best), "feasible": bool(feasible[best])},
        checked=checked, stopped_early=stage2 is None,
        candidates_evaluated=int(evaluated1.sum()), paths=[p.name for p in paths],
        variations=[v.name for v in (variation_set if stage2 is not None else variation_set[:1])],
        candidate_steps=steps1 + steps2, elapsed_s=elapsed,
        stage1={"objective_m": stage1.objective_m.tolist(), "jerk_mps3": stage1.jerk_mps3.tolist()},
        ruled_out_early=int((stage1.ruled_out & evaluated1).sum()))
    return result, candidates, stage1, best, top


# --- output -------------------------------------------------------------------------------------


def snippet(gains: dict[str, float], profile: str) -> str:
    lines = ["control:",
             f"  controller: {{kind: discrete, A: {gains['A']:.3g}, B: {gains['B']:.3g}, D: {gains['D']:.3g}, "
             f"k2: {gains['k2']:.3g}, k3: {gains['k3']:.3g}}}"]
    if profile == "planned":
        lines.append(f"  path: {{..., corner_tolerance_m: {gains['corner_tolerance_m']:g}}}   # keep your path's "
                     "other fields")
    return "\n".join(lines)


def print_report(result: TuneResult, profile: str) -> None:
    print(f"neurotrack tune {result.config}")
    print(f"objective: {result.objective}")
    print(f"searched: {result.candidates_evaluated} candidates x {len(result.paths)} paths "
          f"({', '.join(result.paths)}); finalists checked on {result.checked}")
    if result.ruled_out_early:
        print(f"  ({result.ruled_out_early} of them stopped part-way once they could not be finalists: cross-track "
              f"max + a floor under the RMS already worse than the {STAGE2_CANDIDATES}th best, dv or jerk already "
              "past the bounds, or a run that failed or timed out)")
    print(f"simulated {result.candidate_steps / 1e6:.1f} M candidate-steps in {result.elapsed_s:.1f} s")
    if result.stopped_early:
        print("stopped early (Ctrl-C): the best found so far")
    print()
    print(f"{'worst case':<24}{'current':>12}{'tuned':>12}")
    cur, new = result.current["figures"], result.chosen["figures"]
    for key, label, fmt in (("cross_track_max_m", "cross-track max m", ".3f"),
                            ("cross_track_rms_m", "cross-track RMS m", ".3f"),
                            ("objective_m", "objective m", ".3f"),
                            ("max_dv_per_step_mps", "dv per step m/s", ".4f"),
                            ("peak_jerk_mps3", "peak jerk m/s^3", ".1f"),
                            ("slowest_complete_s", "slowest run s", ".1f"),
                            ("all_arrived", "all runs arrived", "")):
        a, b = cur[key], new[key]
        print(f"{label:<24}{format(a, fmt) if fmt else str(a):>12}{format(b, fmt) if fmt else str(b):>12}")
    print()
    g = result.current["gains"]
    print(f"current: A={g['A']:.3g} B=D={g['B']:.3g} k2={g['k2']:.3g} k3={g['k3']:.3g} "
          f"corner_tolerance_m={g['corner_tolerance_m']:g}")
    if not result.chosen["feasible"]:
        print("no candidate met the bounds better than the current gains: keep them")
        return
    if all(abs(result.chosen["gains"][k] - g[k]) < 1e-12 for k in g):
        print("the current gains are the best found: keep them")
        return
    print("tuned, ready to paste into the config:")
    print()
    print(snippet(result.chosen["gains"], profile))


def plot_tradeoff(result: TuneResult, candidates: Candidates, stage1: Figures, best_gains: dict[str, float],
                  out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = stage1.arrived & (stage1.runs > 0)
    fig, ax = plt.subplots(figsize=(8, 5.5))
    for tolerance in sorted(set(candidates.corner_tolerance_m.tolist())):
        rows = ok & (candidates.corner_tolerance_m == tolerance)
        ax.scatter(stage1.jerk_mps3[rows], stage1.xt_max_m[rows], s=4, alpha=0.4,
                   label=f"corner tolerance {tolerance:g} m")
    ax.scatter([stage1.jerk_mps3[0]], [stage1.xt_max_m[0]], marker="s", s=80, c="black", label="current config")
    chosen = np.flatnonzero(np.isclose(candidates.A, best_gains["A"]) & np.isclose(candidates.k3, best_gains["k3"]))
    if chosen.size:
        i = int(chosen[0])
        ax.scatter([stage1.jerk_mps3[i]], [stage1.xt_max_m[i]], marker="*", s=260, c="red", label="chosen")
    ax.set_xscale("log")
    ax.set_xlabel("worst peak jerk of the command, m/s^3 (smoother: left)")
    ax.set_ylabel("worst cross-track max against the path, m")
    ax.set_title(f"neurotrack tune {result.config}: the nominal rover, every path")
    top = float(np.nanpercentile(stage1.xt_max_m[ok], 90)) if ok.any() else 1.0
    ax.set_ylim(0.0, max(top, 2.0 * float(stage1.xt_max_m[0])))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None,
                        help="the rover's daemon YAML config (default: the embedded demo's)")
    parser.add_argument("--path", type=Path, action="append", default=None,
                        help="a waypoint file to tune on (repeatable; default: the benchmark paths)")
    parser.add_argument("--candidates", type=int, default=10_000, help="gain sets to search (default 10000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random search")
    parser.add_argument("--max-dv-per-step", type=float, default=None,
                        help="bound on the worst per-step velocity change, m/s (default: the current config's)")
    parser.add_argument("--max-jerk", type=float, default=None,
                        help="bound on the worst peak jerk, m/s^3 (default: the current config's)")
    parser.add_argument("--extra-lag", type=float, default=0.1,
                        help="how much slower the slow-actuator variation's lag is than the config's, s "
                        "(default 0.1)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--png", type=Path, default=None,
                        help="where the trade-off plot goes (default: out/tune-CONFIG.png)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def run(args: argparse.Namespace) -> int:
    config, _base, _text = load_daemon_config(args.config)
    name = str(args.config) if args.config is not None else "embedded default"
    if args.candidates < 1:
        raise ConfigError(f"--candidates must be >= 1, got {args.candidates}")
    if not args.extra_lag >= 0.0:
        raise ConfigError(f"--extra-lag must be >= 0 s, got {args.extra_lag}")
    paths = [path_from_file(p) for p in args.path] if args.path else benchmark_paths()
    show = not args.no_progress and not args.json and sys.stderr.isatty()
    result, candidates, stage1, _best, _top = tune(config, name, paths, args.candidates, args.seed,
                                                  args.max_dv_per_step, args.max_jerk, show, args.extra_lag)
    if result.candidates_evaluated == 0:
        print("neurotrack tune: stopped before any candidate had run every path: nothing to choose from",
              file=sys.stderr)
        return 1
    stem = args.config.stem if args.config is not None else "default"
    png = args.png or Path("out") / f"tune-{stem}.png"
    plot_tradeoff(result, candidates, stage1, result.chosen["gains"], png)
    profile = Rover(config).profile
    if args.json:
        data = asdict(result)
        data.pop("stage1")
        data["snippet"] = snippet(result.chosen["gains"], profile)
        data["png"] = str(png)
        print(json.dumps(data, indent=2))
    else:
        print_report(result, profile)
        print(f"\ntrade-off plot: {png}")
    return 0
