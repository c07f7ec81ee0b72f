"""A board's hysteresis: how far its heating and cooling curves lie apart at equal temperature.

Why from the points and not from the fit: the fit is one curve through both directions, so
it averages the gap away; and the gap, not the fit's error, limits a board whose curves
differ (the real recording in data/recorded: 0.21 dps RMS, BENCHMARKS §3). Each accepted
point is labelled with its direction (the sign of its step from the point before, which
the ΔT gate makes the chamber's direction, station/chamber/plan.py), each direction's
points become a curve per axis (linear between points sorted by temperature), and both are
compared on a 0.5 °C grid over the temperatures both directions cover. Pure: it runs the
same on a live board, a record or a replay.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from station.chamber.plan import directions
from station.model import Point

__all__ = ["GRID_C", "MIN_OVERLAP_C", "Hysteresis", "hysteresis", "hysteresis_curves"]

#: Spacing of the temperatures at which the two curves are compared.
GRID_C = 0.5
#: Temperatures both directions must share before a figure is given (less says nothing).
MIN_OVERLAP_C = 5.0


@dataclass(frozen=True)
class Hysteresis:
    """Heating minus cooling, per axis, over ``low_c``..``high_c``."""

    sensor: str
    rms: tuple[float, float, float]
    max: tuple[float, float, float]
    """Largest |heating − cooling| per axis."""
    low_c: float
    high_c: float
    n_heating: int
    n_cooling: int

    def to_dict(self) -> dict[str, object]:
        return {"sensor": self.sensor, "rms": list(self.rms), "max": list(self.max),
                "low_c": self.low_c, "high_c": self.high_c, "n_heating": self.n_heating,
                "n_cooling": self.n_cooling}


def _curve(temps: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    order = np.argsort(temps, kind="stable")
    t, v = temps[order], values[order]
    # equal temperatures (a soak) become their mean, so the curve is a function
    uniq, inverse = np.unique(t, return_inverse=True)
    mean = np.zeros((uniq.size, v.shape[1]))
    np.add.at(mean, inverse, v)
    mean /= np.bincount(inverse)[:, None]
    return np.stack([np.interp(grid, uniq, mean[:, a]) for a in range(v.shape[1])], axis=1)


def hysteresis_curves(points: Sequence[Point], sensor: str
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(grid °C, heating curve, cooling curve) on the shared range; None when the two
    directions share less than :data:`MIN_OVERLAP_C` or have fewer than two points each."""
    if len(points) < 4:
        return None
    temps = np.array([p.temperature for p in points])
    values = np.array([p.gyro if sensor == "gyro" else p.accel for p in points], dtype=float)
    accepted = np.array([p.gyro_accepted if sensor == "gyro" else p.accel_accepted
                         for p in points])
    dirs = np.array(directions(list(temps)))
    heat = (dirs == "heating") & accepted
    cool = (dirs == "cooling") & accepted
    if heat.sum() < 2 or cool.sum() < 2:
        return None
    lo = max(temps[heat].min(), temps[cool].min())
    hi = min(temps[heat].max(), temps[cool].max())
    if hi - lo < MIN_OVERLAP_C:
        return None
    grid = np.arange(lo, hi + 1e-9, GRID_C)
    return grid, _curve(temps[heat], values[heat], grid), _curve(temps[cool], values[cool], grid)


def hysteresis(points: Sequence[Point], sensor: str) -> Hysteresis | None:
    """The gap between the heating and the cooling curve, or None when it cannot be told."""
    curves = hysteresis_curves(points, sensor)
    if curves is None:
        return None
    grid, heat, cool = curves
    gap = heat - cool
    dirs = directions([p.temperature for p in points])
    rms = np.sqrt(np.mean(gap ** 2, axis=0))
    mx = np.max(np.abs(gap), axis=0)
    return Hysteresis(
        sensor=sensor,
        rms=(float(rms[0]), float(rms[1]), float(rms[2])),
        max=(float(mx[0]), float(mx[1]), float(mx[2])),
        low_c=float(grid[0]), high_c=float(grid[-1]),
        n_heating=dirs.count("heating"), n_cooling=dirs.count("cooling"))
