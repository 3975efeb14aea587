"""The paper's claims on its own scenarios, and the shipped realistic ones."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from service.cli import main
from service.config import CONFIG_DIR, build_reference, find_scenario, load_scenario
from service.scenarios import build_scenario, shipped_scenario
from service.tracking.tracker import Tracker
from service.tracking.types import NonFiniteInputError, Pose2D
from sim.scenario import ScenarioResult, run_scenario

PAPER = ["paper-straight", "paper-circle", "paper-circle-backstepping", "paper-discrete",
         "paper-discrete-backstepping"]
NEURODYNAMIC_VS_BACKSTEPPING = [("paper-circle", "paper-circle-backstepping"),
                                ("paper-discrete", "paper-discrete-backstepping")]

_cache: dict[str, ScenarioResult] = {}


def run(name: str) -> ScenarioResult:
    if name not in _cache:
        _cache[name] = run_scenario(shipped_scenario(name))
    return _cache[name]


def test_every_shipped_scenario_loads() -> None:
    names = sorted(p.stem for p in (CONFIG_DIR / "scenarios").glob("*.yaml"))
    assert set(PAPER) <= set(names)
    for name in names:
        assert load_scenario(find_scenario(name)).name == name


@pytest.mark.parametrize("name", PAPER)
def test_paper_scenarios_converge(name: str) -> None:
    metrics = run(name).metrics
    assert metrics["settle_time_s"] is not None, metrics
    assert metrics["final_pos_error_m"] < 0.05


@pytest.mark.parametrize("name", ["paper-straight", "paper-circle", "paper-discrete"])
def test_neurodynamic_controllers_start_from_zero_forward_velocity(name: str) -> None:
    result = run(name)
    assert result.metrics["v0_mps"] == 0.0
    assert result.steps[0].v_s_mps == 0.0


@pytest.mark.parametrize(("neuro", "baseline"), NEURODYNAMIC_VS_BACKSTEPPING)
def test_neurodynamic_velocity_steps_are_ten_times_smaller_than_backstepping(neuro: str, baseline: str) -> None:
    smooth = run(neuro).metrics["max_dv_per_step_mps"]
    jumpy = run(baseline).metrics["max_dv_per_step_mps"]
    assert isinstance(smooth, float) and isinstance(jumpy, float)
    assert 0.0 < 10.0 * smooth <= jumpy  # (both 0 would pass the ratio alone)


def test_discrete_controller_smooths_the_turn_rate_at_corners_too() -> None:
    smooth = run("paper-discrete").metrics["max_dw_per_step_radps"]
    jumpy = run("paper-discrete-backstepping").metrics["max_dw_per_step_radps"]
    assert isinstance(smooth, float) and isinstance(jumpy, float)
    assert 0.0 < 10.0 * smooth <= jumpy  # (both 0 would pass the ratio alone)


def test_backstepping_starts_with_a_velocity_jump() -> None:
    # Fig. 5: c1 e_D at t = 0 with e_D = 1 m and c1 = 10.
    assert run("paper-circle-backstepping").metrics["v0_mps"] == pytest.approx(10.0, rel=0.01)


def test_neuron_stays_bounded_with_a_very_large_error() -> None:
    result, config = run("large-error"), load_scenario(find_scenario("large-error"))
    B = config.controller.B
    assert all(abs(step.v_s_mps or 0.0) <= B for step in result.steps)
    assert result.metrics["settle_time_s"] is not None
    assert result.metrics["peak_accel_mps2"] <= config.rover.limits.max_accel_mps2 + 1e-9


@pytest.mark.parametrize("name", ["realistic-discrete", "realistic-figure-eight"])
def test_realistic_scenarios_respect_the_limits_and_track(name: str) -> None:
    result, config = run(name), load_scenario(find_scenario(name))
    limits = config.rover.limits
    for step in result.steps[1:]:
        assert abs(step.v_c_mps) <= limits.max_speed_mps + 1e-9
        for wheel in (step.wheels.left_radps, step.wheels.right_radps):
            assert abs(wheel) * config.rover.wheel_radius_m <= limits.max_wheel_speed_mps + 1e-9
    assert result.metrics["peak_accel_mps2"] <= limits.max_accel_mps2 + 1e-9
    assert result.metrics["rms_cross_track_m"] < 0.2
    assert result.metrics["final_pos_error_m"] < 0.1


def test_runs_repeat_with_the_same_seed() -> None:
    config = load_scenario(find_scenario("realistic-discrete"))
    config = config.model_copy(update={"duration_s": 5.0})
    first, second = run_scenario(build_scenario(config)), run_scenario(build_scenario(config))
    assert first.true_poses == second.true_poses


def test_a_nan_pose_never_becomes_a_command() -> None:
    config = load_scenario(find_scenario("paper-straight"))
    tracker = Tracker(build_reference(config.reference, CONFIG_DIR), config.controller.build(),
                      config.rover.rover_limits())
    tracker.step(0.0, Pose2D(0.0, 3.2, 0.0), 0.0)
    before = tracker.last_command
    with pytest.raises(NonFiniteInputError):
        tracker.step(0.01, Pose2D(math.nan, 3.2, 0.0), 0.01)
    assert tracker.last_command == before


def test_scenario_cli_prints_the_metrics_as_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenario", "paper-straight", "--json", "--no-plots"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    for key in ("scenario", "controller", "v0_mps", "w0_radps", "max_dv_per_step_mps", "max_dw_per_step_radps",
                "peak_accel_mps2", "peak_ang_accel_radps2", "settle_time_s", "final_pos_error_m",
                "rms_cross_track_m"):
        assert key in metrics
    assert metrics["scenario"] == "paper-straight" and metrics["controller"] == "neurodynamic"


def test_scenario_cli_controller_override(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenario", "paper-circle", "--json", "--no-plots", "--controller", "backstepping"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["controller"] == "backstepping" and metrics["v0_mps"] > 1.0


def test_scenario_cli_names_a_bad_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nduration_s: -1\nreference: {kind: line, start: {}, v0_mps: 1}\n")
    assert main(["scenario", str(bad), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "duration_s" in err


def test_scenario_mcap_holds_the_channels_of_a_field_run(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    from service.recording.review import review

    assert main(["scenario", "realistic-discrete", "--json", "--no-plots", "--mcap", str(tmp_path)]) == 0
    [log] = sorted(tmp_path.glob("*.mcap"))
    result = review([log], write_plots=False)
    run_log = result.run
    for topic in ("/tracker/step", "/pose", "/desired_pose", "/tf", "/wheels/feedback", "/summary",
                  "/path/planned"):
        assert run_log.topic_counts[topic] > 0, topic
    assert run_log.topic_counts["/tracker/step"] == run_log.topic_counts["/wheels/feedback"]
    assert run_log.dropped_messages() == 0 and result.exit_code == 0
    # The planned path is the waypoints of config/paths/paper-discrete.yaml, in local_ned.
    assert run_log.planned_path == [(5.0, 5.0), (7.0, 5.0), (7.0, 8.0), (10.0, 15.0)]
    # Log times follow the simulated clock: the log plays back at its own pace.
    with log.open("rb") as stream:
        times = [m.log_time for _, _, m in make_reader(stream).iter_messages(topics=["/tracker/step"])]
    span_s = (times[-1] - times[0]) / 1e9
    assert span_s == pytest.approx(result.metrics["duration_s"], abs=1e-6)
