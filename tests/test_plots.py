"""PNG plots of a run: the files exist, are real PNG images, and the path plot keeps the scale."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.image
import pytest

from service.recording.plots import path_figure, plot_run
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, WheelFeedback, WheelSpeeds

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def circle_run(n: int, *, neurons: bool = True) -> list[TrackerStep]:
    """A rover landing onto the unit circle (as in the paper's Fig. 4), 100 Hz."""
    steps = []
    for i in range(n):
        t = 0.01 * i
        decay = math.exp(-t)
        desired = Pose2D(math.cos(t), math.sin(t), t + math.pi / 2)
        pose = Pose2D(desired.x_m - decay, desired.y_m - 0.6 * decay, desired.theta_rad * (1 - decay))
        steps.append(TrackerStep(
            t_s=t, dt_s=0.01 if i else 0.0, pose=pose, pose_measured_monotonic_s=100.0 + t, desired=desired,
            v_d_mps=1.0, w_d_radps=1.0, e_D_m=decay, e_L_m=0.6 * decay, e_theta_rad=0.3 * decay,
            v_s_mps=0.5 * decay if neurons else None, beta_rad=0.2 * decay if neurons else None,
            v_c_raw_mps=1.0 + decay, w_c_raw_radps=1.0 + 2 * decay, v_c_mps=min(1.5, 1.0 + decay),
            w_c_radps=min(2.0, 1.0 + 2 * decay), limited_by=(), wheels=WheelSpeeds(11.0, 9.0),
            finished=False, controller="neurodynamic" if neurons else "backstepping"))
    return steps


def assert_png(path: Path) -> None:
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    image = matplotlib.image.imread(path)
    assert image.shape[0] > 100 and image.shape[1] > 100


def test_a_60_s_run_at_100_hz_plots_every_figure(tmp_path: Path) -> None:
    steps = circle_run(6000)
    feedback = [WheelFeedback(WheelSpeeds(10.9, 9.1), None, None, s.pose_measured_monotonic_s) for s in steps]
    written = plot_run(steps, tmp_path / "plots", title="circle", feedback=feedback)
    assert [p.name for p in written] == ["path.png", "velocities.png", "errors.png", "neurons.png", "wheels.png"]
    for path in written:
        assert_png(path)


def test_a_controller_without_neurons_gets_no_neuron_plot_and_the_prefix_is_used(tmp_path: Path) -> None:
    written = plot_run(circle_run(200, neurons=False), tmp_path, title="backstepping", prefix="bs-")
    assert [p.name for p in written] == ["bs-path.png", "bs-velocities.png", "bs-errors.png", "bs-wheels.png"]


def test_the_path_plot_has_equal_axis_scales() -> None:
    figure = path_figure(circle_run(700), "circle")
    [axes] = figure.axes
    assert axes.get_aspect() == pytest.approx(1.0)
    # a map: east to the right, north up
    assert "east" in axes.get_xlabel() and "north" in axes.get_ylabel()


def test_no_steps_no_plots(tmp_path: Path) -> None:
    assert plot_run([], tmp_path / "none", title="empty") == []
    assert not (tmp_path / "none").exists()
