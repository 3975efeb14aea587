"""The planned path's lookups in the array form (:class:`service.tracking.batch.BatchPlannedPath`)
where their shortcuts are tight: the planned speed's table of the pieces that can set it, the
pruned search of a corner's samples, the walks from a piece to the next, several references of
different lengths in one batch.

Each lookup is held to the scalar core's own answer: the planned speed to
:func:`planned_speed_mps` over every piece (the definition, nothing left out), the closest
sample to the first smallest distance over every sample, the pose to the scalar path's. The
lookups that only ``sample`` reaches are called directly here (``_pose_kappa_at``,
``_closest_sample``): a shortcut that is wrong for a single point shows there, where a run of the
tracker would have to happen to pass that point."""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import pytest

from service.tracking.batch import _BLOCK, BatchPathDistance, BatchPlannedPath, BatchWaypointPath
from service.tracking.geometry import PathTracker, Polyline
from service.tracking.paths import PlannedWaypointPath, WaypointPath
from service.tracking.speed_profile import CornerPiece, ProfileLimits, planned_speed_mps
from service.tracking.types import Pose2D

EXACT = {"rel": 1e-12, "abs": 1e-12}


def limits_of(accel_mps2: float, lag_s: float, tolerance_m: float = 0.3, max_speed_mps: float = 1.0) -> ProfileLimits:
    return ProfileLimits(max_speed_mps=max_speed_mps, max_turn_rate_radps=5.0, max_wheel_rim_mps=2.5, track_width_m=0.4,
                         max_accel_mps2=accel_mps2, max_ang_accel_radps2=2.0, actuator_lag_s=lag_s,
                         corner_tolerance_m=tolerance_m)


#: Two slow corners whose legs leave 0.3 mm of straight at the start and at the end: the first and
#: the last interval of the speed's table lie in those short straights, their neighbours in the
#: corners (the corners take 0.999 of the short legs).
SHORT_ENDS = [(0.0, 0.0), (0.3, 0.0), (0.3, 3.0), (0.0, 3.0)]
ELL = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0)]
SLANTED = [(1.0, 2.0), (4.0, 3.0), (2.0, 6.0), (-1.0, 5.5)]
#: A corner whose curve crosses both axes (samples of both signs), then a wide turn: the block
#: search of the corner's samples is tested where a sign error in a centre shows.
ABOUT_ORIGIN = [(-3.0, -0.2), (0.3, -0.2), (0.3, 3.0), (6.0, 6.0)]
#: A hairpin: a turn of 159 degrees on a small curve, whose two ends are near each other; about its
#: curve's centre the closest sample can lie blocks away from the nearest block centre.
HAIRPIN = [(-4.0, -0.75), (0.0, -0.75), (-4.0, 0.75)]
ZIGZAG_CORNERS = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (8.0, 4.0)]
#: A single straight piece: its speed table is one piece wide.
STRAIGHT = [(0.0, 0.0), (2.35, 0.0)]
#: Shorter than two of the speed table's 0.1 m intervals.
STUB = [(0.0, 0.0), (0.15, 0.0)]

#: Limits the planned speed is tried with: a finite acceleration with and without a lag, a
#: rover that accelerates at once but lags (braking curves cap + d / lag) and one that does both
#: at once (every curve but the caps infinite: the speed is the cap of the piece at s).
SPEED_LIMITS = [(0.5, 0.1), (0.8, 0.0), (math.inf, 0.05), (math.inf, 0.0)]
PATHS = {"short-ends": SHORT_ENDS, "slanted": SLANTED, "straight": STRAIGHT, "stub": STUB, "ell": ELL,
         "about-origin": ABOUT_ORIGIN, "hairpin": HAIRPIN}


def arr(values: Sequence[float]) -> np.ndarray:
    return np.array(values, dtype=np.float64)


def planned(points: Sequence[tuple[float, float]], limits: ProfileLimits, **lead: float) -> PlannedWaypointPath:
    return PlannedWaypointPath(points, 1.0, 0.0, limits, **lead)


def speed_by_definition(reference: PlannedWaypointPath, s_m: float) -> float:
    return planned_speed_mps(s_m, reference.pieces, reference.caps_mps, reference.smooth_length_m, reference.limits)


def arc_lengths_to_try(reference: PlannedWaypointPath) -> list[float]:
    """A fine grid, every piece's ends and points a hair either side of them, every 0.1 m mark
    (the table's intervals are no longer), and points off the path on both sides."""
    length = reference.smooth_length_m
    out = [length * i / 997 for i in range(998)]
    for p in reference.pieces:
        for edge in (p.s_start_m, p.s_end_m):
            out += [edge, math.nextafter(edge, -math.inf), math.nextafter(edge, math.inf), edge - 1e-4, edge + 1e-4]
    out += [0.1 * k for k in range(int(length / 0.1) + 1)]
    out += [-50.0, -1.0, -1e-9, length + 1e-9, length + 0.05, length + 50.0]
    return out


def assert_close(got: np.ndarray, want: Sequence[float]) -> None:
    """Equal to rounding (1e-12 relative or absolute), infinities equal."""
    np.testing.assert_allclose(got, np.array(want, dtype=np.float64), rtol=1e-12, atol=1e-12)


def assert_speeds(got: np.ndarray, want: Sequence[float], where: Sequence[float]) -> None:
    assert len(want) == len(where)
    assert_close(got, want)


# --- the planned speed ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("accel", "lag"), SPEED_LIMITS)
@pytest.mark.parametrize("name", ["short-ends", "slanted", "straight", "stub"])
def test_the_planned_speed_is_the_minimum_over_every_piece_on_and_off_the_path(
        name: str, accel: float, lag: float) -> None:
    reference = planned(PATHS[name], limits_of(accel, lag))
    where = arc_lengths_to_try(reference)
    got = BatchPlannedPath(reference, 1).planned_speed(arr(where))
    assert_speeds(got, [speed_by_definition(reference, s) for s in where], where)


def test_the_short_ends_are_where_the_tables_first_and_last_intervals_lie() -> None:
    # (What the path above is for.) 0.3 mm of straight at each end, at 1 m/s, next to corners
    # capped at 0.28 m/s; a rover that brakes and accelerates at once: 1 m/s on each straight
    # (up to the path's end, where the last piece is behind: its curve is infinite there).
    reference = planned(SHORT_ENDS, limits_of(math.inf, 0.0))
    first, last = reference.pieces[0], reference.pieces[-1]
    assert not isinstance(first, CornerPiece) and not isinstance(last, CornerPiece)
    assert first.length_m == pytest.approx(3e-4) and last.length_m == pytest.approx(3e-4)
    assert reference.caps_mps[1] < 0.3 and reference.caps_mps[-2] < 0.3
    length = reference.smooth_length_m
    got = BatchPlannedPath(reference, 1).planned_speed(arr([0.0, 1e-4, length - 1e-4, 1.0]))
    assert got.tolist()[:3] == [1.0, 1.0, 1.0]
    assert got[3] == reference.caps_mps[2] == 1.0  # on the long straight between the corners


def test_planned_speeds_of_references_of_different_lengths_in_one_batch_are_each_their_own() -> None:
    # Three references, one piece to five, each candidate asked at its own arc length (the
    # references' tables of different widths are padded into one).
    for accel, lag in SPEED_LIMITS:
        limits = limits_of(accel, lag)
        references = [planned(SHORT_ENDS, limits), planned(STRAIGHT, limits), planned(ELL, limits)]
        assert len({len(r.pieces) for r in references}) == 3
        rows: list[tuple[int, float]] = []
        for which, reference in enumerate(references):
            rows += [(which, s) for s in arc_lengths_to_try(reference)[::3]]
            rows += [(which, reference.smooth_length_m), (which, 0.0)]
        which = np.array([r[0] for r in rows])
        batched = BatchPlannedPath(references, which.size, which=which)
        got = batched.planned_speed(arr([r[1] for r in rows]))
        assert_speeds(got, [speed_by_definition(references[w], s) for w, s in rows], [s for _, s in rows])


def test_a_short_reference_after_a_slow_one_is_not_slowed_by_it() -> None:
    # The straight's rows of the table are padded with its own piece, never the corner's before it:
    # at arc lengths where the first reference is in its slow corner, the straight is at 1 m/s.
    limits = limits_of(math.inf, 0.0)
    references = [planned(SHORT_ENDS, limits), planned(STRAIGHT, limits)]
    corner = references[0].pieces[1]
    s = arr([corner.s_start_m + 0.1, corner.s_start_m + 0.3])
    batched = BatchPlannedPath(references, 4, which=np.array([0, 0, 1, 1]))
    got = batched.planned_speed(np.concatenate([s, s]))
    assert got.tolist() == [references[0].caps_mps[1]] * 2 + [1.0, 1.0]


def test_the_planned_speed_above_1_mps_is_the_minimum_over_every_piece() -> None:
    # At 2 m/s on 8 m legs the braking curve into the corner crosses the first straight's cap,
    # and the accelerating curve out of it the last one's, above 1 m/s (where the table's margin
    # is relative).
    reference = planned([(0.0, 0.0), (8.0, 0.0), (8.0, 6.0)], limits_of(0.5, 0.1, max_speed_mps=2.0))
    assert reference.caps_mps[0] == reference.caps_mps[2] == 2.0
    assert speed_by_definition(reference, 1.0) == 2.0 and speed_by_definition(reference, 7.0) < 2.0
    where = arc_lengths_to_try(reference)
    got = BatchPlannedPath(reference, 1).planned_speed(arr(where))
    assert_speeds(got, [speed_by_definition(reference, s) for s in where], where)


# --- the pose and curvature at an arc length ----------------------------------------------------------


def arc_lengths_on_pieces(reference: PlannedWaypointPath) -> list[float]:
    """Each corner's every sample and the midpoints between them (its last interval too), each
    piece's ends and a hair either side, points along each straight, and off the path."""
    out: list[float] = []
    for p in reference.pieces:
        if isinstance(p, CornerPiece):
            out += [p.s_start_m + i * p.ds_m for i in range(len(p.xs))]
            out += [p.s_start_m + (i + 0.5) * p.ds_m for i in range(len(p.xs) - 1)]
            out += [p.s_end_m - 0.25 * p.ds_m, p.s_end_m - 1e-9]
        else:
            out += [p.s_start_m + p.length_m * k / 7 for k in range(8)]
        for edge in (p.s_start_m, p.s_end_m):
            out += [edge, math.nextafter(edge, -math.inf), math.nextafter(edge, math.inf)]
    length = reference.smooth_length_m
    return [*out, -1.0, -1e-12, length + 1e-12, length + 1.0]


def scalar_pose_kappa(reference: PlannedWaypointPath, s_m: float) -> tuple[float, float, float, float]:
    pose, kappa = reference.smooth_pose_at(s_m)  # (its piece hint only speeds the walk)
    return pose.x_m, pose.y_m, pose.theta_rad, kappa


@pytest.mark.parametrize("name", ["short-ends", "slanted", "straight", "about-origin"])
def test_the_pose_and_curvature_at_any_arc_length_are_the_scalar_paths_from_any_hint(name: str) -> None:
    reference = planned(PATHS[name], limits_of(0.5, 0.1))
    where = arc_lengths_on_pieces(reference)
    want = [scalar_pose_kappa(reference, s) for s in where]
    n = len(where)
    batched = BatchPlannedPath(reference, n)
    top = len(reference.pieces) - 1
    rng = np.random.default_rng(3)
    for hint in (None, np.zeros(n, dtype=np.int64), np.full(n, top), rng.integers(-2, top + 3, n)):
        got = batched._pose_kappa_at(arr(where), hint=hint)
        for column in range(4):
            assert_close(got[column], [w[column] for w in want])
    # What is not asked for is left out.
    x, _, _, kappa = batched._pose_kappa_at(arr(where), want_pose=False, hint=None)
    assert x.size == 0
    assert_close(kappa, [w[3] for w in want])
    x, _, _, kappa = batched._pose_kappa_at(arr(where), want_kappa=False, hint=None)
    assert kappa.size == 0
    assert_close(x, [w[0] for w in want])


def test_the_pose_on_references_of_different_lengths_in_one_batch_is_each_ones_own() -> None:
    limits = limits_of(0.5, 0.1)
    references = [planned(SLANTED, limits), planned(STRAIGHT, limits), planned(SHORT_ENDS, limits)]
    rows = [(w, s) for w, r in enumerate(references) for s in arc_lengths_on_pieces(r)[::2]]
    which = np.array([w for w, _ in rows])
    batched = BatchPlannedPath(references, which.size, which=which)
    s = arr([s for _, s in rows])
    want = [scalar_pose_kappa(references[w], s_i) for w, s_i in rows]
    rng = np.random.default_rng(4)
    n_pieces = sum(len(r.pieces) for r in references)
    for hint in (None, rng.integers(0, n_pieces, which.size)):
        got = batched._pose_kappa_at(s, hint=hint)
        for column in range(4):
            assert_close(got[column], [w[column] for w in want])


# --- the closest sample of a corner ----------------------------------------------------------------------


def first_closest(piece: CornerPiece, px: np.ndarray, py: np.ndarray) -> list[int]:
    """The first smallest squared distance over every sample, as CornerPiece.closest_along_m."""
    xs, ys = np.array(piece.xs), np.array(piece.ys)
    d_sq = (xs[None, :] - px[:, None]) ** 2 + (ys[None, :] - py[:, None]) ** 2
    return np.argmin(d_sq, axis=1).tolist()


def centre_of_curvature(piece: CornerPiece, i: int) -> tuple[float, float]:
    radius = 1.0 / piece.kappas[i]
    return piece.xs[i] - radius * math.sin(piece.thetas[i]), piece.ys[i] + radius * math.cos(piece.thetas[i])


@pytest.mark.parametrize("name", ["ell", "about-origin", "slanted", "hairpin"])
def test_the_pruned_search_finds_the_first_closest_sample_anywhere_about_a_corner(name: str) -> None:
    # A grid over the corner and well around it, points on every sample, and points about the
    # centre of the curve's middle (where every sample is about as far and the nearest block's
    # centre says little about where the closest sample is).
    reference = planned(PATHS[name], limits_of(0.5, 0.1, tolerance_m=0.3))
    batched = BatchPlannedPath(reference, 1)
    corners = [(i, p) for i, p in enumerate(reference.pieces) if isinstance(p, CornerPiece)]
    assert corners
    rng = np.random.default_rng(8)
    for index, piece in corners:
        xs, ys = np.array(piece.xs), np.array(piece.ys)
        span = max(np.ptp(xs), np.ptp(ys))
        gx, gy = np.meshgrid(np.linspace(xs.min() - 1.5 * span, xs.max() + 1.5 * span, 61),
                             np.linspace(ys.min() - 1.5 * span, ys.max() + 1.5 * span, 61))
        cx, cy = centre_of_curvature(piece, xs.size // 2)
        px = np.concatenate([gx.ravel(), xs, cx + rng.uniform(-0.01, 0.01, 3000)])
        py = np.concatenate([gy.ravel(), ys, cy + rng.uniform(-0.01, 0.01, 3000)])
        got = batched._closest_sample(index, px, py)
        assert got.tolist() == first_closest(piece, px, py)
        # The scalar loop itself on a few of them.
        for k in range(0, px.size, 97):
            assert got[k] * piece.ds_m == pytest.approx(piece.closest_along_m(float(px[k]), float(py[k])), **EXACT)



def test_rows_on_corners_of_many_widths_in_one_search_each_find_their_own_first_closest_sample() -> None:
    # Several references in one batch: corners of different block counts, so a search over rows on
    # all of them at once splits off the rows on corners wider than most (the others read fewer
    # columns than the table has); every row must still get the first closest sample of its corner.
    references = [planned(PATHS[name], limits_of(0.5, 0.1, tolerance_m=tolerance))
                  for name in ("ell", "slanted", "hairpin") for tolerance in (0.05, 0.3)]
    batched = BatchPlannedPath(references, 1, np.zeros(1, dtype=np.int64))
    corners = [(i, p) for i, p in enumerate(batched._pieces) if isinstance(p, CornerPiece)]
    widths = {int(batched._block_count[i]) for i, _ in corners}
    assert len(widths) >= 2 and batched._common_blocks < max(widths) == batched._block_cx.shape[1]
    rng = np.random.default_rng(3)
    index, px, py, want = [], [], [], []
    for i, piece in corners:
        xs, ys = np.array(piece.xs), np.array(piece.ys)
        x = rng.uniform(xs.min() - 0.5, xs.max() + 0.5, 200)
        y = rng.uniform(ys.min() - 0.5, ys.max() + 0.5, 200)
        index.append(np.full(x.size, i))
        px.append(x)
        py.append(y)
        want += (np.array(first_closest(piece, x, y)) + batched._offset[i]).tolist()
    order = rng.permutation(len(want))  # the rows of every corner interleaved
    got = batched._closest_samples(np.concatenate(index)[order], np.concatenate(px)[order],
                                   np.concatenate(py)[order])
    assert got.tolist() == np.array(want)[order].tolist()


def test_every_search_window_of_a_corner_holds_its_own_samples_then_copies_of_its_last() -> None:
    # A window of three blocks from any of the corner's samples on: the samples from there, and
    # past the corner's end its last sample again (never the next corner's, nor the first's).
    reference = planned(ZIGZAG_CORNERS, limits_of(0.5, 0.1, tolerance_m=0.3))
    batched = BatchPlannedPath(reference, 1)
    corners = [(i, p) for i, p in enumerate(reference.pieces) if isinstance(p, CornerPiece)]
    assert len(corners) >= 2
    for index, piece in corners:
        xs, ys = np.array(piece.xs), np.array(piece.ys)
        for j in range(xs.size):
            row = batched._padded_offset[index] + j
            want = np.minimum(np.arange(j, j + 3 * _BLOCK), xs.size - 1)
            assert batched._window_x[row].tolist() == xs[want].tolist()
            assert batched._window_y[row].tolist() == ys[want].tolist()


def test_about_the_hairpins_centre_the_closest_sample_is_blocks_from_the_nearest_block_centre() -> None:
    # (What the hairpin above is for.) Blocks of 16 samples, their centres the samples' mean.
    reference = planned(HAIRPIN, limits_of(0.5, 0.1, tolerance_m=0.3))
    piece = next(p for p in reference.pieces if isinstance(p, CornerPiece))
    xs, ys = np.array(piece.xs), np.array(piece.ys)
    starts = np.arange(0, xs.size, 16)
    bx, by = np.add.reduceat(xs, starts) / np.diff([*starts, xs.size]), np.add.reduceat(ys, starts) / np.diff(
        [*starts, xs.size])
    cx, cy = centre_of_curvature(piece, xs.size // 2)
    rng = np.random.default_rng(8)
    px, py = cx + rng.uniform(-0.01, 0.01, 3000), cy + rng.uniform(-0.01, 0.01, 3000)
    closest_block = np.array(first_closest(piece, px, py)) // 16
    nearest_block = np.argmin((bx[None, :] - px[:, None]) ** 2 + (by[None, :] - py[:, None]) ** 2, axis=1)
    apart = closest_block - nearest_block
    assert (apart == 2).any() and (apart >= 3).any() and (apart <= -2).any()
    assert abs(piece.thetas[-1]) > math.radians(155.0)


def test_points_equally_far_from_two_samples_of_different_blocks_take_the_first() -> None:
    # On the perpendicular bisector of sample j (an early block) and sample k (a later one), both
    # the closest: the first smallest is j, which the window about the nearest block centre may
    # not hold.
    reference = planned(ELL, limits_of(0.5, 0.1, tolerance_m=0.3))
    batched = BatchPlannedPath(reference, 1)
    index, piece = next((i, p) for i, p in enumerate(reference.pieces) if isinstance(p, CornerPiece))
    xs, ys = np.array(piece.xs), np.array(piece.ys)
    n = xs.size
    pairs = [(j, n - 1 - j) for j in range(0, n // 2 - 20, 5)]
    px, py, want = [], [], []
    for j, k in pairs:
        mx, my = 0.5 * (xs[j] + xs[k]), 0.5 * (ys[j] + ys[k])
        nx, ny = -(ys[k] - ys[j]), xs[k] - xs[j]  # along the bisector, towards the curve's centre
        for t in (0.5, 1.0, 2.0):
            x, y = mx + t * nx, my + t * ny
            d_sq = (xs - x) ** 2 + (ys - y) ** 2
            px.append(x)
            py.append(y)
            want.append(int(np.argmin(d_sq)))
    got = batched._closest_sample(index, arr(px), arr(py))
    assert got.tolist() == want


# --- the rover's closest point on the path -----------------------------------------------------------------


def points_about_the_corners(reference: PlannedWaypointPath) -> list[tuple[float, float]]:
    """On a corner's samples (every third, and every one of its first and last four), beside them
    on both sides, and midway between two, for every corner; and about every joint of two pieces."""
    out: list[tuple[float, float]] = []
    for p in reference.pieces:
        if not isinstance(p, CornerPiece):
            continue
        n = len(p.xs)
        for i in sorted({*range(0, n, 3), *range(4), *range(n - 4, n)}):
            x, y, th = p.xs[i], p.ys[i], p.thetas[i]
            out += [(x, y)] + [(x - d * math.sin(th), y + d * math.cos(th)) for d in (0.003, -0.003, 0.05)]
            if i + 1 < n:
                out.append((0.5 * (x + p.xs[i + 1]), 0.5 * (y + p.ys[i + 1])))
    for p in reference.pieces[1:]:
        pose, _ = reference.smooth_pose_at(p.s_start_m)
        c, s = math.cos(pose.theta_rad), math.sin(pose.theta_rad)
        for along, off in ((-0.01, 0.02), (-0.01, -0.02), (0.0, 0.1), (0.01, 0.02), (0.005, -0.3)):
            out.append((pose.x_m + along * c - off * s, pose.y_m + along * s + off * c))
    return out


def assert_sampled_alike(got: object, scalars: Sequence[PlannedWaypointPath], t_s: float,
                         robots: Sequence[tuple[float, float]], batched: BatchPlannedPath) -> None:
    wants = [scalar.sample(t_s, Pose2D(r[0], r[1], 0.0)) for scalar, r in zip(scalars, robots, strict=True)]
    for name, column in (("x_m", [w.pose.x_m for w in wants]), ("y_m", [w.pose.y_m for w in wants]),
                         ("theta_rad", [w.pose.theta_rad for w in wants]), ("v_d", [w.v_d for w in wants]),
                         ("w_d", [w.w_d for w in wants])):
        np.testing.assert_allclose(getattr(got, name), column, rtol=1e-12, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(batched.s_robot_m, [s.s_robot_m for s in scalars], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["ell", "about-origin", "slanted"])
def test_the_closest_point_searched_over_the_whole_path_is_the_scalar_paths(name: str) -> None:
    # The rovers wait at the start while their desired point (free to lead by 100 m) runs to the
    # end: then each rover's closest point is searched over every piece, in order. Each is put
    # about a corner or a joint; then each moves on 2 cm (searched from its own piece on).
    def make() -> PlannedWaypointPath:
        return planned(PATHS[name], limits_of(0.5, 0.1), free_lead_m=100.0, max_lead_m=200.0)

    robots = points_about_the_corners(make())
    n = len(robots)
    scalar, batched = make(), BatchPlannedPath(make(), n)
    start = PATHS[name][0]
    k = 0
    while scalar.s_d_m < scalar.smooth_length_m:
        dt = 0.0 if k == 0 else 0.2
        scalar.sample(0.2 * k, Pose2D(start[0], start[1], 0.0))
        batched.sample(k, 0.2 * k, dt, np.full(n, start[0]), np.full(n, start[1]))
        k += 1
        assert k < 500
    scalars = [copy.copy(scalar) for _ in range(n)]  # (its state is numbers; its pieces are immutable)
    got = batched.sample(k, 0.2 * k, 0.2, arr([r[0] for r in robots]), arr([r[1] for r in robots]))
    assert_sampled_alike(got, scalars, 0.2 * k, robots, batched)
    moved = [(x + 0.02, y - 0.01) for x, y in robots]
    got = batched.sample(k + 1, 0.2 * (k + 1), 0.2, arr([r[0] for r in moved]), arr([r[1] for r in moved]))
    assert_sampled_alike(got, scalars, 0.2 * (k + 1), moved, batched)


# --- the waypoint path: each rover searches its own run of segments ----------------------------------------

ZIGZAG = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0), (0.0, 2.0)]


def _lead_one_rover_leave_the_other(scalars: list[WaypointPath], batched: BatchWaypointPath | BatchPlannedPath,
                                    steps: int) -> None:
    """Rover 0 rides on its desired point, rover 1 waits at the origin; at the last step rover 0
    stands at (-0.1, 1.8). Every step, both batch rows are held to their scalar paths."""
    rover = (0.0, 0.0)
    for k in range(steps):
        t = 0.1 * k
        if k == steps - 1:
            rover = (-0.1, 1.8)
        robots = [rover, (0.0, 0.0)]
        got = batched.sample(k, t, 0.0 if k == 0 else 0.1, arr([r[0] for r in robots]), arr([r[1] for r in robots]))
        wants = [s.sample(t, Pose2D(r[0], r[1], 0.0)) for s, r in zip(scalars, robots, strict=True)]
        np.testing.assert_allclose(got.x_m, [w.pose.x_m for w in wants], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.v_d, [w.v_d for w in wants], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(batched.s_robot_m, [s.s_robot_m for s in scalars], rtol=1e-12, atol=1e-12)
        rover = (float(got.x_m[0]), float(got.y_m[0]))  # on its desired point


@pytest.mark.usefixtures("each_distance_search")
def test_a_rover_searches_only_its_own_segments_when_another_searches_more() -> None:
    # Rover 0 keeps up with its desired point, rover 1 waits at the start: rover 0 searches its one
    # segment while rover 1 searches three. Then rover 0 stands 10 cm beside the last segment,
    # past its own: its closest point stays on its own segment (the end of the third), as the
    # scalar path finds it, and so does the speed it is given.
    def make() -> WaypointPath:
        return WaypointPath(ZIGZAG, 1.0, 0.0, 0.8)

    scalars = [make(), make()]
    _lead_one_rover_leave_the_other(scalars, BatchWaypointPath(make(), 2), 40)
    assert 3.0 < scalars[0].s_d_m < 5.0  # the point on the third segment
    assert scalars[0].s_robot_m == pytest.approx(5.0, **EXACT)  # the third's end, not the fourth


def test_a_rover_on_the_planned_path_searches_only_its_own_pieces_when_another_searches_more() -> None:
    # As on the waypoint path: rover 0 keeps up with its desired point (free to lead by 100 m,
    # so both points move alike), rover 1 waits at the start and searches every piece up to its
    # point. Each is the only one on its kind of piece at times (a straight, a corner's curve).
    def make() -> PlannedWaypointPath:
        return planned(ZIGZAG, limits_of(0.5, 0.1, tolerance_m=0.1), free_lead_m=100.0, max_lead_m=200.0)

    scalars = [make(), make()]
    _lead_one_rover_leave_the_other(scalars, BatchPlannedPath(make(), 2), 60)
    last_piece = scalars[0].pieces[-1]
    assert scalars[0].s_d_m < last_piece.s_start_m  # the point not yet on the last leg
    assert scalars[0].s_robot_m < last_piece.s_start_m  # nor the rover's closest point, 10 cm beside it


# --- the distance to the path: a point that jumps ------------------------------------------------------------


@pytest.mark.usefixtures("each_distance_search")
def test_a_point_that_jumps_across_the_origin_is_measured_against_every_segment_again() -> None:
    # Twice round a square about the origin, every segment within the window: after the first
    # search a row measures only its anchor and the anchor's neighbours while it cannot have left
    # them. Each rover jumps to the opposite side (by x only, by y only, by both): its closest
    # segment is then the one facing its last (on the second lap where the first lap's is behind
    # it: the path is followed in order), which only a search of the whole window finds.
    square = Polyline([(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0), (1.0, 1.0),
                       (-1.0, 1.0), (-1.0, -0.9)])
    walks = [[(0.9, 0.1), (-0.9, 0.1)], [(0.1, 0.9), (0.1, -0.9)], [(0.3, -0.9), (-0.3, 0.9)],
             [(0.2, -0.95), (0.2, -0.9)]]
    distance = BatchPathDistance(square, len(walks), window_m=100.0)
    trackers = [PathTracker(square, window_m=100.0) for _ in walks]
    for k in range(2):
        points = [w[k] for w in walks]
        got = distance.distance(arr([p[0] for p in points]), arr([p[1] for p in points]))
        want = [abs(t.project(*p).distance_m) for t, p in zip(trackers, points, strict=True)]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    # By hand: each is 0.1 m inside the side it jumped to (the last one crept 5 cm, still 0.1 m in).
    np.testing.assert_allclose(got, [0.1, 0.1, 0.1, 0.1], rtol=1e-12, atol=1e-12)


def measure_both(path: Polyline, window_m: float, walks: Sequence[Sequence[tuple[float, float]]]) -> BatchPathDistance:
    """Each step's distance and closest arc length of every rover, the batch's against the scalar
    tracker's."""
    distance = BatchPathDistance(path, len(walks), window_m=window_m)
    trackers = [PathTracker(path, window_m=window_m) for _ in walks]
    for k in range(len(walks[0])):
        points = [w[k] for w in walks]
        got = distance.distance(arr([p[0] for p in points]), arr([p[1] for p in points]))
        projections = [t.project(*p) for t, p in zip(trackers, points, strict=True)]
        np.testing.assert_allclose(got, [abs(p.distance_m) for p in projections], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(distance.s_m, [p.s_m for p in projections], rtol=1e-12, atol=1e-12)
    return distance


@pytest.mark.usefixtures("each_distance_search")
def test_a_segment_that_comes_into_the_window_is_measured_as_soon_as_it_does() -> None:
    # The path comes back to 5 cm above its own third segment; the 2.4 m window about the rover's
    # last closest point leaves that return out until the rover has moved 20 cm on (forward) or
    # back (the path reversed). Then the rover stays put: only the window's change sends it to
    # the whole search, which finds the return 4 cm away (the rover's offset (-1.3, -0.9) from
    # the return's start (3, 1), across its direction (-1.3, -0.95): 0.065 / |(1.3, 0.95)|).
    points = [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0), (3.0, 1.0), (1.7, 0.05)]
    walk = [(1.5, 0.1), (1.7, 0.1), (1.7, 0.1)]
    for path_points in (points, points[::-1]):
        distance = measure_both(Polyline(path_points), 2.4, [walk])
        assert distance.distance(arr([1.7]), arr([0.1]))[0] == pytest.approx(0.065 / math.hypot(1.3, 0.95), **EXACT)


@pytest.mark.usefixtures("each_distance_search")
def test_a_rover_with_fewer_segments_in_its_window_than_another_measures_only_its_own() -> None:
    # The path of the test above, a 2 m window. Rover 0 at arc length 1.5 has segments 0..3 in its
    # window; rover 1 at 2.5 has all five. Rover 0 then moves under the way back (4 cm below it,
    # 10 cm above the first leg): still out of its window, the way back is not its closest point.
    path = Polyline([(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0), (3.0, 1.0), (1.7, 0.05)])
    distance = measure_both(path, 2.0, [[(1.5, 0.1), (1.7, 0.1)], [(2.5, -0.1), (2.5, -0.1)]])
    assert distance.s_m[0] == pytest.approx(1.7, **EXACT)


@pytest.mark.usefixtures("each_distance_search")
def test_a_point_equally_far_from_the_anchor_and_its_next_takes_the_first() -> None:
    # An L: anchored on its first leg, the rover moves to the bisector of the corner, 0.5 m from
    # each leg: the first (the anchor, arc length 1.5) is its closest point, as in the scalar tracker.
    corner = Polyline([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)])
    distance = measure_both(corner, 100.0, [[(1.0, 0.3), (1.5, 0.5)]])
    assert distance.s_m[0] == pytest.approx(1.5, **EXACT)


@pytest.mark.usefixtures("each_distance_search")
def test_a_segment_behind_the_last_closest_point_is_not_searched() -> None:
    # A U: anchored on its bottom, the rover moves up between the legs, 1 m from each. The left
    # leg is behind its closest point (the path is followed in order): the right leg is closest.
    u = Polyline([(0.0, 2.0), (0.0, 0.0), (2.0, 0.0), (2.0, 2.0)])
    distance = measure_both(u, 100.0, [[(1.0, 0.3), (1.0, 1.5)]])
    assert distance.s_m[0] == pytest.approx(4.0 + 1.5, **EXACT)


@pytest.mark.usefixtures("each_distance_search")
def test_a_point_that_moved_just_past_half_the_margin_is_searched_in_full() -> None:
    # Anchored on the bottom (0.2 m away), with the top 0.8 m away: a margin of 0.6 m. The rover
    # moves straight up by 0.3 m and 0.2 picometres: the top is then 0.4 pm nearer than the
    # bottom, which only a whole search finds (the anchored measure holds up to 0.3 m less 0.5 pm).
    box = Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 1.0), (0.0, 1.0)])
    distance = measure_both(box, 100.0, [[(2.0, 0.2), (2.0, 0.5 + 2e-13)]])
    assert distance.s_m[0] == pytest.approx(4.0 + 1.0 + 2.0, **EXACT)  # on the top, halfway along
