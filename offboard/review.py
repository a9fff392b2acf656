"""Review of a flight log: the contract's metrics recomputed from the logged states, and the figures of a
flight (like the paper's Fig. 7), one log at a time or several overlaid (sweeps of excitation, V_bar).

The metrics come from the state channels alone (/state, /desired, /estimates, /tension, /link), never from
the stored metrics or the metadata, through the same :func:`offboard.log.samples_from_columns` and
:func:`offboard.metrics.compute_metrics` the flight used: they equal the flight's to the last bit (the log's
JSON floats round-trip exactly), and they are the same on a copy of the log without its metadata.

Figures (PNG, in ``plots_dir``):

- ``path_3d.png``: the load's and the vehicle's paths in 3-D against the desired path (Fig. 7a, 7b), with
  the cable drawn at a few instants.
- ``error.png``: the load's position error ||p - p_*|| over time, log scale; with the mission known, also the
  distance ||z - z_{*+}|| of the state to the equilibrium (7a) (Fig. 7c).
- ``inputs.png``: the force u of (82), per ENU axis, against the equilibrium input u_{*+} of (7b) (Fig. 7d, 7e;
  u_{*+} needs the mission's masses and winds: without them, u alone and a note).
- ``tension.png``: the cable tension, the plant's and the controller's prediction, with slack intervals shaded.
- ``estimates.png``: d_T, D_T, d_tau, D_tau per axis against the true d and D of (11) (Fig. 7f, 7g).
- ``summary.png``: the 3-D path, the error, the inputs, the tension and the estimates on one page.
- :func:`review_overlay` writes ``overlay_error.png`` and ``overlay_estimates.png`` (Fig. 7i, 7j).
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from offboard.log.reader import FlightData, load
from offboard.log.schema import samples_from_columns
from offboard.metrics import RMS_WINDOW_S, compute_metrics, rms_window_text

if TYPE_CHECKING:
    from contextlib import AbstractContextManager

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.typing import RcKeyType
    from mpl_toolkits.mplot3d import Axes3D

Array = NDArray[np.float64]
AXES = ("x (East)", "y (North)", "z (Up)")
AXIS_COLORS = ("tab:blue", "tab:orange", "tab:green")
EQ_INPUT = "u*₊ of (7b)"  # every text of the figures is plain Unicode, none mathtext (see _plain_log_ticks)
TITLE_Y = 1.0  # a 2-D panel's title where matplotlib would place it (nothing sits above these axes), given, so that
#               each draw does not measure the axes to place it; the 3-D panel keeps the automatic placement
STYLE: dict[RcKeyType, Any] = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 8.5,
                               "axes.grid": True, "grid.alpha": 0.3, "figure.dpi": 110, "savefig.dpi": 130}


def _figure(**kwargs: Any) -> Figure:
    """A figure for a file, without pyplot (no GUI backend, no figure manager; savefig draws it with Agg),
    imported on first use: the metrics need no plotting library, and its import is a third of a second."""
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def preload_plotting() -> threading.Thread:
    """Start importing what the figures draw with (about a third of a second of CPU) on a worker thread, and
    return it: `fly --sitl` starts it before the bridge, so that the import runs while this process waits for
    the bridge to bind, and the summary figure after the flight does not wait for it. The event loop's thread
    keeps reading the link meanwhile (an import on it would hold up the flight's start, which follows the
    bridge's ready line at once); an import the main thread needs meanwhile waits on Python's import lock."""
    thread = threading.Thread(target=_import_plotting, name="preload-plotting", daemon=True)
    thread.start()
    return thread


def _import_plotting() -> None:
    import matplotlib.backends.backend_agg  # noqa: F401  # savefig's canvas
    import matplotlib.figure  # noqa: F401
    import mpl_toolkits.mplot3d  # noqa: F401  # the "3d" projection


def _style() -> AbstractContextManager[None]:
    """The review figures' rcParams (:data:`STYLE`), as a context."""
    import matplotlib

    return matplotlib.rc_context(STYLE)


_SUPERSCRIPTS = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def power_text(x: float) -> str:
    """A log axis' tick value in plain text: "10⁻²", "2×10⁻³", "1", "10"."""
    exponent = math.floor(math.log10(x) + 1e-9)
    coeff = round(x / 10.0**exponent)
    if exponent in (0, 1):
        return f"{coeff * 10**exponent:g}"
    power = "10" + str(exponent).translate(_SUPERSCRIPTS)
    return power if coeff == 1 else f"{coeff}×{power}"


def _plain_log_ticks(ax: Axes) -> None:
    """Label a log y axis with :func:`power_text` (major and, over less than a decade, minor ticks, as matplotlib
    picks them): its own labels are mathtext, whose parser's first use costs a third of a second."""
    from matplotlib.ticker import LogFormatter

    class Plain(LogFormatter):
        def _num_to_string(self, x: float, vmin: float, vmax: float) -> str:
            return power_text(x)

    ax.yaxis.set_major_formatter(Plain())
    ax.yaxis.set_minor_formatter(Plain())


def metrics_of(data: FlightData) -> dict[str, Any]:
    """The contract's metrics from the logged states (wall_s: the wall clock stamped on the last record).
    A flight's failsafe is the first one its records carry, else the first "failsafe: REASON" event: a
    failsafe that stops the law (stale telemetry, the autopilot leaving OFFBOARD) comes with no new record."""
    if data.decimated:
        raise ValueError(f"{data.path}: a decimated load (for figures) has not the flight's metrics")
    metrics = compute_metrics(samples_from_columns(data.columns), wall_s=data.columns.wall_s[-1])
    if "failsafe" in metrics and metrics["failsafe"] is None:
        metrics["failsafe"] = data.failsafe
    return metrics


# --------------------------------------------------------------------------------------------- equilibrium

class _LoggedJet:
    """The desired trajectory as the log recorded it: answers jet() at the logged times only."""

    period_s = None

    def __init__(self, t: Array, jet: Array) -> None:
        self._t, self._jet = t, jet

    def jet(self, t: Any, order: int = 5) -> Array:
        index = np.searchsorted(self._t, np.asarray(t, dtype=float))
        return np.moveaxis(self._jet[index, : order + 1, :], 0, -2)


def equilibrium_of(data: FlightData) -> tuple[Array, Array] | str:
    """(z_{*+}, u_{*+}) of (7) at the logged times, for the mission's plant and (mean) winds; or why not."""
    if data.mission is None:
        return "no mission metadata in the log"
    try:
        from offboard.control import flatness
        from offboard.kernel import mission as mission_mod
        from offboard.kernel import trajectory
        from offboard.kernel.model import Params
    except ImportError as exc:  # flatness is the lead's module; review still works without it
        return f"offboard.flatness unavailable ({exc})"
    try:
        cfg = mission_mod.from_table(data.mission, str(data.path))
    except ValueError as exc:
        return f"mission metadata not valid: {exc}"
    params = Params(cfg.vehicle.mass_kg, cfg.load.mass_kg, cfg.load.cable_length_m)
    traj = _LoggedJet(data.t, data.jet) if data.jet.shape[1] >= 5 else trajectory.from_mission(cfg.trajectory)
    z_star, u_star = flatness.equilibrium(traj, params, cfg.wind.load_force_n, cfg.wind.vehicle_force_n, data.t)
    return np.asarray(z_star), np.asarray(u_star)


# --------------------------------------------------------------------------------------------- figures

def _draw_path(ax: Axes3D, data: FlightData) -> None:
    p, P, p_star = data.z[:, 0:3], data.z[:, 3:6], data.jet[:, 0, :]
    ax.plot(*p_star.T, color="tab:green", lw=2.0, alpha=0.8, label="desired p*")
    ax.plot(*p.T, color="tab:orange", lw=1.1, label="load p")
    ax.plot(*P.T, color="tab:blue", lw=1.1, label="vehicle P")
    for k in np.linspace(0, len(data.t) - 1, 9).astype(int):
        ax.plot(*np.stack([p[k], P[k]]).T, color="0.35", lw=0.8)
    ax.scatter(*p[0], color="tab:orange", marker="o", s=25)
    ax.scatter(*P[0], color="tab:blue", marker="o", s=25, label="start")
    points = np.concatenate([p, P, p_star])
    points = points[np.all(np.isfinite(points), axis=1)]
    if points.size:
        ax.set_box_aspect(np.maximum(np.ptp(points, axis=0), 0.1 * np.ptp(points, axis=0).max() + 1e-9))
    ax.set_xlabel("x East (m)")
    ax.set_ylabel("y North (m)")
    ax.set_zlabel("z Up (m)")
    ax.legend(loc="upper left")
    ax.set_title("Paths (grey: the cable)")


def flight_range(error: Array) -> tuple[float, float] | None:
    """The span of an error curve that a log axis shows: from its smallest value once it has first reached a
    tenth of its peak, to the peak. A flight that starts on its trajectory starts at an error of ~0 (1e-16 at
    t = 0), which would otherwise stretch the axis over ten decades below the flight; None: nothing positive."""
    positive = np.where(np.isfinite(error) & (error > 0), error, np.nan)
    if not np.any(np.isfinite(positive)):
        return None
    peak = float(np.nanmax(positive))
    start = int(np.argmax(positive >= 0.1 * peak))
    return float(np.nanmin(positive[start:])), peak


def _clip_log_axis(ax: Axes, spans: Sequence[tuple[float, float] | None]) -> None:
    """A log axis over the union of the curves' flight ranges, with a margin of a factor 2 each way."""
    known = [span for span in spans if span is not None]
    if known:
        ax.set_ylim(min(lo for lo, _ in known) / 2.0, max(hi for _, hi in known) * 2.0)


def _draw_error(ax: Axes, data: FlightData, eq: tuple[Array, Array] | str, metrics: dict[str, Any]) -> None:
    """||p - p_*|| (and ||z - z_{*+}||) on a log axis clipped to the flight's range, with the RMS of the
    metrics drawn over its window and labelled with what it averaged."""
    error = np.linalg.norm(data.z[:, 0:3] - data.jet[:, 0, :], axis=1)
    curves = [error]
    ax.semilogy(data.t, np.maximum(error, 1e-12), color="tab:orange", label="load ‖p − p*‖ (m)")
    if not isinstance(eq, str):
        curves.append(np.linalg.norm(data.z - eq[0], axis=1))
        ax.semilogy(data.t, np.maximum(curves[-1], 1e-12), color="tab:purple", lw=1.0,
                    label="state ‖z − z*₊‖ (SI)")
    duration, rms = metrics.get("duration_s"), metrics.get("rms_error_last_m")
    if duration is not None and rms is not None and np.isfinite(rms) and rms > 0:
        ax.hlines(rms, max(0.0, duration - RMS_WINDOW_S), duration, color="k", lw=1.4, ls=":",
                  label=f"RMS, {rms_window_text(duration)}: {rms:.3g} m")
    _clip_log_axis(ax, [flight_range(curve) for curve in curves])
    _plain_log_ticks(ax)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("error")
    ax.legend(loc="upper right")
    ax.set_title("Tracking error", y=TITLE_Y)


def _draw_inputs(axes: Sequence[Axes], data: FlightData, eq: tuple[Array, Array] | str) -> None:
    """u against u_{*+}: all three axes on one plot (one Axes given), or one axis per plot (three given)."""
    for i in range(3):
        ax = axes[i % len(axes)]
        ax.plot(data.t, data.u[:, i], color=AXIS_COLORS[i], lw=1.1, label=f"u {AXES[i]}")
        if not isinstance(eq, str):
            ax.plot(data.t, eq[1][:, i], color=AXIS_COLORS[i], lw=1.0, ls="--", alpha=0.9,
                    label=None if len(axes) == 1 else EQ_INPUT)
    for ax in axes:
        ax.set_ylabel("force (N)")
        if len(axes) == 1 and not isinstance(eq, str):
            ax.plot([], [], color="0.3", ls="--", label=EQ_INPUT)
        ax.legend(ncol=2, loc="upper right")
    if isinstance(eq, str):
        axes[-1].text(0.99, 0.02, f"{EQ_INPUT} not drawn: {eq}", transform=axes[-1].transAxes, ha="right",
                      va="bottom", fontsize=8, color="0.4")
    axes[-1].set_xlabel("time t (s)")
    axes[0].set_title("Force input (82) against the equilibrium input", y=TITLE_Y)


def _shade_slack(ax: Axes, data: FlightData) -> None:
    slack = data.slack | (np.isfinite(data.tension_true) & (data.tension_true <= 0))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], slack.astype(int), [0]])))
    for start, stop in zip(edges[::2], edges[1::2]):
        ax.axvspan(data.t[start], data.t[min(stop, len(data.t) - 1)], color="tab:red", alpha=0.2, lw=0)


def _draw_tension(ax: Axes, data: FlightData) -> None:
    if np.any(np.isfinite(data.tension_true)):
        ax.plot(data.t, data.tension_true, color="k", lw=1.1, label="true (plant)")
    if np.any(np.isfinite(data.tension_predicted)):
        ax.plot(data.t, data.tension_predicted, color="tab:cyan", lw=1.0, ls="--", label="predicted (5)")
    _shade_slack(ax, data)
    ax.axhline(0.0, color="tab:red", lw=0.8)
    ax.fill_between([], [], color="tab:red", alpha=0.2, label="slack")
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("tension T (N)")
    ax.legend(loc="upper right")
    ax.set_title("Cable tension", y=TITLE_Y)


def _draw_estimate(ax: Axes, data: FlightData, index: int, name: str, truth: Array, truth_name: str) -> None:
    for i in range(3):
        ax.plot(data.t, data.xi[:, 3 * index + i], color=AXIS_COLORS[i], lw=1.1, label=AXES[i][0])
        if np.any(np.isfinite(truth[:, i])):
            ax.plot(data.t, truth[:, i], color=AXIS_COLORS[i], lw=1.0, ls="--")
    if np.any(np.isfinite(truth)):
        ax.plot([], [], color="0.3", ls="--", label=f"true {truth_name}")
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("m/s²")
    ax.legend(ncol=2, loc="upper right")
    ax.set_title(f"estimate {name}", y=TITLE_Y)


ESTIMATES = ((0, "d̂_T", "d"), (1, "D̂_T", "D"), (2, "d̂_τ", "d"), (3, "D̂_τ", "D"))


def _draw_estimates(axes: Sequence[Axes], data: FlightData) -> None:
    for ax, (index, name, truth_name) in zip(axes, ESTIMATES):
        _draw_estimate(ax, data, index, name, data.d_true if truth_name == "d" else data.D_true, truth_name)


PNG_COMPRESSION = 3  # zlib's level: a third faster to encode than PIL's default 6, the file 2 % larger


def _save(fig: Figure, path: Path, dpi: float | None = None) -> Path:
    fig.savefig(path, dpi=dpi or "figure", pil_kwargs={"compress_level": PNG_COMPRESSION})
    return path


def _single(title: str, figsize: tuple[float, float], draw: Callable[[Axes], None]) -> Figure:
    fig = _figure(figsize=figsize, layout="constrained")
    ax = fig.subplots()
    draw(ax)
    fig.suptitle(title)
    return fig


def _estimates_figure(data: FlightData, title: str) -> Figure:
    """2 x 2 panels on one time axis; each estimate keeps its own y scale, with its tick labels."""
    fig = _figure(figsize=(10, 6.5), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True)
    _draw_estimates(axes.ravel(), data)
    for ax in axes[0]:  # the shared time axis is labelled once, below
        ax.set_xlabel("")
    fig.suptitle(f"{title}: disturbance estimates (solid) and truth (dashed)")
    return fig


def _summary_figure(data: FlightData, eq: tuple[Array, Array] | str, metrics: dict[str, Any]) -> Figure:
    """The one page, on a fixed grid (a layout engine would measure every text once more before drawing)."""
    fig = _figure(figsize=(18, 10.5))
    grid = fig.add_gridspec(3, 5, left=0.04, right=0.99, bottom=0.05, top=0.93, wspace=0.3, hspace=0.38)
    _draw_path(fig.add_subplot(grid[0:2, 0:2], projection="3d"), data)
    _draw_error(fig.add_subplot(grid[0, 2:5]), data, eq, metrics)
    _draw_inputs([fig.add_subplot(grid[1, 2:5])], data, eq)
    _draw_tension(fig.add_subplot(grid[2, 0]), data)
    _draw_estimates([fig.add_subplot(grid[2, k]) for k in range(1, 5)], data)
    fig.suptitle(_title(data), fontsize=13)
    return fig


def build_figures(data: FlightData, eq: tuple[Array, Array] | str | None = None) -> dict[str, Figure]:
    """The review figures of one flight by file stem (see the module docstring), open: the caller saves or
    closes them (:func:`figures` writes them)."""
    eq = equilibrium_of(data) if eq is None else eq
    metrics = metrics_of(data)
    title = _title(data)
    with _style():
        path_fig = _figure(figsize=(7.5, 6.5), layout="constrained")
        _draw_path(path_fig.add_subplot(projection="3d"), data)
        path_fig.suptitle(title)
        inputs_fig = _figure(figsize=(8, 7), layout="constrained")
        axes = inputs_fig.subplots(3, 1, sharex=True)
        _draw_inputs(list(axes), data, eq)
        inputs_fig.suptitle(title)
        return {"path_3d": path_fig, "inputs": inputs_fig,
                "error": _single(title, (8, 4), lambda ax: _draw_error(ax, data, eq, metrics)),
                "tension": _single(title, (8, 4), lambda ax: _draw_tension(ax, data)),
                "estimates": _estimates_figure(data, title), "summary": _summary_figure(data, eq, metrics)}


def figures(data: FlightData, plots_dir: str | Path) -> list[Path]:
    """Write the review figures of one flight (see the module docstring); return their paths."""
    out = Path(plots_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [_save(fig, out / f"{name}.png", dpi=100 if name == "summary" else None)
            for name, fig in build_figures(data).items()]


def _title(data: FlightData) -> str:
    cut = data.truncated_at_s
    return f"{data.name}: {data.path.name}" + ("" if cut is None else f" (truncated at t = {cut:.3f} s)")


def summary(data: FlightData, png: str | Path, eq: tuple[Array, Array] | str | None = None,
            metrics: dict[str, Any] | None = None) -> Path:
    """One page: 3-D path, error, inputs, tension, and the four estimates (what `fly` puts beside its log).
    ``metrics``: the flight's (needed when data is a decimated load; default: recomputed from data)."""
    eq = equilibrium_of(data) if eq is None else eq
    with _style():
        return _save(_summary_figure(data, eq, metrics_of(data) if metrics is None else metrics), Path(png), dpi=100)


def review(log_path: str | Path, plots_dir: str | Path | None = None,
           metrics_out: str | Path | None = None) -> dict[str, Any]:
    """The contract's metrics recomputed from a flight log's states; figures into plots_dir, metrics as JSON
    into metrics_out (when given)."""
    data = load(log_path)
    metrics = metrics_of(data)
    if metrics_out is not None:
        Path(metrics_out).parent.mkdir(parents=True, exist_ok=True)
        Path(metrics_out).write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    if plots_dir is not None:
        figures(data, plots_dir)
    return metrics


def truncation_note(data: FlightData) -> str | None:
    """The console summary's line for a log that was cut off (a crash, a full disk), in the summary's columns:
    the metrics cover the flight up to there only. None for a whole log."""
    if data.truncated_at_s is None:
        return None
    return (f"  {'log':<22} truncated at t = {data.truncated_at_s:.3f} s: the figures and metrics end there "
            "(every complete chunk kept)")


def _label(data: FlightData, names: list[str]) -> str:
    return data.name if names.count(data.name) == 1 else f"{data.name} ({data.path.stem})"


def review_overlay(log_paths: Sequence[str | Path], plots_dir: str | Path) -> list[Path]:
    """Overlay several flights (a sweep): their error norms (log scale) and the errors of d_T and D_T against
    the truth (Fig. 7i, 7j; the truth of each flight's own log). Returns the figures' paths."""
    flights = [load(p) for p in log_paths]
    names = [f.name for f in flights]
    out = Path(plots_dir)
    out.mkdir(parents=True, exist_ok=True)
    from matplotlib import colormaps

    colors = colormaps["viridis"](np.linspace(0.0, 0.85, max(len(flights), 1)))
    with _style():
        fig = _figure(figsize=(8, 4.5), layout="constrained")
        ax = fig.subplots()
        spans = []
        for data, color in zip(flights, colors):
            error = np.linalg.norm(data.z[:, 0:3] - data.jet[:, 0, :], axis=1)
            ax.semilogy(data.t, np.maximum(error, 1e-12), color=color, lw=1.2, label=_label(data, names))
            spans.append(flight_range(error))
        _clip_log_axis(ax, spans)
        _plain_log_ticks(ax)
        ax.set_xlabel("time t (s)")
        ax.set_ylabel("load error ‖p − p*‖ (m)")
        ax.set_title("Tracking error, overlaid", y=TITLE_Y)
        ax.legend()
        first = _save(fig, out / "overlay_error.png")
        fig = _figure(figsize=(11, 4.5), layout="constrained")
        axes = fig.subplots(1, 2, sharex=True)
        for data, color in zip(flights, colors):
            for ax, index, truth, name in ((axes[0], 0, data.d_true, f"{ESTIMATES[0][1]} − d"),
                                           (axes[1], 1, data.D_true, f"{ESTIMATES[1][1]} − D")):
                gap = np.linalg.norm(data.xi[:, 3 * index: 3 * index + 3] - truth, axis=1)
                if np.any(np.isfinite(gap)):
                    ax.plot(data.t, gap, color=color, lw=1.2, label=_label(data, names))
                ax.set_title(f"‖{name}‖", y=TITLE_Y)
        for ax in axes:
            ax.set_xlabel("time t (s)")
            ax.set_ylabel("estimation error (m/s²)")
            ax.legend()
        fig.suptitle("Disturbance estimates against the truth, overlaid")
        second = _save(fig, out / "overlay_estimates.png")
    return [first, second]
