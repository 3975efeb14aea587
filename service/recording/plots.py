"""PNG plots of a run, like the paper's Figs. 3-5 and 7, that tell what happened.

(a) the path: planned (from ``/path/planned``), desired and actual; (b) the
forward and angular velocity commands, raw and limited, with the measured
velocities and the commands of the stopping phase; (c) the tracking errors,
e_D and e_L in metres and e_theta in radians on their own axes; and, beyond
the paper, the neuron states v_s and beta, and the wheel commands against the
measured wheel speeds.

Every time plot shares one axis: seconds since the run's first record (the
review prints its events on the same axis). State changes and failsafes are
marked with their cause, segment starts with a dotted line, and where a limit
acted on the command the plot is shaded.

A long run is decimated (:class:`Decimated`: every k-th sample, k doubling as
the run grows, so at most ``2 * max_points`` samples per series in memory),
so a 40-minute log plots as readably, and as fast, as a minute.

Matplotlib's object API with the Agg canvas: no pyplot, no display, no global
state, so it runs in a daemon, a test or a thread alike.

The path is drawn as a map: east to the right, north up (the project's frame
is local NED, x north, y east), with equal scales on both axes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from service.tracking.telemetry import TrackerStep

if TYPE_CHECKING:  # matplotlib loads only when a figure is drawn, not with review's types
    from matplotlib.figure import Figure
from service.tracking.types import WheelFeedback

FloatArray = npt.NDArray[np.float64]

_DPI = 100
_WIDE = (10.0, 5.5)
#: Samples each plotted series keeps at least (at most twice this).
MAX_POINTS = 6000

#: State changes labelled with their reason at most (a run with more gets lines without labels).
MAX_STATE_LABELS = 40
#: Shaded bands of limit activity at most (neighbours are joined beyond this).
MAX_LIMIT_BANDS = 400

STEP_COLUMNS = ("t", "x", "y", "x_d", "y_d", "v_c", "v_c_raw", "v_d", "w_c", "w_c_raw", "w_d", "e_D", "e_L",
                "e_theta", "v_s", "beta", "wheel_left", "wheel_right")


class Decimated:
    """A series of samples (tuples of ``columns``) kept in bounded memory: every ``stride``-th
    sample, the stride doubling whenever more than ``2 * max_points`` are held; the last sample
    offered is always kept (:meth:`arrays`)."""

    def __init__(self, columns: Sequence[str], max_points: int = MAX_POINTS) -> None:
        self.columns = tuple(columns)
        self.max_points = max_points
        self.stride = 1
        self.offered = 0
        self._rows: list[tuple[float, ...]] = []
        self._last: tuple[float, ...] | None = None

    def add(self, row: tuple[float, ...]) -> None:
        if self.offered % self.stride == 0:
            self._rows.append(row)
            if len(self._rows) > 2 * self.max_points:
                self._rows = self._rows[::2]
                self.stride *= 2
        self._last = row
        self.offered += 1

    def __len__(self) -> int:
        return len(self._rows)

    def arrays(self) -> dict[str, FloatArray]:
        rows = self._rows if self._last is None or (self._rows and self._rows[-1] is self._last) \
            else [*self._rows, self._last]
        table = np.array(rows, dtype=np.float64).reshape(len(rows), len(self.columns))
        return {name: table[:, i] for i, name in enumerate(self.columns)}


@dataclass(frozen=True, slots=True)
class Marker:
    """A state change, a failsafe or a segment start, at ``t_s`` on the shared axis."""

    t_s: float
    kind: str  # "state", "failsafe", "segment"
    label: str


@dataclass
class PlotData:
    """What the plots draw, on one time axis (``t`` in seconds since the run's first record)."""

    title: str
    steps: Decimated = field(default_factory=lambda: Decimated(STEP_COLUMNS))
    #: ``/wheels/command``: every command, the stopping phase included (v, w, wheel speeds).
    commands: Decimated = field(default_factory=lambda: Decimated(("t", "v", "w", "left", "right")))
    #: ``/wheels/feedback``: measured wheel speeds and the v, w they make (NaN without R and D_w).
    feedback: Decimated = field(default_factory=lambda: Decimated(("t", "left", "right", "v", "w")))
    markers: list[Marker] = field(default_factory=list)
    #: Where limits acted on the command: (t from, t to, names).
    limits: list[tuple[float, float, str]] = field(default_factory=list)
    planned_path: list[tuple[float, float]] = field(default_factory=list)
    #: R and D_w of (25)-(26), to turn measured wheel speeds into v and w.
    wheel_radius_m: float | None = None
    track_width_m: float | None = None

    def add_step(self, t_s: float, s: TrackerStep) -> None:
        self.steps.add((t_s, s.pose.x_m, s.pose.y_m, s.desired.x_m, s.desired.y_m, s.v_c_mps, s.v_c_raw_mps,
                        s.v_d_mps, s.w_c_radps, s.w_c_raw_radps, s.w_d_radps, s.e_D_m, s.e_L_m, s.e_theta_rad,
                        math.nan if s.v_s_mps is None else s.v_s_mps, math.nan if s.beta_rad is None else s.beta_rad,
                        s.wheels.left_radps, s.wheels.right_radps))
        self.note_limits(t_s, s.dt_s, s.limited_by)

    def add_feedback(self, t_s: float, feedback: WheelFeedback) -> None:
        left, right = feedback.speeds.left_radps, feedback.speeds.right_radps
        v = w = math.nan
        if self.wheel_radius_m is not None and self.track_width_m is not None:
            v = self.wheel_radius_m * (left + right) / 2.0
            w = self.wheel_radius_m * (right - left) / self.track_width_m
        self.feedback.add((t_s, left, right, v, w))

    def note_limits(self, t_s: float, dt_s: float, limited_by: Sequence[str]) -> None:
        """Extend or open a shaded interval; intervals closer than 0.1 % of the run are joined, so a
        limit that flickers all run long is one band, not thousands."""
        if not limited_by:
            return
        names = "|".join(limited_by)
        start = t_s - max(dt_s, 0.0)
        if self.limits:
            t0, t1, previous = self.limits[-1]
            join_s = max(2.0 * dt_s, 1e-3 * max(t_s - (self.limits[0][0]), 0.0))
            if start - t1 <= join_s:
                merged = previous if names in previous.split("|") else f"{previous}|{names}"
                self.limits[-1] = (t0, t_s, "|".join(sorted(set(merged.split("|")))))
                return
        self.limits.append((start, t_s, names))
        if len(self.limits) > MAX_LIMIT_BANDS:  # join neighbours pairwise: bounded, still where limits acted
            joined = [(a[0], b[1], "|".join(sorted(set(a[2].split("|")) | set(b[2].split("|")))))
                      for a, b in zip(self.limits[::2], self.limits[1::2], strict=False)]
            if len(self.limits) % 2:
                joined.append(self.limits[-1])
            self.limits = joined


def plot_data_from_steps(steps: Sequence[TrackerStep], title: str, feedback: Sequence[WheelFeedback] = (),
                         planned_path: Sequence[tuple[float, float]] = (), wheel_radius_m: float | None = None,
                         track_width_m: float | None = None) -> PlotData:
    """Plot data of a run held in memory (a lock-step scenario): the axis is the steps' ``t_s``;
    feedback is placed on it by the first step's ``pose_measured_monotonic_s - t_s``."""
    data = PlotData(title, planned_path=list(planned_path), wheel_radius_m=wheel_radius_m,
                    track_width_m=track_width_m)
    for step in steps:
        data.add_step(step.t_s, step)
    offset_s = steps[0].pose_measured_monotonic_s - steps[0].t_s if steps else 0.0
    for fb in feedback:
        data.add_feedback(fb.measured_monotonic_s - offset_s, fb)
    return data


def _new_figure(size: tuple[float, float]) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=size, dpi=_DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


#: Marker labels are cut to this many characters (the review prints the whole cause).
_LABEL_CHARS = 60
_MARKER_STYLE = {"state": ("tab:green", "--"), "failsafe": ("tab:red", "-"), "segment": ("tab:gray", ":")}


def _decorate(axes_list: Sequence[object], data: PlotData, *, label_markers: bool = True) -> None:
    """Shade where limits acted; mark state changes, failsafes and segments (labelled on the top axes;
    beyond :data:`MAX_STATE_LABELS` state changes, only failsafes are labelled)."""
    states = sum(1 for m in data.markers if m.kind == "state")
    for n, axes in enumerate(axes_list):
        for t0, t1, _names in data.limits:
            axes.axvspan(t0, t1, color="tab:orange", alpha=0.12, linewidth=0)  # type: ignore[attr-defined]
        for marker in data.markers:
            color, style = _MARKER_STYLE.get(marker.kind, ("black", "--"))
            axes.axvline(marker.t_s, color=color, linestyle=style, linewidth=1.0)  # type: ignore[attr-defined]
            labelled = marker.kind == "failsafe" or (marker.kind == "state" and states <= MAX_STATE_LABELS)
            if n == 0 and label_markers and labelled:
                label = marker.label if len(marker.label) <= _LABEL_CHARS else marker.label[:_LABEL_CHARS - 1] + "…"
                text = axes.annotate(label, (marker.t_s, 0.98), xycoords=("data", "axes fraction"),  # type: ignore[attr-defined]
                                     rotation=90, va="top", ha="right", fontsize=6, color=color,
                                     annotation_clip=False)
                text.set_in_layout(False)  # a long cause must not squeeze the plot
    if data.limits and axes_list:
        names = sorted({name for _, _, joined in data.limits for name in joined.split("|")})
        axes_list[0].plot([], [], color="tab:orange", alpha=0.3, linewidth=8,  # type: ignore[attr-defined]
                          label=f"limit acted ({', '.join(names)})")


def path_figure(data: PlotData | Sequence[TrackerStep], title: str | None = None) -> Figure:
    """(a): the planned path (grey), the desired path (solid) and the rover's (dash-dot), failsafes
    marked where the rover was; equal axis scales."""
    if not isinstance(data, PlotData):
        data = plot_data_from_steps(data, title or "")
    s = data.steps.arrays()
    figure = _new_figure((7.0, 7.0))
    axes = figure.add_subplot()
    if data.planned_path:
        planned = np.array(data.planned_path, dtype=np.float64)
        axes.plot(planned[:, 1], planned[:, 0], "-", color="tab:gray", linewidth=3, alpha=0.5, label="planned")
        axes.plot(planned[:, 1], planned[:, 0], ".", color="tab:gray", markersize=4)
    axes.plot(s["y_d"], s["x_d"], "-", color="tab:blue", label="desired")
    axes.plot(s["y"], s["x"], "-.", color="tab:red", label="rover")
    axes.plot(s["y"][:1], s["x"][:1], "o", color="tab:red", label="rover start")
    axes.plot(s["y_d"][:1], s["x_d"][:1], "s", color="tab:blue", label="desired start")
    axes.plot(s["y"][-1:], s["x"][-1:], "x", color="black", label="end of tracking")
    for marker in data.markers:
        if marker.kind == "failsafe" and len(s["t"]):
            i = min(int(np.searchsorted(s["t"], marker.t_s)), len(s["t"]) - 1)
            axes.plot(s["y"][i], s["x"][i], "*", color="tab:red", markersize=14)
            label = f"failsafe: {marker.label}"
            label = label if len(label) <= _LABEL_CHARS else label[:_LABEL_CHARS - 1] + "…"
            axes.annotate(label, (s["y"][i], s["x"][i]), fontsize=7, color="tab:red").set_in_layout(False)
    axes.set_aspect("equal", adjustable="datalim")
    axes.set_xlabel("y, east [m]")
    axes.set_ylabel("x, north [m]")
    axes.grid(True, alpha=0.3)
    axes.legend(loc="best", fontsize=8)
    axes.set_title(f"{data.title}: path (local NED)")
    return figure


def velocity_figure(data: PlotData, title: str | None = None) -> Figure:
    """(b): v_c and w_c after (solid) and before (dashed) the limits, v_d and w_d, the measured v and w,
    and every command sent (the stopping phase after tracking included)."""
    s, c, f = data.steps.arrays(), data.commands.arrays(), data.feedback.arrays()
    figure = _new_figure(_WIDE)
    top, bottom = figure.subplots(2, 1, sharex=True)
    top.plot(s["t"], s["v_c_raw"], "--", color="tab:gray", label="v_c raw")
    top.plot(s["t"], s["v_d"], ":", color="black", label="v_d")
    bottom.plot(s["t"], s["w_c_raw"], "--", color="tab:gray", label="w_c raw")
    bottom.plot(s["t"], s["w_d"], ":", color="black", label="w_d")
    if len(c["t"]):
        top.plot(c["t"], c["v"], "-", color="tab:blue", label="v command sent (stopping included)")
        bottom.plot(c["t"], c["w"], "-", color="tab:orange", label="w command sent (stopping included)")
    else:
        top.plot(s["t"], s["v_c"], "-", color="tab:blue", label="v_c limited")
        bottom.plot(s["t"], s["w_c"], "-", color="tab:orange", label="w_c limited")
    if len(f["t"]) and not np.all(np.isnan(f["v"])):
        top.plot(f["t"], f["v"], "-", color="tab:green", linewidth=0.8, alpha=0.8, label="v measured")
        bottom.plot(f["t"], f["w"], "-", color="tab:green", linewidth=0.8, alpha=0.8, label="w measured")
    top.set_ylabel("v [m/s]")
    bottom.set_ylabel("w [rad/s]")
    bottom.set_xlabel("t since the run's first record [s]")
    _decorate([top, bottom], data)
    for axes in (top, bottom):
        axes.grid(True, alpha=0.3)
        axes.legend(loc="best", fontsize=7)
    top.set_title(f"{data.title}: velocity commands and measured velocities")
    return figure


def error_figure(data: PlotData, title: str | None = None) -> Figure:
    """(c): the local errors of (3): e_D and e_L in metres, e_theta in radians below."""
    s = data.steps.arrays()
    figure = _new_figure(_WIDE)
    top, bottom = figure.subplots(2, 1, sharex=True)
    top.plot(s["t"], s["e_D"], "-", label="e_D")
    top.plot(s["t"], s["e_L"], "--", label="e_L")
    bottom.plot(s["t"], s["e_theta"], "-", color="tab:purple", label="e_θ")
    for axes in (top, bottom):
        axes.axhline(0.0, color="black", linewidth=0.5)
        axes.grid(True, alpha=0.3)
    _decorate([top, bottom], data)
    top.legend(loc="best", fontsize=7)
    bottom.legend(loc="best", fontsize=7)
    top.set_ylabel("position error [m]")
    bottom.set_ylabel("heading error e_θ [rad]")
    bottom.set_xlabel("t since the run's first record [s]")
    top.set_title(f"{data.title}: tracking errors")
    return figure


def neuron_figure(data: PlotData, title: str | None = None) -> Figure | None:
    """The shunting neurons' states v_s (16)/(29) and beta (30); None when the controller has none."""
    s = data.steps.arrays()
    v_s, beta = s["v_s"], s["beta"]
    if np.all(np.isnan(v_s)) and np.all(np.isnan(beta)):
        return None
    figure = _new_figure(_WIDE)
    axes = figure.add_subplot()
    if not np.all(np.isnan(v_s)):
        axes.plot(s["t"], v_s, "-", label="v_s [m/s]")
    if not np.all(np.isnan(beta)):
        axes.plot(s["t"], beta, "--", label="β [rad]")
    _decorate([axes], data)
    axes.set_xlabel("t since the run's first record [s]")
    axes.set_ylabel("neuron state [m/s, rad]")
    axes.grid(True, alpha=0.3)
    axes.legend(loc="best", fontsize=7)
    axes.set_title(f"{data.title}: neuron states")
    return figure


def wheel_figure(data: PlotData, title: str | None = None) -> Figure:
    """Wheel speed commands (25)-(26), the stopping phase included, against the measured wheel speeds."""
    s, c, f = data.steps.arrays(), data.commands.arrays(), data.feedback.arrays()
    figure = _new_figure(_WIDE)
    left, right = figure.subplots(2, 1, sharex=True)
    source = c if len(c["t"]) else {"t": s["t"], "left": s["wheel_left"], "right": s["wheel_right"]}
    left.plot(source["t"], source["left"], "-", label="left command")
    right.plot(source["t"], source["right"], "-", label="right command")
    if len(f["t"]):
        left.plot(f["t"], f["left"], "--", label="left measured")
        right.plot(f["t"], f["right"], "--", label="right measured")
    left.set_ylabel("ω_L [rad/s]")
    right.set_ylabel("ω_R [rad/s]")
    right.set_xlabel("t since the run's first record [s]")
    _decorate([left, right], data)
    for axes in (left, right):
        axes.grid(True, alpha=0.3)
        axes.legend(loc="best", fontsize=7)
    left.set_title(f"{data.title}: wheel speeds")
    return figure


def write_plots(data: PlotData, out_dir: Path, prefix: str = "") -> list[Path]:
    """Write ``{prefix}path.png``, ``velocities.png``, ``errors.png``, ``neurons.png`` (when the
    controller has neurons) and ``wheels.png`` into ``out_dir``; return the files written.
    No steps, no plots (an empty list)."""
    if not len(data.steps):
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    makers: list[tuple[str, Callable[[PlotData], Figure | None]]] = [
        ("path", path_figure), ("velocities", velocity_figure), ("errors", error_figure),
        ("neurons", neuron_figure), ("wheels", wheel_figure),
    ]
    written: list[Path] = []
    for name, make in makers:  # one figure alive at a time
        figure = make(data)
        if figure is None:
            continue
        path = out_dir / f"{prefix}{name}.png"
        figure.savefig(path, dpi=_DPI)
        figure.clear()
        written.append(path)
    return written


def plot_run(steps: Sequence[TrackerStep], out_dir: Path, *, title: str,
             feedback: Sequence[WheelFeedback] = (), prefix: str = "",
             planned_path: Sequence[tuple[float, float]] = (), wheel_radius_m: float | None = None,
             track_width_m: float | None = None) -> list[Path]:
    """The plots of a run held in memory (see :func:`write_plots`)."""
    if not steps:
        return []
    return write_plots(plot_data_from_steps(steps, title, feedback, planned_path, wheel_radius_m, track_width_m),
                       out_dir, prefix)
