"""PNG pictures of a board's calibration and of a batch, for the operator and the audit file.

Why matplotlib's Agg backend and ``Figure`` objects instead of ``pyplot``: a
station is often a headless PC or runs plots from a worker thread while the TUI
owns the terminal. ``Figure`` + ``FigureCanvasAgg`` never opens a window, keeps
no global figure list (so nothing leaks across a 200-board batch) and is safe to
use from any thread. Files are rendered to a temporary name and renamed, so a
half-written PNG never sits where a report links to it.

The per-board plot shows what an engineer needs to accept or reject a fit at a
glance: the accepted points (and the rejected ones faintly), each fitted piece
over the temperature range it was fitted on, the mock's truth dashed for
simulated boards, and residuals against the residual limit.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from station.config import LimitsSection, SensorLimits  # noqa: E402
from station.model import (  # noqa: E402
    AXES,
    UNITS,
    BoardResult,
    Outcome,
    PieceCoefficients,
    Point,
    RunResult,
)
from station.run.hysteresis import hysteresis_curves  # noqa: E402

__all__ = ["board_plot", "batch_summary", "OUTCOME_COLOURS"]

AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")
OUTCOME_COLOURS = {
    Outcome.PASS: "tab:green",
    Outcome.FAIL: "tab:red",
    Outcome.ERROR: "tab:orange",
    Outcome.ABORTED: "tab:gray",
}
PIECE_COLOURS = {"low": "tab:blue", "high": "tab:purple"}


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int) -> Path:
    from station.outputs.exports import atomic_write

    def write(f: IO[bytes]) -> None:
        FigureCanvasAgg(fig)
        fig.savefig(f, format="png", dpi=dpi, metadata={"Software": "imu-cal-station"})

    return atomic_write(path, write, what="plot")


def _piece_line(p: PieceCoefficients, axis: int) -> tuple[float, float] | None:
    if not p.solvable or p.slope is None or p.intercept is None:
        return None
    s, i = float(p.slope[axis]), float(p.intercept[axis])
    return (s, i) if math.isfinite(s) and math.isfinite(i) else None


def _fit_at(
    low: tuple[float, float] | None,
    high: tuple[float, float] | None,
    t: np.ndarray,
    breakpoint: float,
) -> np.ndarray:
    """The compensation the board would apply: high owns T == breakpoint, and a missing
    piece hands over to the other (SPEC §8.6), so residuals show what the board will do."""
    out = np.full(t.shape, np.nan)
    for mask, first, second in ((t < breakpoint, low, high), (t >= breakpoint, high, low)):
        line = first or second
        if line is not None:
            out[mask] = line[0] * t[mask] + line[1]
    return out


def _truth_curve(truth: Any, sensor: str, axis: int, t: np.ndarray) -> np.ndarray | None:
    """The mock's true offset: the exact curve when its model is given, else its lines."""
    if not isinstance(truth, Mapping):
        return None
    s = truth.get(sensor)
    if not isinstance(s, Mapping):
        return None
    try:
        if "knot_c" in s and "at_knot" in s:
            knot = float(s["knot_c"])
            d = t - knot
            slope = np.where(d < 0, float(s["low"]["slope"][axis]), float(s["high"]["slope"][axis]))
            curv = float((s.get("curvature") or (0.0, 0.0, 0.0))[axis])
            out: np.ndarray = float(s["at_knot"][axis]) + slope * d + curv * d * d
            return out
        bp = float(s.get("breakpoint_c", s.get("knot_c", 25.0)))
        lo = (float(s["low"]["slope"][axis]), float(s["low"]["intercept"][axis]))
        hi = (float(s["high"]["slope"][axis]), float(s["high"]["intercept"][axis]))
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    return _fit_at(lo, hi, t, bp)


def _limit(limits: LimitsSection | None, sensor: str) -> SensorLimits | None:
    if limits is None:
        return None
    lim = getattr(limits, sensor, None)
    return lim if isinstance(lim, SensorLimits) else None


def _title(result: BoardResult) -> str:
    head = (
        f"board {result.board} · serial {result.serial or '?'} · uid {result.uid or '?'}"
        f" · {result.outcome.value.upper()}{' (marginal)' if result.marginal else ''}"
    )
    if result.reasons:
        more = f" (+{len(result.reasons) - 1} more)" if len(result.reasons) > 1 else ""
        head += f"\n{result.reasons[0]}{more}"
    return head


def draw_hysteresis(ax: Axes, curves: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
                    axis: int, unit: str) -> bool:
    """The heating and the cooling curve (a two-way sweep) and their largest gap, so the
    operator sees hysteresis where the fit's residuals cannot show it; False when the
    points do not tell it (one direction only, too little overlap)."""
    if curves is None:
        return False
    grid, heat, cool = curves
    ax.plot(grid, heat[:, axis], "-", lw=0.9, color="tab:red", alpha=0.8, label="heating")
    ax.plot(grid, cool[:, axis], "-", lw=0.9, color="tab:blue", alpha=0.8, label="cooling")
    gap = float(np.max(np.abs(heat[:, axis] - cool[:, axis])))
    ax.text(0.02, 0.03, f"hysteresis max {gap:.3g} {unit}", transform=ax.transAxes,
            ha="left", va="bottom", fontsize=6.5, family="monospace", color="0.25")
    return True


def board_plot(
    result: BoardResult,
    points: Sequence[Point],
    path: str | os.PathLike[str],
    breakpoint: float = 25.0,
    limits: LimitsSection | None = None,
    dpi: int = 80,
) -> Path:
    """Offset vs temperature per sensor axis with fits, truth and residuals; returns the path.

    Rows come in pairs (offsets, residuals) for each sensor that has a result or
    points; a board that never produced data still gets a picture with its title,
    so the plot directory has one file per board.
    """
    sensors = [s for s in ("gyro", "accel") if s in result.sensors or points]
    rows = max(1, 2 * len(sensors))
    # A fixed layout: constrained layout would double the render time of 12 axes.
    fig = Figure(figsize=(13, 2.6 * rows), dpi=dpi)
    fig.suptitle(_title(result), color=OUTCOME_COLOURS.get(result.outcome, "black"), fontsize=11)
    if not sensors:
        ax = fig.add_subplot(1, 1, 1)
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return _save(fig, path, dpi)
    head = 0.75 / (2.6 * rows)  # inches of title, as a fraction of the height
    grid = fig.add_gridspec(
        rows,
        3,
        height_ratios=[3, 1.4] * len(sensors),
        left=0.06,
        right=0.99,
        bottom=0.45 / (2.6 * rows),
        top=1.0 - head,
        wspace=0.22,
        hspace=0.28,
    )
    temps = np.array([p.temperature for p in points], dtype=np.float64)
    for row, sensor in enumerate(sensors):
        unit = result.sensors[sensor].unit if sensor in result.sensors else UNITS[sensor]
        res = result.sensors.get(sensor)
        lim = _limit(limits, sensor)
        values = np.array([getattr(p, sensor) for p in points], dtype=np.float64).reshape(-1, 3)
        ok = np.array([getattr(p, f"{sensor}_accepted") for p in points], dtype=bool)
        curves = hysteresis_curves(points, sensor)
        for axis in range(3):
            top: Axes = fig.add_subplot(grid[2 * row, axis])
            bottom: Axes = fig.add_subplot(grid[2 * row + 1, axis], sharex=top)
            y = values[:, axis]
            top.plot(temps[ok], y[ok], ".", ms=4, color=AXIS_COLOURS[axis], label="accepted")
            if (~ok).any():
                top.plot(temps[~ok], y[~ok], "x", ms=4, color="0.6", label="rejected")
            lines: dict[str, tuple[float, float] | None] = {"low": None, "high": None}
            if res is not None:
                for piece in ("low", "high"):
                    line = _piece_line(getattr(res, piece), axis)
                    lines[piece] = line
                    if line is None:
                        continue
                    sel = temps[
                        ok & ((temps < breakpoint) if piece == "low" else (temps >= breakpoint))
                    ]
                    lo_t = float(sel.min()) if sel.size else breakpoint - 1.0
                    hi_t = float(sel.max()) if sel.size else breakpoint + 1.0
                    lo_t, hi_t = (
                        (min(lo_t, breakpoint), breakpoint)
                        if piece == "low"
                        else (
                            breakpoint,
                            max(hi_t, breakpoint),
                        )
                    )
                    tt = np.array([lo_t, hi_t])
                    top.plot(
                        tt,
                        line[0] * tt + line[1],
                        "-",
                        lw=1.6,
                        color=PIECE_COLOURS[piece],
                        label=f"fit {piece}",
                    )
            if temps.size:
                span = np.linspace(float(temps.min()), float(temps.max()), 60)
                truth = _truth_curve(result.truth, sensor, axis, span)
                if truth is not None:
                    top.plot(span, truth, "--", lw=1.0, color="black", label="truth")
            draw_hysteresis(top, curves, axis, unit)
            top.axvline(breakpoint, color="0.75", lw=0.8, zorder=0)
            top.set_title(f"{sensor} {AXES[axis]}", fontsize=9)
            top.set_ylabel(unit, fontsize=8)
            top.tick_params(labelsize=7, labelbottom=False)
            if lim is not None and res is not None:
                texts = []
                for piece in ("low", "high"):
                    line = lines[piece]
                    if line is not None:
                        within = lim.slope_min[axis] <= line[0] <= lim.slope_max[axis]
                        texts.append(f"{piece} slope {line[0]:+.3g} {'ok' if within else 'OUT'}")
                texts.append(f"slope limit [{lim.slope_min[axis]:g}, {lim.slope_max[axis]:g}]")
                top.text(
                    0.02,
                    0.97,
                    "\n".join(texts),
                    transform=top.transAxes,
                    va="top",
                    fontsize=6.5,
                    family="monospace",
                    color="0.25",
                )
            if row == 0 and axis == 0:
                top.legend(fontsize=6.5, loc="lower right")
            fit = _fit_at(lines["low"], lines["high"], temps, breakpoint)
            resid = y - fit
            bottom.axhline(0.0, color="0.6", lw=0.8)
            bottom.plot(temps[ok], resid[ok], ".", ms=3, color=AXIS_COLOURS[axis])
            bound = lim.residual_max if lim is not None else None
            if bound is not None:
                bottom.axhline(bound, color="tab:red", ls="--", lw=0.9)
                bottom.axhline(-bound, color="tab:red", ls="--", lw=0.9)
            elif (
                res is not None and res.residual_max is not None and math.isfinite(res.residual_max)
            ):
                bottom.axhline(res.residual_max, color="0.5", ls=":", lw=0.9)
                bottom.axhline(-res.residual_max, color="0.5", ls=":", lw=0.9)
            bottom.axvline(breakpoint, color="0.75", lw=0.8, zorder=0)
            bottom.set_ylabel(f"resid {unit}", fontsize=8)
            bottom.tick_params(labelsize=7)
            if row == len(sensors) - 1:
                bottom.set_xlabel("temperature °C", fontsize=8)
    return _save(fig, path, dpi)


def _limit_values(limits: Any, sensor: str, key: str) -> list[float] | None:
    """Read a limit from RunInfo.limits: ``{"value": [..], "unit": ..}`` or a bare list."""
    if not isinstance(limits, Mapping):
        return None
    s = limits.get(sensor)
    if not isinstance(s, Mapping):
        return None
    v = s.get(key)
    if isinstance(v, Mapping):
        v = v.get("value")
    if isinstance(v, int | float):
        return [float(v)] * 3
    if isinstance(v, list | tuple) and len(v) == 3:
        try:
            return [float(x) for x in v]
        except (TypeError, ValueError):
            return None
    return None


def batch_summary(
    run: RunResult,
    path: str | os.PathLike[str],
    limits: LimitsSection | None = None,
    dpi: int = 80,
) -> Path:
    """Outcome counts and every board's slopes against the slope limits, in one picture.

    Limits come from ``limits`` when given, else from the numbers recorded in the
    run (``RunInfo.limits``), so a summary redrawn from the database years later
    shows the limits the boards were actually judged against.
    """
    fig = Figure(figsize=(15, 4.6), dpi=dpi)
    info = run.info
    fig.suptitle(
        f"run {info.run_id} · lot {info.lot or '-'} · station {info.station_id}"
        f" · {len(run.boards)} boards{' · ABORTED' if run.aborted else ''}",
        fontsize=11,
    )
    axes = fig.subplots(
        1,
        3,
        width_ratios=[1, 2, 2],
        gridspec_kw={"left": 0.04, "right": 0.99, "top": 0.88, "bottom": 0.16, "wspace": 0.15},
    )
    counts = {o: sum(1 for b in run.boards if b.outcome == o) for o in Outcome}
    bars = axes[0].bar(
        [o.value for o in Outcome],
        [counts[o] for o in Outcome],
        color=[OUTCOME_COLOURS[o] for o in Outcome],
    )
    axes[0].bar_label(bars, fontsize=8)
    axes[0].yaxis.set_major_locator(MaxNLocator(integer=True))
    marginal = sum(1 for b in run.boards if b.marginal)
    axes[0].set_title(f"outcomes ({marginal} marginal)", fontsize=9)
    axes[0].tick_params(labelsize=8)
    labels = [b.serial or f"#{b.board}" for b in run.boards]
    xs = np.arange(len(run.boards), dtype=np.float64)
    for ax, sensor in zip(axes[1:], ("gyro", "accel"), strict=True):
        lim = _limit(limits, sensor)
        lo_lim = list(lim.slope_min) if lim else _limit_values(info.limits, sensor, "slope_min")
        hi_lim = list(lim.slope_max) if lim else _limit_values(info.limits, sensor, "slope_max")
        unit = UNITS[sensor]
        for axis in range(3):
            for piece, marker, shift in (("low", "o", -0.12), ("high", "^", 0.12)):
                ys = []
                for b in run.boards:
                    s = b.sensors.get(sensor)
                    line = _piece_line(getattr(s, piece), axis) if s is not None else None
                    ys.append(np.nan if line is None else line[0])
                ax.scatter(
                    xs + shift + (axis - 1) * 0.05,
                    ys,
                    marker=marker,
                    s=18,
                    color=AXIS_COLOURS[axis],
                    label=f"{AXES[axis]} {piece}",
                )
            for bound in (lo_lim, hi_lim):
                if bound is not None:
                    ax.axhline(bound[axis], color=AXIS_COLOURS[axis], ls="--", lw=0.8, alpha=0.7)
        for i, b in enumerate(run.boards):
            if b.outcome != Outcome.PASS:
                ax.axvspan(i - 0.4, i + 0.4, color=OUTCOME_COLOURS[b.outcome], alpha=0.08, lw=0)
        ax.set_title(f"{sensor} slope per board ({unit}/°C; o low, ^ high; -- limits)", fontsize=9)
        ax.set_xticks(xs, labels, rotation=60 if len(labels) > 8 else 0, fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
        ax.set_xlim(-0.6, max(len(labels) - 0.4, 0.6))
        if len(run.boards):
            ax.legend(fontsize=6.5, ncol=3, loc="upper right")
    return _save(fig, path, dpi)
