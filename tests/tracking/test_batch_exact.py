"""The array form of the tracker (:mod:`service.tracking.batch`), by what it computes: every
candidate of a mixed batch (its own gains, limits, rover, state) equals the scalar core's answer
for it (the scalar functions are tested on their own, by hand), and a few values worked by hand.
Nothing here reads the batch's private state, so a faster rewrite of it is held to the same."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence

import numpy as np
import pytest

from service.tracking import batch
from service.tracking.batch import (
    BatchController,
    BatchGains,
    BatchLimits,
    BatchPathDistance,
    BatchPlannedPath,
    BatchTrajectory,
    BatchWaypointPath,
    batch_reference,
)
from service.tracking.control import (
    BacksteppingController,
    BacksteppingGains,
    Controller,
    DiscretePathController,
    LocalError,
    NeurodynamicController,
    NeurodynamicGains,
    ShuntingParams,
    local_error,
    shunting_step,
)
from service.tracking.geometry import PathTracker, Polyline
from service.tracking.kinematics import integrate_arc, twist_from_wheel_speeds, wheel_speeds_from_twist
from service.tracking.limits import RoverLimits, apply_limits
from service.tracking.paths import Circle, Line, PlannedWaypointPath, TimeWarp, Trajectory, WaypointPath
from service.tracking.predictor import PredictorParams, lagged_twist, predict_pose
from service.tracking.speed_profile import PathPiece, ProfileLimits, braking_speed_mps
from service.tracking.types import Pose2D, Twist2D, WheelSpeeds, wrap_angle_rad

EXACT = {"rel": 1e-12, "abs": 1e-12}
PLANNED_LIMITS = ProfileLimits(max_speed_mps=1.0, max_turn_rate_radps=5.0, max_wheel_rim_mps=1.2,
                               track_width_m=0.4, max_accel_mps2=0.5, max_ang_accel_radps2=2.0, actuator_lag_s=0.1)


def arr(values: Sequence[float]) -> batch.Array:
    return np.array(values, dtype=np.float64)


# --- angles, the local error, the shunting neuron --------------------------------------------------


def test_angles_wrap_as_the_scalar_wrap_does() -> None:
    angles = [-7.0, -math.pi, -3.0, -1e-9, 0.0, 1.0, 3.0, math.pi, 4.0, 7.5, 20.0]
    got = batch.wrap_angle_rad(arr(angles))
    assert got.tolist() == pytest.approx([wrap_angle_rad(a) for a in angles], **EXACT)
    assert got[7] == -math.pi and got[8] == pytest.approx(4.0 - 2.0 * math.pi)  # by hand: [-pi, pi)


def test_each_candidates_local_error_is_the_scalar_one() -> None:
    current = [(0.0, 0.0, 0.0), (1.0, -2.0, 2.5), (-3.0, 0.5, -1.0), (2.0, 2.0, 3.1)]
    desired = [(1.0, 0.0, 0.5), (0.0, 1.0, -2.9), (-3.0, -0.5, 1.0), (2.5, 1.0, -3.1)]
    e_D, e_L, e_theta = batch.local_error(*(arr([c[i] for c in current]) for i in range(3)),
                                          *(arr([d[i] for d in desired]) for i in range(3)))
    for i, (c, d) in enumerate(zip(current, desired, strict=True)):
        want = local_error(Pose2D(*c), Pose2D(*d))
        assert (e_D[i], e_L[i], e_theta[i]) == pytest.approx((want.e_D, want.e_L, want.e_theta), **EXACT)
    # By hand: the first desired point is 1 m straight ahead; the heading error is 0.5.
    assert (e_D[0], e_L[0], e_theta[0]) == pytest.approx((1.0, 0.0, 0.5), **EXACT)


def test_each_candidates_neuron_steps_as_the_scalar_one_with_its_own_parameters() -> None:
    x, u = arr([0.0, 0.3, -0.2, 1.5, -2.0]), arr([1.0, -2.0, 0.0, 4.0, -0.5])
    A, B, D = arr([1.0, 2.0, 5.0, 0.5, 3.0]), arr([1.0, 3.0, 1.0, 2.0, 0.5]), arr([1.0, 0.5, 2.0, 4.0, 3.0])
    for dt in (0.0, 0.01, 0.4, 10.0):
        got = batch.shunting_step(x, u, A, B, D, dt)
        for i in range(x.size):
            want = shunting_step(float(x[i]), float(u[i]), ShuntingParams(float(A[i]), float(B[i]), float(D[i])), dt)
            assert got[i] == pytest.approx(want, **EXACT)
    # By hand, A = B = D = 1 from rest: u = 1 decays toward 1/2 at rate 2, u = -2 toward -2/3 at rate 3.
    one = np.ones(2)
    got = batch.shunting_step(np.zeros(2), arr([1.0, -2.0]), one, one, one, math.log(2.0) / 2.0)
    assert got.tolist() == pytest.approx([0.5 - 0.5 / 2.0, -2.0 / 3.0 + (2.0 / 3.0) * 2.0 ** (-1.5)], **EXACT)


# --- gains and controllers ---------------------------------------------------------------------------


def test_neuro_gains_broadcast_a_single_value_to_every_candidate() -> None:
    gains = BatchGains.neuro("discrete", np.array(2.0), arr([1.0, 2.0, 3.0]), np.array(5.0), np.array(3.0),
                             arr([3.0, 3.0, 1.0]))
    assert gains.n == 3 and gains.kind == "discrete"
    assert gains.k2.tolist() == [2.0, 2.0, 2.0] and gains.k3.tolist() == [1.0, 2.0, 3.0]
    assert gains.A.tolist() == [5.0] * 3 and gains.B.tolist() == [3.0] * 3 and gains.D.tolist() == [3.0, 3.0, 1.0]
    kept = gains.take(np.array([2, 0]))
    assert kept.n == 2 and kept.k3.tolist() == [3.0, 1.0] and kept.D.tolist() == [1.0, 3.0]
    back = BatchGains.backstepping(arr([1.0, 2.0]), np.array(3.0), arr([4.0, 5.0]))
    assert back.kind == "backstepping" and back.n == 2
    assert (back.c1.tolist(), back.c2.tolist(), back.c3.tolist()) == ([1.0, 2.0], [3.0, 3.0], [4.0, 5.0])
    assert back.take(np.array([1])).c1.tolist() == [2.0]


@pytest.mark.parametrize("field", ["k2", "k3", "A", "B", "D"])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_every_neuro_gain_must_be_finite_and_positive_in_every_candidate(field: str, bad: float) -> None:
    values = {name: arr([1.0, 2.0, 3.0]) for name in ("k2", "k3", "A", "B", "D")}
    values[field][1] = bad
    with pytest.raises(ValueError, match=rf"^BatchGains\.{field} must be finite and > 0$"):
        BatchGains.neuro("neurodynamic", values["k2"], values["k3"], values["A"], values["B"], values["D"])


ERRORS = [  # per step, per candidate: (e_D, e_L, e_theta, v_d, w_d, dt)
    [(0.5, -0.2, 0.3, 0.8, 0.1), (-0.3, 0.4, -1.0, 0.5, -0.2), (2.0, 1.0, 2.5, 1.2, 0.0)],
    [(0.4, -0.1, 0.2, 0.8, 0.1), (-0.2, 0.3, -0.8, 0.6, -0.1), (1.5, 0.5, 2.0, 1.0, 0.3)],
    [(0.1, 0.0, -0.1, 0.7, 0.0), (0.0, 0.2, -0.5, 0.6, 0.0), (1.0, 0.2, 1.0, 0.9, 0.2)],
    [(0.0, 0.05, 0.0, 0.5, -0.3), (0.1, 0.1, -0.2, 0.4, 0.1), (0.5, 0.1, 0.5, 0.8, 0.1)],
]
DTS = [0.0, 0.05, 0.1, 0.02]


def run_controllers(gains: BatchGains, scalars: list[Controller]) -> None:
    controller = BatchController(gains)
    for errors, dt in zip(ERRORS, DTS, strict=True):
        columns = [arr([e[i] for e in errors]) for i in range(5)]
        v_c, w_c = controller.step(*columns, dt)
        for i, (e, scalar) in enumerate(zip(errors, scalars, strict=True)):
            want = scalar.step(LocalError(e[0], e[1], e[2]), e[3], e[4], dt)
            assert (v_c[i], w_c[i]) == pytest.approx((want.v_c, want.w_c), **EXACT)


@pytest.mark.parametrize("kind", ["discrete", "neurodynamic"])
def test_each_neuro_candidate_is_its_own_scalar_controller(kind: str) -> None:
    k2, k3, A, B, D = [2.0, 1.0, 4.0], [3.0, 6.0, 1.0], [5.0, 2.0, 10.0], [3.0, 1.0, 2.0], [3.0, 4.0, 0.5]
    gains = BatchGains.neuro(kind, arr(k2), arr(k3), arr(A), arr(B), arr(D))  # type: ignore[arg-type]
    cls = DiscretePathController if kind == "discrete" else NeurodynamicController
    scalars: list[Controller] = [cls(NeurodynamicGains(k2[i], k3[i], ShuntingParams(A[i], B[i], D[i])))
                                 for i in range(3)]
    run_controllers(gains, scalars)


def test_each_backstepping_candidate_is_its_own_scalar_controller() -> None:
    c1, c2, c3 = [1.0, 3.0, 0.5], [2.0, 5.0, 1.0], [3.0, 1.0, 2.0]
    scalars: list[Controller] = [BacksteppingController(BacksteppingGains(c1[i], c2[i], c3[i])) for i in range(3)]
    run_controllers(BatchGains.backstepping(arr(c1), arr(c2), arr(c3)), scalars)


def test_the_discrete_controller_by_hand_over_its_first_two_steps() -> None:
    # Neurons at rest; the first step (dt = 0) holds them there: v_c = v_r cos 0, w_c = w_d + k2 v_r e_L.
    controller = BatchController(BatchGains.neuro("discrete", *(np.array(g) for g in (2.0, 3.0, 1.0, 1.0, 1.0))))
    v_c, w_c = controller.step(arr([1.0]), arr([0.5]), arr([0.3]), arr([0.8]), arr([0.1]), 0.0)
    assert (v_c[0], w_c[0]) == pytest.approx((0.8, 0.1 + 2.0 * 0.8 * 0.5), **EXACT)
    # Then both neurons step with the held inputs (e_D = 1, e_theta = 0.3) over ln 2 / 2.
    dt = math.log(2.0) / 2.0
    v_s = 0.5 * (1.0 - 0.5)  # rate 2, towards 1/2: exp(-2 dt) = 1/2
    beta = (0.3 / 1.3) * (1.0 - 2.0 ** (-0.65))  # rate 1.3, towards 0.3 / 1.3
    v_c, w_c = controller.step(arr([0.0]), arr([0.0]), arr([0.0]), arr([0.8]), arr([0.0]), dt)
    assert (v_c[0], w_c[0]) == pytest.approx((v_s + 0.8 * math.cos(beta), 3.0 * 0.8 * math.sin(beta)), **EXACT)


def test_a_controller_that_keeps_some_candidates_runs_them_on_as_before() -> None:
    k2, k3 = [2.0, 1.0, 4.0], [3.0, 6.0, 1.0]
    gains = BatchGains.neuro("discrete", arr(k2), arr(k3), arr([5.0, 2.0, 10.0]), np.array(3.0), np.array(3.0))
    controller = BatchController(gains)
    scalars = [DiscretePathController(NeurodynamicGains(k2[i], k3[i], ShuntingParams([5.0, 2.0, 10.0][i], 3.0, 3.0)))
               for i in range(3)]
    for step, (errors, dt) in enumerate(zip(ERRORS, DTS, strict=True)):
        if step == 2:
            controller.take(np.array([2, 0]))  # the middle candidate ended
            scalars = [scalars[2], scalars[0]]
        rows = [errors[2], errors[0]] if step >= 2 else errors
        v_c, w_c = controller.step(*[arr([e[i] for e in rows]) for i in range(5)], dt)
        for i, (e, scalar) in enumerate(zip(rows, scalars, strict=True)):
            want = scalar.step(LocalError(e[0], e[1], e[2]), e[3], e[4], dt)
            assert (v_c[i], w_c[i]) == pytest.approx((want.v_c, want.w_c), **EXACT)


# --- the rover's limits --------------------------------------------------------------------------------

INF = math.inf
#: One candidate per case: which limit acts (or none), each with its own limits.
LIMIT_CASES = [
    # (v_c, w_c, v_prev, w_prev, max_speed, max_turn, max_wheel, max_accel, max_ang_accel)
    (0.5, 0.2, 0.45, 0.2, 1.0, 1.0, 20.0, 2.0, 2.0),  # none acts
    (2.0, 0.5, 2.0, 0.5, 1.0, 5.0, 100.0, INF, INF),  # the speed
    (-2.0, 0.5, -2.0, 0.5, 1.5, 5.0, 100.0, INF, INF),  # the speed, backwards
    (0.5, 3.0, 0.5, 3.0, INF, 1.0, 100.0, INF, INF),  # the turn rate
    (0.5, -3.0, 0.5, -3.0, INF, 2.0, 100.0, INF, INF),  # the turn rate, the other way
    (1.0, 2.0, 1.0, 2.0, INF, INF, 10.0, INF, INF),  # the faster wheel: (1 + 0.25 * 2) / 0.1 = 15 rad/s
    (2.0, 0.5, 2.0, 0.5, 1.0, 0.2, 100.0, INF, INF),  # speed and turn rate: the turn rate's factor is smaller
    (2.0, 0.0, 0.0, 0.0, INF, INF, INF, 2.0, INF),  # the acceleration
    (-2.0, 0.0, 0.0, 0.0, INF, INF, INF, 2.0, INF),  # the deceleration
    (0.0, 2.0, 0.0, 0.0, INF, INF, INF, INF, 5.0),  # the angular acceleration
    (2.0, 2.0, 0.0, 0.0, INF, INF, INF, 5.0, 2.0),  # both accelerations: the angular one's fraction is smaller
    (2.0, 2.0, 0.0, 0.0, INF, INF, INF, 2.0, 5.0),  # both: the linear one's fraction is smaller
    (0.5, 0.2, 0.5, 0.2, 0.5, 0.2, 7.0, 0.1, 0.1),  # every limit exactly at its bound: none acts
]


def limited_as_the_scalar_limiter_does(cases: list[tuple[float, ...]], dt: float,
                                       exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Each case ``(v_c, w_c, v_prev, w_prev, *limits)`` limited as one batch, each row checked
    against the scalar limiter on its own (bit for bit when ``exact``); the batch's ``v, w``."""
    columns = [arr([case[i] for case in cases]) for i in range(9)]
    limits = BatchLimits(*columns[4:], wheel_radius_m=0.1, track_width_m=0.5)
    v, w = batch.apply_limits(columns[0], columns[1], columns[2], columns[3], dt, limits)
    for i, case in enumerate(cases):
        scalar_limits = RoverLimits(*case[4:], wheel_radius_m=0.1, track_width_m=0.5)
        want = apply_limits(case[0], case[1], Twist2D(case[2], case[3]), dt, scalar_limits).twist
        if exact:
            assert (v[i], w[i]) == (want.v_mps, want.w_radps), f"case {i}"
        else:
            assert (v[i], w[i]) == pytest.approx((want.v_mps, want.w_radps), **EXACT), f"case {i}"
    return v, w


def test_each_candidate_is_limited_by_its_own_limits_as_the_scalar_limiter_does() -> None:
    v, w = limited_as_the_scalar_limiter_does(LIMIT_CASES, 0.1)
    by_hand = [(0.5, 0.2), (1.0, 0.25), (-1.5, 0.375), (0.5 / 3.0, 1.0), (0.5 / 1.5, -2.0), (2.0 / 3.0, 4.0 / 3.0),
               (0.8, 0.2), (0.2, 0.0), (-0.2, 0.0), (0.0, 0.5), (0.2, 0.2), (0.2, 0.2), (0.5, 0.2)]
    assert v.tolist() == pytest.approx([h[0] for h in by_hand], **EXACT)
    assert w.tolist() == pytest.approx([h[1] for h in by_hand], **EXACT)


def test_the_limits_of_the_candidates_kept_are_theirs() -> None:
    limits = BatchLimits(arr([1.0, 2.0, 3.0]), arr([4.0, 5.0, 6.0]), arr([7.0, 8.0, 9.0]), arr([1.5, 2.5, 3.5]),
                         arr([0.5, 0.6, 0.7]), wheel_radius_m=0.2, track_width_m=0.6)
    kept = limits.take(np.array([2, 0]))
    assert kept.max_speed_mps.tolist() == [3.0, 1.0] and kept.max_turn_rate_radps.tolist() == [6.0, 4.0]
    assert kept.max_wheel_speed_radps.tolist() == [9.0, 7.0] and kept.max_accel_mps2.tolist() == [3.5, 1.5]
    assert kept.max_ang_accel_radps2.tolist() == [0.7, 0.5]
    assert (kept.wheel_radius_m, kept.track_width_m) == (0.2, 0.6)


# --- kinematics --------------------------------------------------------------------------------------------


def test_wheel_speeds_and_back_as_the_scalar_kinematics() -> None:
    v, w = arr([1.0, -0.5, 0.0, 2.0]), arr([0.0, 1.0, -2.0, 0.3])
    left, right = batch.wheel_speeds_from_twist(v, w, 0.1, 0.5)
    for i in range(v.size):
        want = wheel_speeds_from_twist(float(v[i]), float(w[i]), 0.1, 0.5)
        assert (left[i], right[i]) == pytest.approx((want.left_radps, want.right_radps), **EXACT)
    assert (left[1], right[1]) == pytest.approx((-2.5, -7.5), **EXACT)  # by hand: (v +- 0.25 w) / 0.1
    v_back, w_back = batch.twist_from_wheel_speeds(left, right, 0.1, 0.5)
    for i in range(v.size):
        twist = twist_from_wheel_speeds(WheelSpeeds(float(left[i]), float(right[i])), 0.1, 0.5)
        assert (v_back[i], w_back[i]) == pytest.approx((twist.v_mps, twist.w_radps), **EXACT)
    assert v_back.tolist() == pytest.approx(v.tolist(), **EXACT)
    assert w_back.tolist() == pytest.approx(w.tolist(), **EXACT)


def test_each_candidate_moves_along_its_arc_as_the_scalar_unicycle() -> None:
    # Straight, a turn too small for sin(x)/x (the series), turns both ways, backwards, across +-pi.
    x, y, th = arr([0.0, 1.0, -2.0, 0.5, 3.0, 0.0]), arr([0.0, 2.0, 1.0, -1.0, 0.0, 0.0]), \
        arr([0.0, 1.0, -2.0, 3.0, -3.1, 0.2])
    v, w = arr([1.0, 0.7, 1.5, -0.8, 2.0, 1.0]), arr([0.0, 1e-6, 2.0, -1.5, -1.0, math.pi])
    dt = 0.5
    got_x, got_y, got_th = batch.integrate_arc(x, y, th, v, w, dt)
    for i in range(x.size):
        want = integrate_arc(Pose2D(float(x[i]), float(y[i]), float(th[i])), float(v[i]), float(w[i]), dt)
        assert (got_x[i], got_y[i], got_th[i]) == pytest.approx((want.x_m, want.y_m, want.theta_rad), **EXACT)
    # By hand: a half turn at pi rad/s for 0.5 s from heading 0.2 is a quarter circle of radius 1/pi.
    chord = 2.0 / math.pi * math.sin(math.pi / 4.0)
    assert (got_x[5], got_y[5], got_th[5]) == pytest.approx(
        (chord * math.cos(0.2 + math.pi / 4.0), chord * math.sin(0.2 + math.pi / 4.0), 0.2 + math.pi / 2.0), **EXACT)


# --- references -------------------------------------------------------------------------------------------


def test_a_trajectory_is_tabulated_by_the_scalar_reference_for_every_candidate() -> None:
    dt, n_steps = 0.25, 16  # to 4 s, past its 3 s duration
    reference = Trajectory(Circle(1.0, -1.0, 2.0, 0.3, 0.5), TimeWarp(tau_s=0.5, tau2_s=0.4, duration_s=3.0))
    table = BatchTrajectory(reference, 3, dt, n_steps)
    assert (table.goal_x_m, table.goal_y_m) == pytest.approx((reference.goal.x_m, reference.goal.y_m), **EXACT)
    robots = np.zeros(3)
    for k in range(n_steps + 1):
        got = table.sample(k, k * dt, dt, robots, robots)
        want = reference.sample(k * dt, Pose2D(0.0, 0.0, 0.0))
        for name, value in (("x_m", want.pose.x_m), ("y_m", want.pose.y_m), ("theta_rad", want.pose.theta_rad),
                            ("v_d", want.v_d), ("w_d", want.w_d)):
            assert getattr(got, name).tolist() == pytest.approx([value] * 3, **EXACT), (k, name)
        assert got.finished.tolist() == [want.finished] * 3
        assert want.finished == (k * dt >= 3.0)
    table.take(np.array([1]))
    assert table.sample(2, 0.5, dt, np.zeros(1), np.zeros(1)).x_m.size == 1


def sample_both(scalars: Sequence[WaypointPath], batched: batch.BatchReference, dt: float,
                robots_per_step: Sequence[Sequence[tuple[float, float]]]) -> list[list[tuple[float, ...]]]:
    """Sample the batch and each candidate's scalar path with the same robots; check them equal;
    the scalar states per step."""
    states = []
    for k, robots in enumerate(robots_per_step):
        t = k * dt
        x, y = arr([r[0] for r in robots]), arr([r[1] for r in robots])
        got = batched.sample(k, t, 0.0 if k == 0 else dt, x, y)
        row = []
        for i, (scalar, robot) in enumerate(zip(scalars, robots, strict=True)):
            want = scalar.sample(t, Pose2D(robot[0], robot[1], 0.0))
            expected = (want.pose.x_m, want.pose.y_m, want.pose.theta_rad, want.v_d, want.w_d)
            actual = (got.x_m[i], got.y_m[i], got.theta_rad[i], got.v_d[i], got.w_d[i])
            assert actual == pytest.approx(expected, **EXACT), (k, i)
            assert bool(got.finished[i]) == want.finished, (k, i)
            row.append((*expected, float(want.finished)))
        states.append(row)
    return states


def robot_walks(n_steps: int) -> list[list[tuple[float, float]]]:
    """Three rovers on an L of 4 m legs: one on the path at 0.8 m/s, one lagging beside it, one
    that cuts the corner to the second leg early (searched only once the point is there)."""
    out = []
    for k in range(n_steps):
        s = 0.08 * k
        on = (s, 0.0) if s <= 4.0 else (4.0, min(s - 4.0, 4.0))
        lag = (0.5 * s, 0.3)
        cut = (min(0.1 * k, 4.3), 0.0 if k < 20 else min(0.1 * (k - 20), 4.0))
        out.append([on, lag, cut])
    return out


ELL = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0)]


@pytest.mark.usefixtures("each_distance_search")
@pytest.mark.parametrize(("tau_s", "tau2_m"), [(0.0, 0.0), (0.5, 0.8)])
def test_each_candidate_on_a_waypoint_path_is_its_own_scalar_path(tau_s: float, tau2_m: float) -> None:
    scalars = [WaypointPath(ELL, 1.0, tau_s, tau2_m) for _ in range(3)]
    batched = batch_reference(WaypointPath(ELL, 1.0, tau_s, tau2_m), 3, 0.1, 150)
    assert isinstance(batched, BatchWaypointPath)
    assert (batched.goal_x_m, batched.goal_y_m) == (4.0, 4.0)
    states = sample_both(scalars, batched, 0.1, robot_walks(150))
    assert states[-1][0][5] == 1.0  # the rover on the path got its point to the end
    assert len({row[3] for row in states[60]}) == 3 or tau2_m == 0.0  # three speeds: three distances left
    assert states[0][0][:5] == (0.0, 0.0, 0.0, 0.0 if tau_s > 0.0 else 1.0, 0.0)  # the start ramp at t = 0


@pytest.mark.usefixtures("each_distance_search")
def test_a_waypoint_path_keeping_some_candidates_runs_them_on_as_before() -> None:
    scalars = [WaypointPath(ELL, 1.0, 0.5, 0.8) for _ in range(3)]
    batched = batch_reference(WaypointPath(ELL, 1.0, 0.5, 0.8), 3, 0.1, 80)
    walks = robot_walks(80)
    sample_both(scalars, batched, 0.1, walks[:30])
    batched.take(np.array([2, 0]))
    rest = [[row[2], row[0]] for row in walks[30:]]
    for k, robots in enumerate(rest, start=30):
        got = batched.sample(k, 0.1 * k, 0.1, arr([r[0] for r in robots]), arr([r[1] for r in robots]))
        for i, (scalar, robot) in enumerate(zip([scalars[2], scalars[0]], robots, strict=True)):
            want = scalar.sample(0.1 * k, Pose2D(robot[0], robot[1], 0.0))
            assert (got.x_m[i], got.y_m[i], got.v_d[i]) == pytest.approx((want.pose.x_m, want.pose.y_m, want.v_d),
                                                                        **EXACT)


def test_a_waypoint_path_by_hand_snaps_and_finishes() -> None:
    # 3 m east at 1 m/s, no ramps: the point moves 1 m a second; 1 cm from the end it snaps.
    batched = BatchWaypointPath(WaypointPath([(0.0, 0.0), (3.0, 0.0)], 1.0, 0.0, 0.0), 2)
    zero = np.zeros(2)
    first = batched.sample(0, 0.0, 0.0, zero, zero)
    assert first.v_d.tolist() == [1.0, 1.0] and first.x_m.tolist() == [0.0, 0.0] and not first.finished.any()
    moved = batched.sample(1, 2.985, 2.985, zero, zero)
    assert moved.x_m.tolist() == pytest.approx([2.985, 2.985], **EXACT) and not moved.finished.any()
    # One rover reaches the end (within 1 cm): its point snaps there; the other's moves on 1 mm.
    done = batched.sample(2, 2.986, 0.001, arr([2.995, 0.0]), zero)
    assert done.finished.tolist() == [True, False] and done.x_m.tolist() == pytest.approx([3.0, 2.986], **EXACT)
    # 5 mm on, the other's point is within 1 cm of the end: it snaps too.
    done = batched.sample(3, 2.991, 0.005, arr([2.995, 0.0]), zero)
    assert done.finished.tolist() == [True, True] and done.x_m.tolist() == [3.0, 3.0]


@pytest.mark.parametrize("lead", [None, (20.0, 30.0)])
def test_each_candidate_on_a_planned_path_is_its_own_scalar_path(lead: tuple[float, float] | None) -> None:
    def make() -> PlannedWaypointPath:
        if lead is None:
            return PlannedWaypointPath(ELL, 1.0, 0.5, PLANNED_LIMITS)
        return PlannedWaypointPath(ELL, 1.0, 0.5, PLANNED_LIMITS, free_lead_m=lead[0], max_lead_m=lead[1])
    scalars = [make() for _ in range(3)]
    batched = batch_reference(make(), 3, 0.1, 150)
    assert isinstance(batched, BatchPlannedPath)
    assert (batched.goal_x_m, batched.goal_y_m) == pytest.approx((4.0, 4.0), **EXACT)
    states = sample_both(scalars, batched, 0.1, robot_walks(150))
    assert any(row[0][4] != 0.0 for row in states)  # the corner turned the point (w_d = v_r kappa)
    assert states[-1][0][5] == 1.0


def _into_the_corner(make: Callable[[], PlannedWaypointPath], n: int
                     ) -> tuple[PlannedWaypointPath, PlannedWaypointPath, BatchPlannedPath, PathPiece, int]:
    """A scalar path and a batch of ``n`` rovers driven together along the smoothed path, 0.1 m a
    step, 30 % into its corner's curve: ``(guide, scalar, batched, corner, steps taken)``."""
    guide, scalar = make(), make()
    corner = next(p for p in guide.pieces if p.kappa_radpm != 0.0)
    batched = BatchPlannedPath(make(), n)
    k, s = 0, 0.0
    while s < corner.s_start_m + 0.3 * corner.length_m:
        pose, _ = guide.smooth_pose_at(s)
        scalar.sample(0.1 * k, pose)
        batched.sample(k, 0.1 * k, 0.0 if k == 0 else 0.1, np.full(n, pose.x_m), np.full(n, pose.y_m))
        k, s = k + 1, s + 0.1
    return guide, scalar, batched, corner, k


def test_the_planned_path_finds_each_rovers_closest_point_as_the_scalar_path() -> None:
    # With no lead allowed the desired point is the rover's closest point on the smoothed path.
    # The rovers drive along the path into its corner, then scatter about it, near and far: each
    # one's closest point (on the corner's curve or the legs) is the scalar path's.
    def make() -> PlannedWaypointPath:
        return PlannedWaypointPath(ELL, 1.0, 0.0, PLANNED_LIMITS, free_lead_m=0.0, max_lead_m=0.0)

    n = 300
    guide, scalar, batched, corner, k = _into_the_corner(make, n)
    middle, _ = guide.smooth_pose_at(corner.s_start_m + 0.5 * corner.length_m)
    rng = np.random.default_rng(7)
    spread = np.repeat([0.02, 0.3, 3.0], n // 3)
    px, py = middle.x_m + rng.normal(0.0, spread), middle.y_m + rng.normal(0.0, spread)
    got = batched.sample(k, 0.1 * k, 0.1, px, py)
    for i in range(n):
        want = copy.deepcopy(scalar).sample(0.1 * k, Pose2D(float(px[i]), float(py[i]), 0.0))
        assert (got.x_m[i], got.y_m[i], got.v_d[i]) == pytest.approx(
            (want.pose.x_m, want.pose.y_m, want.v_d), **EXACT), (i, px[i], py[i])
    assert np.count_nonzero(got.w_d != 0.0) > n // 10  # many rovers' closest points are on the curve


def test_the_planned_speed_at_one_point_is_the_scalar_one_up_to_the_edge_of_each_pieces_reach() -> None:
    # The L's corner caps the speed below the straights' 1 m/s: its braking curve comes down from
    # 1 m/s over the distance d where braking_speed_mps(d) = 1, its accelerating curve back up over
    # (1 - cap^2) / (2 a). Just inside those distances the corner still lowers the speed (by ~4e-5
    # m/s); the batch, asked about one point at a time, must find that as the scalar profile does.
    reference = PlannedWaypointPath(ELL, 1.0, 0.5, PLANNED_LIMITS)
    batched = BatchPlannedPath(reference, 1)
    corner = reference.pieces[1]
    cap = reference.caps_mps[1]
    assert cap < 1.0 and reference.caps_mps[0] == reference.caps_mps[2] == 1.0
    lo, hi = 0.0, 5.0  # bisect the braking distance from 1 m/s down to the cap
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if braking_speed_mps(mid, cap, 0.5, 0.1) < 1.0 else (lo, mid)
    braking_m, accelerating_m = lo, (1.0 - cap * cap) / (2.0 * 0.5)
    edges = [corner.s_start_m - braking_m * (1.0 - 1e-4), corner.s_end_m + accelerating_m * (1.0 - 1e-4)]
    grid = [reference.smooth_length_m * i / 200 for i in range(201)]
    for s in [*edges, *grid]:
        want = reference.planned_speed(s)
        assert batched.planned_speed(arr([s]))[0] == pytest.approx(want, **EXACT), s
    assert all(reference.planned_speed(s) < 1.0 - 1e-5 for s in edges)


def test_a_command_within_every_limit_passes_through_bit_for_bit() -> None:
    # 0.1 + (0.35000000000000003 - 0.1) is not 0.35000000000000003 in floats: a command that no
    # limit acts on must come out as it went in, not rebuilt from the previous one.
    v_c, w_c = arr([0.35000000000000003, 0.5]), arr([0.35000000000000003, -0.2])
    generous = BatchLimits(arr([1.0, 1.0]), arr([1.0, 1.0]), arr([50.0, 50.0]), arr([10.0, 10.0]),
                           arr([10.0, 10.0]), wheel_radius_m=0.1, track_width_m=0.5)
    v, w = batch.apply_limits(v_c, w_c, arr([0.1, 0.45]), arr([0.1, -0.15]), 0.1, generous)
    assert v.tolist() == v_c.tolist() and w.tolist() == w_c.tolist()
    assert 0.1 + (0.35000000000000003 - 0.1) != 0.35000000000000003  # (what the test relies on)


def test_a_turn_too_small_for_sin_x_over_x_uses_its_series_to_the_last_digits() -> None:
    # 1 km in 1 s turning by 1.9e-6 rad, from 1 km west of the origin: the chord factor's
    # 1 - h^2/6 (h = 0.95e-6) shows as 1.5e-10 m of x near the origin.
    h = 0.95e-6
    x, y, th = batch.integrate_arc(arr([-1000.0]), arr([0.0]), arr([0.0]), arr([1000.0]), arr([2.0 * h]), 1.0)
    chord_m = 1000.0 * (1.0 - h * h / 6.0)
    assert x[0] == pytest.approx(-1000.0 + chord_m * math.cos(h), rel=0.0, abs=1e-12)
    assert y[0] == pytest.approx(chord_m * math.sin(h), rel=0.0, abs=1e-12)
    assert th[0] == pytest.approx(2.0 * h, rel=0.0, abs=1e-15)  # (through the wrap: pi added and taken off)
    want = integrate_arc(Pose2D(-1000.0, 0.0, 0.0), 1000.0, 2.0 * h, 1.0)
    assert (x[0], y[0]) == pytest.approx((want.x_m, want.y_m), rel=0.0, abs=1e-12)


SLANTED = [(1.0, 2.0), (4.0, 3.0), (2.0, 6.0), (-1.0, 5.5)]


def test_each_candidate_on_a_slanted_path_off_the_origin_is_its_own_scalar_path() -> None:
    scalars = [WaypointPath(SLANTED, 0.8, 0.3, 0.5) for _ in range(3)]
    batched = batch_reference(WaypointPath(SLANTED, 0.8, 0.3, 0.5), 3, 0.1, 120)
    walks = [[(1.0 + 0.05 * k, 2.3 + 0.02 * k), (0.5 + 0.03 * k, 1.5 + 0.04 * k), (4.5 - 0.02 * k, 3.5 + 0.03 * k)]
             for k in range(120)]
    sample_both(scalars, batched, 0.1, walks)


def test_a_rover_exactly_at_a_corner_is_on_the_earlier_segment_as_in_the_scalar_path() -> None:
    # The rover waits exactly on the corner (4, 0) of the L, as near the first leg's end as the
    # second's start, while the point goes round it; then it backs off beside the first leg. Its
    # closest point is searched from the first leg again, as the scalar path does it.
    scalars = [WaypointPath(ELL, 1.0, 0.0, 0.8)]
    batched = batch_reference(WaypointPath(ELL, 1.0, 0.0, 0.8), 1, 0.1, 80)
    walk = [[(4.0, 0.0)] for _ in range(60)] + [[(3.0, 0.5)] for _ in range(5)]
    states = sample_both(scalars, batched, 0.1, walk)
    # By hand: beside the first leg at x = 3 the rover has 5 m to go: v_r = 1 - exp(-5 / 0.8).
    assert states[-1][0][3] == pytest.approx(1.0 - math.exp(-5.0 / 0.8), **EXACT)


def test_exactly_one_centimetre_left_is_not_snapped_in_the_batch_either() -> None:
    # 0.02 - 0.01 is exactly 0.01: not less than the snap distance.
    batched = BatchWaypointPath(WaypointPath([(0.0, 0.0), (0.02, 0.0)], 1.0, 0.0, 0.0), 2)
    got = batched.sample(0, 0.0, 0.0, arr([0.01, 0.0101]), np.zeros(2))
    assert got.finished.tolist() == [False, True] and got.x_m.tolist() == [0.0, 0.02]


@pytest.mark.parametrize(("max_speed", "accel", "lag"),
                         [(1.2, 0.8, 0.15), (1.2, 0.3, 0.15), (1.2, math.inf, 0.15), (1.2, math.inf, 1.0)])
def test_the_planned_speed_at_one_point_is_the_scalar_one_for_other_limits(max_speed: float, accel: float,
                                                                         lag: float) -> None:
    # Other numbers than the 1 m/s and 0.5 m/s^2 above (where 1 * 1 = 1 / 1 and 2 a = 1), and a rover
    # that accelerates at once but lags: its braking curve is the cap plus d / lag.
    limits = ProfileLimits(max_speed_mps=max_speed, max_turn_rate_radps=5.0, max_wheel_rim_mps=1.5,
                           track_width_m=0.4, max_accel_mps2=accel, max_ang_accel_radps2=2.0, actuator_lag_s=lag)
    reference = PlannedWaypointPath([(0.0, 0.0), (5.0, 0.0), (5.0, 5.0), (10.0, 5.0)], 1.2, 0.5, limits)
    batched = BatchPlannedPath(reference, 1)
    caps = reference.caps_mps
    assert min(caps) < max_speed
    for s in [reference.smooth_length_m * i / 400 for i in range(401)]:
        assert batched.planned_speed(arr([s]))[0] == pytest.approx(reference.planned_speed(s), **EXACT), s
    assert any(reference.planned_speed(reference.smooth_length_m * i / 400) < max_speed - 1e-3 for i in range(20, 380))


def test_the_closest_point_on_a_corner_at_the_origin_is_the_scalar_one() -> None:
    # The corner's samples straddle the origin (coordinates of both signs about a block's centre).
    points = [(-4.0, 0.0), (0.0, 0.0), (0.0, 4.0)]

    def make() -> PlannedWaypointPath:
        return PlannedWaypointPath(points, 1.0, 0.0, PLANNED_LIMITS, free_lead_m=0.0, max_lead_m=0.0)

    n = 300
    _, scalar, batched, _, k = _into_the_corner(make, n)
    rng = np.random.default_rng(11)
    spread = np.repeat([0.01, 0.1, 1.0], n // 3)
    px, py = rng.normal(0.0, spread), rng.normal(0.0, spread)
    got = batched.sample(k, 0.1 * k, 0.1, px, py)
    for i in range(n):
        want = copy.deepcopy(scalar).sample(0.1 * k, Pose2D(float(px[i]), float(py[i]), 0.0))
        assert (got.x_m[i], got.y_m[i]) == pytest.approx((want.pose.x_m, want.pose.y_m), **EXACT), i


@pytest.mark.parametrize("dt", [0.0, 0.1])
def test_commands_at_rest_and_a_zero_step_are_limited_as_the_scalar_limiter_does(dt: float) -> None:
    # 0 / 0 and inf / inf where a limit is compared with nothing to limit (at rest, no step, no
    # bound): the scalar's comparison is false there, and so nothing acts; over no time (dt = 0)
    # a command that moves cannot move at all.
    cases = [(0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 10.0, 2.0, 5.0), (0.0, 0.0, 0.0, 0.0, INF, INF, INF, INF, INF),
             (0.5, -1.0, 0.0, 0.0, 1.0, 2.0, 10.0, 2.0, 5.0), (0.5, -1.0, 0.5, -1.0, 1.0, 2.0, 10.0, 2.0, 5.0),
             (0.5, 1.0, 0.2, 0.0, INF, INF, INF, INF, 5.0), (0.0, 1.0, 0.0, 1.0, 1.0, 2.0, INF, 2.0, INF)]
    v, w = limited_as_the_scalar_limiter_does(cases, dt, exact=True)
    if dt == 0.0:  # the ones that would move stay where they were
        assert (v[2], w[2]) == (0.0, 0.0)
        assert (v[4], w[4]) == (0.2, 0.0)


def test_each_candidate_keeps_to_the_turning_radius_as_the_scalar_limiter_does() -> None:
    # A car's steering: |w| <= |v| / radius, then the other limits. 0.5 m/s at 2 rad/s with a
    # 0.5 m radius: w down to 1 rad/s, signs kept; at rest it cannot turn at all.
    cases = [(0.5, 2.0), (0.5, -2.0), (-0.5, 2.0), (0.5, 0.5), (0.0, 1.0), (2.0, 3.0), (1.0, 2.0)]
    v_c, w_c = arr([c[0] for c in cases]), arr([c[1] for c in cases])
    n = len(cases)
    limits = BatchLimits(np.full(n, 1.5), np.full(n, 2.5), np.full(n, 40.0), np.full(n, INF), np.full(n, INF),
                         wheel_radius_m=0.1, track_width_m=0.5, min_turn_radius_m=0.5)
    v, w = batch.apply_limits(v_c, w_c, v_c, w_c, 0.1, limits)
    scalar_limits = RoverLimits(1.5, 2.5, 40.0, wheel_radius_m=0.1, track_width_m=0.5, min_turn_radius_m=0.5)
    for i, (vc, wc) in enumerate(cases):
        want = apply_limits(vc, wc, Twist2D(vc, wc), 0.1, scalar_limits).twist
        assert (v[i], w[i]) == pytest.approx((want.v_mps, want.w_radps), **EXACT), i
    assert (v[:5].tolist(), w[:5].tolist()) == ([0.5, 0.5, -0.5, 0.5, 0.0], [1.0, -1.0, 1.0, 0.5, 0.0])
    # Without a radius (0) nothing of that acts: 0.5 m/s at 2 rad/s stays.
    free = BatchLimits(np.full(1, 1.5), np.full(1, 2.5), np.full(1, 40.0), np.full(1, INF), np.full(1, INF),
                       wheel_radius_m=0.1, track_width_m=0.5)
    assert batch.apply_limits(arr([0.5]), arr([2.0]), arr([0.5]), arr([2.0]), 0.1, free)[1].tolist() == [2.0]
    kept = limits.take(np.array([0]))
    assert kept.min_turn_radius_m == 0.5


def test_each_candidates_predicted_pose_is_the_scalar_predictors() -> None:
    # The model's twist follows the commands sent through the lag; the pose is carried over the lag
    # with the last command held (service.tracking.predictor, as the scalar tracker composes it).
    lag_s = 0.2
    predictor = batch.BatchPredictor(lag_s, 3)
    p = PredictorParams.of(lag_s)
    model = [(0.0, 0.0)] * 3
    poses = [(0.0, 0.0, 0.0), (1.0, -1.0, 3.0), (-2.0, 0.5, -3.1)]
    commands = [[(0.5, 0.2), (1.0, -0.5), (0.3, 2.0)], [(0.6, 0.1), (0.9, -0.4), (0.2, 2.5)],
                [(0.0, 0.0), (1.2, 0.0), (-0.3, -1.0)]]
    for step, (u, dt) in enumerate(zip(commands, [0.0, 0.05, 0.1], strict=True)):
        x, y, th = predictor.predict(arr([q[0] for q in poses]), arr([q[1] for q in poses]),
                                     arr([q[2] for q in poses]), arr([c[0] for c in u]), arr([c[1] for c in u]), dt)
        for i in range(3):
            model[i] = lagged_twist(model[i][0], model[i][1], u[i][0], u[i][1], math.exp(-dt / lag_s))
            want = predict_pose(*poses[i], model[i][0], model[i][1], u[i][0], u[i][1], p, math.cos, math.sin)
            assert (x[i], y[i], th[i]) == pytest.approx((want[0], want[1], wrap_angle_rad(want[2])), **EXACT), \
                (step, i)
    # By hand, the first step from rest with the model at rest: a command of 0 stays where it is.
    still = batch.BatchPredictor(lag_s, 1)
    got = still.predict(arr([1.0]), arr([2.0]), arr([0.5]), arr([0.0]), arr([0.0]), 0.0)
    assert [g.tolist() for g in got] == [[1.0], [2.0], [0.5]]
    predictor.take(np.array([2]))
    x, _, _ = predictor.predict(arr([0.0]), arr([0.0]), arr([0.0]), arr([0.0]), arr([0.0]), 0.1)
    m = lagged_twist(model[2][0], model[2][1], 0.0, 0.0, math.exp(-0.1 / lag_s))
    assert x[0] == pytest.approx(predict_pose(0.0, 0.0, 0.0, m[0], m[1], 0.0, 0.0, p, math.cos, math.sin)[0],
                                 **EXACT)


def test_the_planned_path_keeps_its_point_at_exactly_one_centimetre_left_in_the_batch_too() -> None:
    batched = BatchPlannedPath(PlannedWaypointPath([(0.0, 0.0), (0.02, 0.0)], 1.0, 0.0, PLANNED_LIMITS), 2)
    got = batched.sample(0, 0.0, 0.0, arr([0.01, 0.0101]), np.zeros(2))
    assert got.finished.tolist() == [False, True] and got.x_m.tolist() == [0.01, 0.02]


def test_each_candidate_on_a_slanted_planned_path_is_its_own_scalar_path() -> None:
    def make() -> PlannedWaypointPath:
        return PlannedWaypointPath(SLANTED, 0.8, 0.3, PLANNED_LIMITS)
    walks = [[(1.0 + 0.05 * k, 2.3 + 0.02 * k), (0.5 + 0.03 * k, 1.5 + 0.04 * k), (4.5 - 0.02 * k, 3.5 + 0.03 * k)]
             for k in range(120)]
    sample_both([make() for _ in range(3)], batch_reference(make(), 3, 0.1, 120), 0.1, walks)


def test_a_rover_at_the_joint_of_two_planned_pieces_is_on_the_earlier_as_in_the_scalar_path() -> None:
    # Two collinear legs make two straights joined at (1, 0), then the path turns back along y = 1.
    points = [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)]

    def make() -> PlannedWaypointPath:
        return PlannedWaypointPath(points, 1.0, 0.0, PLANNED_LIMITS, free_lead_m=20.0, max_lead_m=30.0)
    # The rover waits at the start while its point runs on to the end (the whole path searched).
    walk = [[(0.0, 0.0)] for _ in range(150)] + [[(1.0, 0.0)] for _ in range(3)] + [[(0.5, 0.4)] for _ in range(3)]
    scalar, batched = make(), BatchPlannedPath(make(), 1)
    sample_both([scalar], batched, 0.1, walk)
    # The point is at the end by then; the rover's closest point (public on both) stays at the joint.
    assert batched.s_robot_m.tolist() == [scalar.s_robot_m] == [1.0]


def test_a_planned_path_without_speed_smoothing_takes_its_target_at_once() -> None:
    limits = ProfileLimits(max_speed_mps=1.0, max_turn_rate_radps=5.0, max_wheel_rim_mps=1.2, track_width_m=0.4,
                           max_accel_mps2=0.5, max_ang_accel_radps2=2.0, actuator_lag_s=0.1, speed_smoothing_s=0.0)
    scalars = [PlannedWaypointPath(ELL, 1.0, 0.5, limits) for _ in range(3)]
    sample_both(scalars, batch_reference(PlannedWaypointPath(ELL, 1.0, 0.5, limits), 3, 0.1, 60), 0.1,
                robot_walks(60))


@pytest.mark.usefixtures("each_distance_search")
def test_the_distance_window_defaults_to_the_scalar_trackers_3_m() -> None:
    # A path that comes back 3.5 m of arc after a short first segment: the rover's closest point
    # jumps to the way back, then it is 1 cm off the first segment, which a 3 m window leaves out.
    path = Polyline([(0.0, 0.0), (0.3, 0.0), (1.7, 0.0), (1.7, 0.2), (0.0, 0.2)])
    distance, tracker = BatchPathDistance(path, 1), PathTracker(path)
    for point in ((0.1, 0.18), (0.1, 0.01)):
        got = distance.distance(arr([point[0]]), arr([point[1]]))
        assert got[0] == pytest.approx(abs(tracker.project(*point).distance_m), **EXACT)
    assert got[0] == pytest.approx(0.19, **EXACT)  # to the way back, not the 1 cm to the first segment


def test_candidates_on_different_planned_paths_of_one_batch_are_each_their_own_scalar_path() -> None:
    # One rover on two paths (the same limits and ramps): candidate i on path which[i].
    def ell() -> PlannedWaypointPath:
        return PlannedWaypointPath(ELL, 1.0, 0.5, PLANNED_LIMITS)

    def slanted() -> PlannedWaypointPath:
        return PlannedWaypointPath(SLANTED, 1.0, 0.5, PLANNED_LIMITS)
    which = np.array([1, 0, 1, 0])
    batched = BatchPlannedPath([ell(), slanted()], 4, which=which)
    scalars = [slanted(), ell(), slanted(), ell()]
    walks = [[(1.0 + 0.05 * k, 2.3 + 0.02 * k), (0.08 * k, 0.0), (4.5 - 0.02 * k, 3.5 + 0.03 * k),
              (min(0.1 * k, 4.3), 0.3)] for k in range(120)]
    sample_both(scalars, batched, 0.1, walks)
    batched.take(np.array([3, 0]))
    for k in range(120, 130):
        robots = [walks[-1][3], walks[-1][0]]
        got = batched.sample(k, 0.1 * k, 0.1, arr([r[0] for r in robots]), arr([r[1] for r in robots]))
        for i, (scalar, robot) in enumerate(zip([scalars[3], scalars[0]], robots, strict=True)):
            want = scalar.sample(0.1 * k, Pose2D(robot[0], robot[1], 0.0))
            assert (got.x_m[i], got.y_m[i], got.v_d[i]) == pytest.approx((want.pose.x_m, want.pose.y_m, want.v_d),
                                                                        **EXACT)


def test_planned_paths_of_one_batch_must_share_the_rovers_dynamics() -> None:
    slower = ProfileLimits(max_speed_mps=1.0, max_turn_rate_radps=5.0, max_wheel_rim_mps=1.2, track_width_m=0.4,
                           max_accel_mps2=0.25, max_ang_accel_radps2=2.0, actuator_lag_s=0.1)
    with pytest.raises(ValueError, match="the references of one batch need the same acceleration"):
        BatchPlannedPath([PlannedWaypointPath(ELL, 1.0, 0.5, PLANNED_LIMITS),
                          PlannedWaypointPath(SLANTED, 1.0, 0.5, slower)], 2, which=np.array([0, 1]))


@pytest.mark.usefixtures("each_distance_search")
def test_candidates_measured_against_different_paths_each_get_their_trackers_distance() -> None:
    first = Polyline([(0.0, 0.0), (6.0, 0.0), (6.0, 1.0), (0.0, 1.0)])
    second = Polyline(SLANTED)
    which = np.array([0, 1, 1, 0])
    distance = BatchPathDistance([first, second], 4, window_m=2.0, which=which)
    trackers = [PathTracker([first, second][w], window_m=2.0) for w in which]
    walks = [[(0.2 * k, 0.1), (1.0 + 0.05 * k, 2.3 + 0.02 * k), (4.5 - 0.02 * k, 3.5 + 0.03 * k),
              (6.0 - 0.2 * k, 0.9)] for k in range(30)]
    for k in range(30):
        got = distance.distance(arr([w[0] for w in walks[k]]), arr([w[1] for w in walks[k]]))
        for i, tracker in enumerate(trackers):
            assert got[i] == pytest.approx(abs(tracker.project(*walks[k][i]).distance_m), **EXACT), (k, i)


def test_the_point_at_any_arc_length_is_the_scalar_paths() -> None:
    # Asked without a hint (a fresh search), anywhere along, before and past the path.
    reference = WaypointPath(SLANTED, 1.0, 0.0, 0.0)
    batched = BatchWaypointPath(WaypointPath(SLANTED, 1.0, 0.0, 0.0), 1)
    s = arr([-1.0, 0.0, 0.7, 3.1622776601683795, 4.0, 7.5, reference.length_m, 20.0])
    x, y, th = batched.pose_at(s)
    for i, s_i in enumerate(s.tolist()):
        want = reference.pose_at(s_i)
        assert (x[i], y[i], th[i]) == pytest.approx((want.x_m, want.y_m, want.theta_rad), **EXACT), s_i


def test_a_reference_without_a_batch_form_is_refused_by_name() -> None:
    class Standing:
        kind = "standing"

        def sample(self, t_s: float, robot: Pose2D) -> None: ...

    with pytest.raises(TypeError, match=r"^no batch form of the reference Standing$"):
        batch_reference(Standing(), 1, 0.1, 10)  # type: ignore[arg-type]
    line = Trajectory(Line(0.0, 0.0, 0.0, 1.0), TimeWarp(0.0, 0.0, 2.0))
    assert isinstance(batch_reference(line, 2, 0.1, 20), BatchTrajectory)


# --- the distance to the path ---------------------------------------------------------------------------


@pytest.mark.usefixtures("each_distance_search")
def test_each_candidates_distance_to_the_path_is_the_scalar_trackers() -> None:
    # A path that comes back past its start: the window keeps each rover on its own part.
    path = Polyline([(0.0, 0.0), (6.0, 0.0), (6.0, 1.0), (0.0, 1.0), (0.0, 0.6), (3.0, 0.6)])
    walks = [[(0.2 * k, 0.1) for k in range(30)],
             [(5.5 + 0.05 * k, 0.3 + 0.03 * k) for k in range(30)],
             [(6.0 - 0.2 * k, 0.9) for k in range(30)],
             [(3.0, 0.5 - 0.01 * k) for k in range(30)]]
    distance = BatchPathDistance(path, len(walks), window_m=2.0)
    trackers = [PathTracker(path, window_m=2.0) for _ in walks]
    for k in range(30):
        got = distance.distance(arr([w[k][0] for w in walks]), arr([w[k][1] for w in walks]))
        for i, (tracker, walk) in enumerate(zip(trackers, walks, strict=True)):
            assert got[i] == pytest.approx(abs(tracker.project(*walk[k]).distance_m), **EXACT), (k, i)
    # By hand at the last step: 0.1 off the first leg; (6.95, 1.17) is nearest the corner (6, 1).
    assert got[0] == pytest.approx(0.1, **EXACT)
    assert got[1] == pytest.approx(math.hypot(0.95, 0.17), **EXACT)


@pytest.mark.usefixtures("each_distance_search")
def test_the_distance_of_the_candidates_kept_follows_their_own_closest_points() -> None:
    path = Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 1.0), (0.0, 1.0)])
    distance = BatchPathDistance(path, 3, window_m=1.0)
    trackers = [PathTracker(path, window_m=1.0) for _ in range(3)]
    starts = [(0.5, 0.2), (3.5, 0.8), (1.0, 0.6)]
    got = distance.distance(arr([p[0] for p in starts]), arr([p[1] for p in starts]))
    for i, p in enumerate(starts):
        assert got[i] == pytest.approx(abs(trackers[i].project(*p).distance_m), **EXACT)
    distance.take(np.array([2, 1]))
    for k in range(10):
        points = [(1.0 - 0.1 * k, 0.45), (3.5 - 0.1 * k, 0.6)]
        got = distance.distance(arr([p[0] for p in points]), arr([p[1] for p in points]))
        for i, (tracker, p) in enumerate(zip([trackers[2], trackers[1]], points, strict=True)):
            assert got[i] == pytest.approx(abs(tracker.project(*p).distance_m), **EXACT)


@pytest.mark.usefixtures("each_distance_search")
def test_rows_on_a_short_path_and_on_a_long_one_are_each_measured_as_their_tracker_does() -> None:
    # The rows of the short path (4 segments) have few segments in their windows; those of the
    # figure-eight (64) many: searched one segment at a time where it can be, the first run is
    # measured segment by segment, the second by the anchored search, in the same call.
    from service.tune import figure_eight_points

    short = Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 1.0), (0.0, 1.0), (0.0, 0.5)])
    eight = Polyline(figure_eight_points())
    which = np.array([0, 0, 1, 1, 1])
    distance = BatchPathDistance([short, eight], 5, which=which)
    trackers = [PathTracker([short, eight][w]) for w in which]
    for k in range(60):
        walks = [(0.1 * k, 0.2), (4.2 - 0.1 * k, 0.8 + 0.004 * k), eight.point_at(0.05 * k)[:2],
                 (eight.point_at(0.2 * k)[0] + 0.1, eight.point_at(0.2 * k)[1]), (0.01 * k, -0.02 * k)]
        got = distance.distance(arr([w[0] for w in walks]), arr([w[1] for w in walks]))
        for i, tracker in enumerate(trackers):
            projection = tracker.project(*walks[i])
            assert got[i] == pytest.approx(abs(projection.distance_m), **EXACT), (k, i)
            assert distance.s_m[i] == pytest.approx(projection.s_m, **EXACT), (k, i)


def test_the_chord_factor_is_the_scalar_arcs_sin_h_over_h_to_rounding_on_and_off_its_series() -> None:
    # sin(h) / h by its series up to |h| = 0.1, by the sine beyond: within a rounding of 1 of the
    # scalar's either way; 1 at 0 and below the scalar's own 1e-6 switch to 1 - h^2 / 6.
    h = np.concatenate([np.linspace(-0.1, 0.1, 2001), [0.0, 1e-7, -3e-7, 0.1000001, 0.25, -0.5, 1.0, 2.5, -3.0]])
    got = batch._sinc(h)
    want = [1.0 - x * x / 6.0 if abs(x) < 1e-6 else math.sin(x) / x for x in h.tolist()]
    np.testing.assert_allclose(got, want, rtol=2.3e-16, atol=0.0)
