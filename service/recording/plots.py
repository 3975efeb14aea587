"""PNG plots of a run, like the paper's Figs. 3-5 and 7.

(a) the path, actual against desired; (b) the forward and angular velocity
commands, raw and limited; (c) the tracking errors e_D, e_L, e_theta; and,
beyond the paper, the neuron states v_s and beta, and the wheel commands
against the measured wheel speeds.

Matplotlib's object API with the Agg canvas: no pyplot, no display, no global
state, so it runs in a daemon, a test or a thread alike.

The path is drawn as a map: east to the right, north up (the project's frame
is local NED, x north, y east), with equal scales on both axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from service.tracking.telemetry import TrackerStep
from service.tracking.types import WheelFeedback

FloatArray = npt.NDArray[np.float64]

_DPI = 100
_WIDE = (9.0, 5.0)


def _column(steps: Sequence[TrackerStep], name: str) -> FloatArray:
    return np.fromiter((getattr(step, name) for step in steps), dtype=np.float64, count=len(steps))


def _optional_column(steps: Sequence[TrackerStep], name: str) -> FloatArray:
    values = (getattr(step, name) for step in steps)
    return np.fromiter((math.nan if v is None else v for v in values), dtype=np.float64, count=len(steps))


def _new_figure(size: tuple[float, float]) -> Figure:
    figure = Figure(figsize=size, dpi=_DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def path_figure(steps: Sequence[TrackerStep], title: str) -> Figure:
    """(a): the desired path (solid) and the rover's path (dash-dot), equal axis scales."""
    figure = _new_figure((7.0, 7.0))
    axes = figure.add_subplot()
    north = np.fromiter((s.pose.x_m for s in steps), dtype=np.float64, count=len(steps))
    east = np.fromiter((s.pose.y_m for s in steps), dtype=np.float64, count=len(steps))
    north_d = np.fromiter((s.desired.x_m for s in steps), dtype=np.float64, count=len(steps))
    east_d = np.fromiter((s.desired.y_m for s in steps), dtype=np.float64, count=len(steps))
    axes.plot(east_d, north_d, "-", color="tab:blue", label="desired")
    axes.plot(east, north, "-.", color="tab:red", label="rover")
    axes.plot(east[:1], north[:1], "o", color="tab:red", label="rover start")
    axes.plot(east_d[:1], north_d[:1], "s", color="tab:blue", label="desired start")
    axes.plot(east[-1:], north[-1:], "x", color="black", label="end")
    axes.set_aspect("equal", adjustable="datalim")
    axes.set_xlabel("y, east [m]")
    axes.set_ylabel("x, north [m]")
    axes.grid(True, alpha=0.3)
    axes.legend(loc="best")
    axes.set_title(f"{title}: path")
    return figure


def velocity_figure(steps: Sequence[TrackerStep], title: str) -> Figure:
    """(b): v_c and w_c after (solid) and before (dashed, drawn on top) the limits, with v_d and w_d."""
    t = _column(steps, "t_s")
    figure = _new_figure(_WIDE)
    top, bottom = figure.subplots(2, 1, sharex=True)
    top.plot(t, _column(steps, "v_c_mps"), "-", color="tab:blue", label="v_c limited")
    top.plot(t, _column(steps, "v_c_raw_mps"), "--", color="tab:gray", label="v_c raw")
    top.plot(t, _column(steps, "v_d_mps"), ":", color="black", label="v_d")
    top.set_ylabel("v [m/s]")
    bottom.plot(t, _column(steps, "w_c_radps"), "-", color="tab:orange", label="w_c limited")
    bottom.plot(t, _column(steps, "w_c_raw_radps"), "--", color="tab:gray", label="w_c raw")
    bottom.plot(t, _column(steps, "w_d_radps"), ":", color="black", label="w_d")
    bottom.set_ylabel("w [rad/s]")
    bottom.set_xlabel("t [s]")
    for axes in (top, bottom):
        axes.grid(True, alpha=0.3)
        axes.legend(loc="best")
    top.set_title(f"{title}: velocity commands")
    return figure


def error_figure(steps: Sequence[TrackerStep], title: str) -> Figure:
    """(c): the local errors e_D, e_L (m) and e_theta (rad) of (3)."""
    t = _column(steps, "t_s")
    figure = _new_figure(_WIDE)
    axes = figure.add_subplot()
    axes.plot(t, _column(steps, "e_D_m"), "-", label="e_D [m]")
    axes.plot(t, _column(steps, "e_L_m"), "--", label="e_L [m]")
    axes.plot(t, _column(steps, "e_theta_rad"), "-.", label="e_θ [rad]")
    axes.axhline(0.0, color="black", linewidth=0.5)
    axes.set_xlabel("t [s]")
    axes.set_ylabel("error")
    axes.grid(True, alpha=0.3)
    axes.legend(loc="best")
    axes.set_title(f"{title}: tracking errors")
    return figure


def neuron_figure(steps: Sequence[TrackerStep], title: str) -> Figure | None:
    """The shunting neurons' states v_s (16)/(29) and beta (30); None when the controller has none."""
    v_s = _optional_column(steps, "v_s_mps")
    beta = _optional_column(steps, "beta_rad")
    if np.all(np.isnan(v_s)) and np.all(np.isnan(beta)):
        return None
    t = _column(steps, "t_s")
    figure = _new_figure(_WIDE)
    axes = figure.add_subplot()
    if not np.all(np.isnan(v_s)):
        axes.plot(t, v_s, "-", label="v_s [m/s]")
    if not np.all(np.isnan(beta)):
        axes.plot(t, beta, "--", label="β [rad]")
    axes.set_xlabel("t [s]")
    axes.set_ylabel("neuron state")
    axes.grid(True, alpha=0.3)
    axes.legend(loc="best")
    axes.set_title(f"{title}: neuron states")
    return figure


def wheel_figure(steps: Sequence[TrackerStep], feedback: Sequence[WheelFeedback], title: str) -> Figure:
    """Wheel speed commands (25)-(26) against the measured wheel speeds.

    Feedback carries monotonic time and steps carry time since tracking began;
    the feedback is placed on the steps' axis by the first step's
    ``pose_measured_monotonic_s - t_s``.
    """
    t = _column(steps, "t_s")
    offset_s = steps[0].pose_measured_monotonic_s - steps[0].t_s if steps else 0.0
    figure = _new_figure(_WIDE)
    left, right = figure.subplots(2, 1, sharex=True)
    left.plot(t, np.fromiter((s.wheels.left_radps for s in steps), dtype=np.float64, count=len(steps)),
              "-", label="left command")
    right.plot(t, np.fromiter((s.wheels.right_radps for s in steps), dtype=np.float64, count=len(steps)),
               "-", label="right command")
    if feedback:
        t_fb = np.fromiter((f.measured_monotonic_s - offset_s for f in feedback), dtype=np.float64,
                           count=len(feedback))
        left.plot(t_fb, np.fromiter((f.speeds.left_radps for f in feedback), dtype=np.float64,
                                    count=len(feedback)), "--", label="left measured")
        right.plot(t_fb, np.fromiter((f.speeds.right_radps for f in feedback), dtype=np.float64,
                                     count=len(feedback)), "--", label="right measured")
    left.set_ylabel("ω_L [rad/s]")
    right.set_ylabel("ω_R [rad/s]")
    right.set_xlabel("t [s]")
    for axes in (left, right):
        axes.grid(True, alpha=0.3)
        axes.legend(loc="best")
    left.set_title(f"{title}: wheel speeds")
    return figure


def plot_run(steps: Sequence[TrackerStep], out_dir: Path, *, title: str,
             feedback: Sequence[WheelFeedback] = (), prefix: str = "") -> list[Path]:
    """Write ``{prefix}path.png``, ``velocities.png``, ``errors.png``, ``neurons.png`` (when the
    controller has neurons) and ``wheels.png`` into ``out_dir``; return the files written.
    No steps, no plots (an empty list)."""
    if not steps:
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    figures: list[tuple[str, Figure | None]] = [
        ("path", path_figure(steps, title)),
        ("velocities", velocity_figure(steps, title)),
        ("errors", error_figure(steps, title)),
        ("neurons", neuron_figure(steps, title)),
        ("wheels", wheel_figure(steps, feedback, title)),
    ]
    written: list[Path] = []
    for name, figure in figures:
        if figure is None:
            continue
        path = out_dir / f"{prefix}{name}.png"
        figure.savefig(path, dpi=_DPI)
        written.append(path)
    return written
