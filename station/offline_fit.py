"""The offline fit: recorded points in, coefficients and the 35-term state out.

It uses exactly the estimator the station and the board run, so a re-fit of a
run's journaled points reproduces the coefficients written to the board.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_protocol.estimator import EstimatorConfig, Model, PieceFit, SensorEstimator
from station.model import MODEL_NAMES
from station.points_csv import PointTable


@dataclass(frozen=True)
class OfflineFit:
    config: EstimatorConfig
    model: Model
    sensors: dict[str, SensorEstimator]


def fit_points(
    table: PointTable,
    breakpoint: float = 25.0,
    min_dt: float | None = None,
    model: str = "weighted",
) -> OfflineFit:
    """Feed every row in file order; gate only when min_dt is given."""
    config = EstimatorConfig(
        breakpoint=breakpoint, t_ref=breakpoint, min_dt=min_dt if min_dt is not None else 0.0
    )
    gate = min_dt is not None
    sensors: dict[str, SensorEstimator] = {}
    data = {"gyro": table.gyro, "accel": table.accel}
    for name, values in data.items():
        if values is None:
            continue
        est = SensorEstimator(config)
        for t, y in zip(table.temperature, values, strict=True):
            est.add(float(t), y, gate=gate)
        sensors[name] = est
    return OfflineFit(config=config, model=MODEL_NAMES[model], sensors=sensors)


def _piece_json(piece: PieceFit) -> dict[str, Any]:
    ok = piece.solvable and piece.slope is not None and piece.intercept is not None
    return {
        "n": float(piece.n) if not float(piece.n).is_integer() else int(piece.n),
        "slope": [float(v) for v in piece.slope] if ok and piece.slope else None,
        "intercept": [float(v) for v in piece.intercept] if ok and piece.intercept else None,
    }


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def fit_to_json(result: OfflineFit) -> dict[str, Any]:
    out: dict[str, Any] = {}
    state: dict[str, list[float | None]] = {}
    for name, est in result.sensors.items():
        fit = est.fit(result.model)
        out[name] = {"low": _piece_json(fit.low), "high": _piece_json(fit.high)}
        state[name] = [_finite_or_none(float(v)) for v in np.asarray(est.state, dtype=np.float64)]
    out["state"] = state
    return out


def fit_to_table(result: OfflineFit) -> str:
    lines = [
        f"model {result.model.name.lower()}, breakpoint {result.config.breakpoint:g} °C"
        f" (x centred on {result.config.t_ref:g} °C in the state)",
        f"{'sensor':<6} {'piece':<5} {'n':>6}  {'axis':<4} {'slope /°C':>14} {'offset @0°C':>14}",
    ]
    units = {"gyro": "dps", "accel": "g"}
    for name, est in result.sensors.items():
        fit = est.fit(result.model)
        for label, piece in (("low", fit.low), ("high", fit.high)):
            for axis, a in enumerate("xyz"):
                if piece.solvable and piece.slope is not None and piece.intercept is not None:
                    s = f"{piece.slope[axis]:14.6g}"
                    i = f"{piece.intercept[axis]:14.6g}"
                else:
                    s = i = f"{'(too few)':>14}"
                lines.append(
                    f"{name:<6} {label:<5} {piece.n:6.0f}  {a:<4} {s} {i}  {units[name]}"
                )
    return "\n".join(lines)
