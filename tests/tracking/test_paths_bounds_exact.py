"""The input bounds of the references, each at its edge: an expression's text, syntax tree,
numbers and exponents; the check of a curve over its domain (its points and its time
budget); the most points a waypoint path may have; the exact centimetre of the end snap,
the exact millimetre below which the rest of a path drops a point, and a rover exactly
as near two pieces of a planned path."""

from __future__ import annotations

import ast
import math
from collections.abc import Iterator, Sequence
from typing import overload

import pytest

from service.tracking import paths
from service.tracking.paths import (
    ExpressionError,
    PlannedWaypointPath,
    WaypointPath,
    check_curve_finite,
    compile_expression,
)
from service.tracking.speed_profile import ProfileLimits
from service.tracking.types import NonFiniteInputError, Pose2D

ORIGIN = Pose2D(0.0, 0.0, 0.0)
LIMITS = ProfileLimits(max_speed_mps=1.0, max_turn_rate_radps=5.0, max_wheel_rim_mps=1.2, track_width_m=0.4,
                       max_accel_mps2=0.5, max_ang_accel_radps2=2.0, actuator_lag_s=0.1)


# --- expressions --------------------------------------------------------------------------------


def test_an_expression_of_1000_characters_is_accepted_and_of_1001_refused() -> None:
    # "u" and trailing blanks: three syntax nodes whatever the length.
    assert compile_expression("u" + " " * 999, "reference.x")(2.5) == 2.5
    with pytest.raises(ExpressionError, match=r"^reference\.x: expression of 1001 characters; the limit is 1000$"):
        compile_expression("u" + " " * 1000, "reference.x")


def test_an_expression_of_300_syntax_nodes_is_accepted_and_of_301_refused() -> None:
    # Counted by hand: "u" is Expression, Name, Load (3 nodes); each "+1" adds a BinOp, an Add
    # and a Constant (3), each "+u" a BinOp, an Add, a Name and a Load (4).
    three_hundred = "u" + "+1" * 99  # 3 + 3 * 99
    three_hundred_one = "u" + "+1" * 98 + "+u"  # 3 + 3 * 98 + 4
    assert len(list(ast.walk(ast.parse(three_hundred, mode="eval")))) == 300  # the count above, checked
    assert compile_expression(three_hundred, "reference.y")(0.5) == 99.5
    with pytest.raises(ExpressionError, match=r"^reference\.y: expression has 301 syntax nodes; the limit is 300$"):
        compile_expression(three_hundred_one, "reference.y")


def test_a_number_of_1e12_is_accepted_and_one_more_refused() -> None:
    assert compile_expression("1e12 * u - 1000000000000", "reference.x")(2.0) == 1e12
    assert compile_expression("-1e12", "reference.x")(0.0) == -1e12  # the minus is an operator on 1e12
    for text, shown in (("1000000000001 * u", "1000000000001"), ("u + 1.0000000000001e12", "1000000000000.1")):
        with pytest.raises(ExpressionError, match=rf"^reference\.x: number {shown} is beyond \+-1e\+12$"):
            compile_expression(text, "reference.x")


def test_an_exponent_of_64_is_accepted_and_beyond_it_refused_where_it_is_met() -> None:
    power = compile_expression("(u + 1) ** 64 + (u + 1) ** -64", "reference.x")
    assert power(1.0) == 2.0**64 + 2.0**-64
    for text, exponent in (("u ** 65", "65.0"), ("(u + 1) ** -64.5", "-64.5")):
        with pytest.raises(ValueError, match=rf"cannot be evaluated at u = 0: .*exponent {exponent} is beyond \+-64$"):
            compile_expression(text, "reference.x")
    # An exponent that only grows past the bound later fails there, naming u.
    grows = compile_expression("2 ** (u * 10)", "reference.y")
    assert grows(6.4) == 2.0**64
    with pytest.raises(ExpressionError, match=r"^reference\.y: at u = 6\.5: exponent 65\.0 is beyond \+-64$"):
        grows(6.5)


@pytest.mark.parametrize(("text", "shown"), [("u + True", "bool True"), ("u + 'a'", "str 'a'"),
                                             ("u * b'1'", "bytes b'1'"), ("None", "NoneType None")])
def test_constants_other_than_real_numbers_are_refused(text: str, shown: str) -> None:
    with pytest.raises(ExpressionError, match=rf"^reference\.x: only real numbers are allowed, not {shown}"):
        compile_expression(text, "reference.x")


@pytest.mark.parametrize("text", ["atan2(u, x=1)", "sin(u)(u)"])
def test_only_plain_calls_of_a_named_function_without_keywords_are_allowed(text: str) -> None:
    with pytest.raises(ExpressionError, match=r"^reference\.x: only plain function calls are allowed in "):
        compile_expression(text, "reference.x")


def test_a_value_that_overflows_to_infinity_or_nan_without_an_exception_is_refused() -> None:
    # Float products overflow to inf silently (no OverflowError); 1e12 ** 26 = 1e312.
    big = "u" + " * 1e12" * 26
    overflowing = compile_expression(big, "reference.x")
    assert overflowing(0.0) == 0.0
    with pytest.raises(ExpressionError, match=r"^reference\.x: at u = 1: .* is inf, not a finite number$"):
        overflowing(1.0)
    not_a_number = compile_expression(f"({big}) - ({big})", "reference.y")
    assert not_a_number(0.0) == 0.0
    with pytest.raises(ExpressionError, match=r"^reference\.y: at u = 1: .* is nan, not a finite number$"):
        not_a_number(1.0)


# --- the check of a curve over its domain ------------------------------------------------------


class RecordingCurve:
    """A curve that records where it was evaluated; not finite at ``bad_u`` and beyond."""

    def __init__(self, bad_u: float = math.inf) -> None:
        self.bad_u = bad_u
        self.us: list[float] = []

    def position(self, u: float) -> tuple[float, float]:
        self.us.append(u)
        return (math.nan if u >= self.bad_u else u, 0.0)

    def derivatives(self, u: float) -> tuple[float, float, float, float]:
        return (1.0, 0.0, 0.0, 0.0)


def test_a_curve_is_checked_at_2001_evenly_spaced_points_from_0_to_its_end() -> None:
    curve = RecordingCurve()
    check_curve_finite(curve, 4.0, "reference (x, y)")
    assert len(curve.us) == 2001
    assert curve.us[0] == 0.0 and curve.us[-1] == 4.0
    assert curve.us[1] == pytest.approx(0.002) and curve.us[1000] == pytest.approx(2.0)
    assert all(b - a == pytest.approx(0.002) for a, b in zip(curve.us, curve.us[1:], strict=False))


def test_a_curve_is_refused_at_the_first_point_where_it_is_not_finite() -> None:
    # Points every 0.002: u = 2.5 is the 1251st.
    curve = RecordingCurve(bad_u=2.5)
    with pytest.raises(ExpressionError, match=r"^reference \(x, y\): not finite at u = 2\.5 \(position and deriv"):
        check_curve_finite(curve, 4.0, "reference (x, y)")
    assert len(curve.us) == 1251


def test_a_domain_of_zero_length_is_checked_at_its_one_point() -> None:
    curve = RecordingCurve()
    check_curve_finite(curve, 0.0, "reference (x, y)")
    assert set(curve.us) == {0.0}


@pytest.mark.parametrize("u_end", [-1.0, -1e-300, math.inf, -math.inf, math.nan])
def test_a_negative_or_non_finite_domain_is_refused(u_end: float) -> None:
    curve = RecordingCurve()
    with pytest.raises(ExpressionError, match=r"^reference \(x, y\): the curve's domain \[0, .*\] is not finite$"):
        check_curve_finite(curve, u_end, "reference (x, y)")
    assert curve.us == []


class SlowCurve(RecordingCurve):
    """Each evaluation takes half a second of a fake clock (binary-exact steps)."""

    def __init__(self, clock: list[float]) -> None:
        super().__init__()
        self.clock = clock

    def position(self, u: float) -> tuple[float, float]:
        self.clock[0] += 0.5
        return super().position(u)


def test_the_check_gives_up_once_it_has_taken_more_than_2_s(monkeypatch: pytest.MonkeyPatch) -> None:
    # The time budget is read from time.perf_counter; a fake clock stands in for it (a real
    # one would make this test take seconds and depend on the machine's load). It starts at
    # 100 s; after point i the check has taken 0.5 (i + 1) s: exactly 2 s at point 3, which
    # is not more than 2 s, and 2.5 s at point 4, which is.
    clock = [100.0]
    monkeypatch.setattr(paths.time, "perf_counter", lambda: clock[0])
    curve = SlowCurve(clock)
    with pytest.raises(ExpressionError, match=r"^reference \(x, y\): evaluating the curve over u in \[0, 4\] took "
                                              r"more than 2 s at 4 of 2001 points: too costly"):
        check_curve_finite(curve, 4.0, "reference (x, y)")
    assert len(curve.us) == 5


# --- the most points of a waypoint path --------------------------------------------------------


class LazyPoints(Sequence[tuple[float, float]]):
    """``count`` points along x, 1 m apart, made when read: a million of them cost nothing
    until a path walks them. ``bad_index`` is NaN."""

    def __init__(self, count: int, bad_index: int | None = None) -> None:
        self.count, self.bad_index = count, bad_index
        self.read = 0

    def __len__(self) -> int:
        return self.count

    @overload
    def __getitem__(self, index: int) -> tuple[float, float]: ...
    @overload
    def __getitem__(self, index: slice) -> Sequence[tuple[float, float]]: ...

    def __getitem__(self, index: int | slice) -> tuple[float, float] | Sequence[tuple[float, float]]:
        if isinstance(index, slice):
            raise TypeError("not sliced here")
        if not 0 <= index < self.count:
            raise IndexError(index)
        self.read += 1
        return (math.nan if index == self.bad_index else float(index), 0.0)

    def __iter__(self) -> Iterator[tuple[float, float]]:
        return (self[i] for i in range(self.count))


def test_a_path_of_a_million_points_passes_the_size_check_and_one_more_is_refused_unread() -> None:
    assert WaypointPath.MAX_POINTS == 1_000_000
    # A million: the size is fine, the points are checked next (the first is bad: one is read).
    exactly = LazyPoints(1_000_000, bad_index=0)
    with pytest.raises(NonFiniteInputError, match="waypoint 0"):
        WaypointPath(exactly, 1.0, 0.0, 0.0)
    assert exactly.read == 1
    # One more is refused by its size, before a point is read.
    beyond = LazyPoints(1_000_001)
    with pytest.raises(ValueError, match=r"^a waypoint path has at most 1000000 points, got 1000001$"):
        WaypointPath(beyond, 1.0, 0.0, 0.0)
    assert beyond.read == 0


def test_a_lazy_sequence_of_points_makes_the_same_path_as_a_list() -> None:
    # (So the size check above is on a sequence the path takes like any other.)
    lazy = WaypointPath(LazyPoints(4), 1.0, 0.0, 0.0)
    assert lazy.points == [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0)] and lazy.length_m == 3.0


# --- the end snap at exactly one centimetre ----------------------------------------------------


def test_exactly_one_centimetre_left_is_not_snapped_and_less_is() -> None:
    # A 2 cm path and the rover at its middle: 0.02 - 0.01 is exactly 0.01 in binary.
    path = WaypointPath([(0.0, 0.0), (0.02, 0.0)], v0_mps=1.0, tau_s=0.0, tau2_m=0.0)
    at_edge = path.sample(0.0, Pose2D(0.01, 0.0, 0.0))
    assert path.length_m - path.s_robot_m == 0.01
    assert not at_edge.finished and path.s_d_m == 0.0
    past = path.sample(0.0, Pose2D(0.0101, 0.0, 0.0))
    assert past.finished and path.s_d_m == 0.02


def test_the_planned_path_keeps_its_point_at_exactly_one_centimetre_left_and_snaps_below() -> None:
    path = PlannedWaypointPath([(0.0, 0.0), (0.02, 0.0)], 1.0, 0.0, LIMITS)
    assert path.smooth_length_m == 0.02
    at_edge = path.sample(0.0, Pose2D(0.01, 0.0, 0.0))
    # The point is kept level with the rover, exactly 1 cm short of the end: not snapped.
    assert (path.s_robot_m, path.s_d_m) == (0.01, 0.01)
    assert not at_edge.finished and at_edge.remaining_m == 0.01
    past = path.sample(0.0, Pose2D(0.0101, 0.0, 0.0))
    assert past.finished and path.s_d_m == 0.02 and past.pose.x_m == 0.02


# --- the rest of a path drops a point within a millimetre of the one before --------------------


def test_the_rest_of_a_path_drops_a_closest_point_exactly_a_millimetre_from_the_rover() -> None:
    path = WaypointPath([(0.0, 0.0), (1.0, 0.0)], v0_mps=1.0, tau_s=0.0, tau2_m=0.0)
    # 1 mm behind the start: its closest point, the start, is exactly 1 mm away: dropped.
    assert path.remaining_from(Pose2D(-0.001, 0.0, 0.0)).points == [(-0.001, 0.0), (1.0, 0.0)]
    # 2 mm behind it: kept, the rest leads to the start first.
    assert path.remaining_from(Pose2D(-0.002, 0.0, 0.0)).points == [(-0.002, 0.0), (0.0, 0.0), (1.0, 0.0)]


# --- a rover exactly as near two pieces of a planned path ---------------------------------------


def test_a_rover_at_the_joint_of_two_pieces_is_on_the_earlier_so_it_stays_in_the_search() -> None:
    # Two collinear legs make two straight pieces joined at (1, 0); the path then turns back
    # along y = 1. The rover exactly at the joint is as near the first piece (its end) as the
    # second (its start): it is taken to be on the first, so the next search starts there.
    path = PlannedWaypointPath([(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)], 1.0, 0.0, LIMITS)
    first, second = path.pieces[0], path.pieces[1]
    assert (first.kappa_radpm, second.kappa_radpm, first.s_end_m, second.s_start_m) == (0.0, 0.0, 1.0, 1.0)
    path.s_d_m = path.smooth_length_m  # the whole path in the search
    path._project_robot_smooth(Pose2D(1.0, 0.0, 0.0))
    assert (path.s_robot_m, path._robot_piece) == (1.0, 0)
    # Back beside the first piece, nearer it (0.4 m) than the return leg (0.6 m): still on the
    # first piece, at the joint (its closest point never moves back).
    path._project_robot_smooth(Pose2D(0.5, 0.4, 0.0))
    assert (path.s_robot_m, path._robot_piece) == (1.0, 0)


# --- a planned path with nothing to smooth ------------------------------------------------------


@pytest.mark.parametrize("points", [[(0.0, 0.0), (1e-6, 0.0)], [(0.0, 0.0), (5e-7, 0.0), (1e-6, 0.0)]])
def test_a_planned_path_of_no_leg_longer_than_a_micrometre_and_no_corner_is_refused_by_name(
        points: list[tuple[float, float]]) -> None:
    # The smoothed path keeps straights longer than 1e-6 m only: here nothing is left to follow.
    with pytest.raises(ValueError, match=r"^a planned waypoint path needs a leg longer than 1e-06 m or a corner; "
                                         rf"got {len(points)} points over 1e-06 m$"):
        PlannedWaypointPath(points, 1.0, 0.0, LIMITS)


def test_a_planned_path_just_longer_than_a_micrometre_is_one_straight() -> None:
    path = PlannedWaypointPath([(0.0, 0.0), (2e-6, 0.0)], 1.0, 0.0, LIMITS)
    assert len(path.pieces) == 1 and path.smooth_length_m == 2e-6
