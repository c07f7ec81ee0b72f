"""Exports of a run: one JSON document and one flat CSV, for MES uploads and spreadsheets.

Why strict JSON (NaN and infinities become null): the consumers are other
languages' parsers and databases, and Python's default ``NaN`` token is not JSON;
a document that one uploader rejects is a record lost. Why a flat CSV of one
row per board × measurement: it loads into any spreadsheet or pandas pivot
without knowing the nesting, and the row count does not depend on which values
happen to be missing (a missing value is an empty cell, never a missing row).

Both files are written to a temporary name and renamed into place, so a reader
(or an upload watching the directory) never sees half a file, and a crash leaves
either the old file or the new one.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from station.errors import RecordError
from station.model import AXES, PIECES, BoardResult, PieceCoefficients, RunResult, SensorResult
from station.store.codec import strict

__all__ = [
    "CSV_COLUMNS",
    "QUANTITIES",
    "board_to_json",
    "csv_rows",
    "csv_text",
    "json_text",
    "run_to_json",
    "strict",
    "write_csv",
    "write_json",
]

CSV_COLUMNS = (
    "run_id",
    "board",
    "serial",
    "uid",
    "transport",
    "outcome",
    "sensor",
    "piece",
    "axis",
    "quantity",
    "value",
    "unit",
)
QUANTITIES = (
    "slope",
    "intercept",
    "n",
    "residual_rms",
    "residual_max",
    "jump",
    "truth_slope",
    "truth_intercept",
    "error_slope",
    "error_intercept",
)


def _vec(v: Sequence[float] | None) -> list[float | None] | None:
    return None if v is None else [strict(float(x)) for x in v]


def _n(n: float) -> int | float | None:
    f = float(n)
    if not math.isfinite(f):
        return None
    return int(f) if f.is_integer() else f


def _piece_json(p: PieceCoefficients) -> dict[str, Any]:
    return {"n": _n(p.n), "slope": _vec(p.slope), "intercept": _vec(p.intercept)}


def _sensor_json(s: SensorResult) -> dict[str, Any]:
    return {
        "low": _piece_json(s.low),
        "high": _piece_json(s.high),
        "residual_rms": strict(s.residual_rms),
        "residual_max": strict(s.residual_max),
        "jump": _vec(s.jump),
    }


def board_to_json(b: BoardResult) -> dict[str, Any]:
    """One device entry of :func:`run_to_json`; truth keys only for simulated boards."""
    out: dict[str, Any] = {
        "board": b.board,
        "port": b.port,
        "uid": b.uid,
        "serial": b.serial,
        "firmware": b.firmware,
        "transport": b.transport,
        "outcome": b.outcome.value,
        "reasons": list(b.reasons),
        "failed_step": b.failed_step,
        "marginal": b.marginal,
        "coefficients": {name: _sensor_json(s) for name, s in b.sensors.items()},
        "checks": [
            {
                "name": c.name,
                "sensor": c.sensor,
                "piece": c.piece,
                "axis": c.axis,
                "value": strict(c.value),
                "low": strict(c.low),
                "high": strict(c.high),
                "unit": c.unit,
                "passed": c.passed,
                "marginal": c.marginal,
            }
            for c in b.checks
        ],
        "nvm": {
            "written": b.nvm.written,
            "verified": b.nvm.verified,
            "sequence": b.nvm.sequence,
            "slot": b.nvm.slot,
            "as_found": strict(b.nvm.as_found),
            "as_left": strict(b.nvm.as_left),
        },
        "points": b.points,
        "rejected_windows": b.rejected_windows,
        "stats": strict(b.stats),
    }
    if b.truth is not None:
        out["truth"] = strict(b.truth)
        out["truth_error"] = strict(b.truth_error or {})
    return out


def run_to_json(run: RunResult) -> dict[str, Any]:
    """The run as one strict-JSON-ready dict (``json.dumps(..., allow_nan=False)`` succeeds)."""
    i = run.info
    return {
        "run_id": i.run_id,
        "station_id": i.station_id,
        "operator": i.operator,
        "lot": i.lot,
        "software_version": i.software_version,
        "git_describe": i.git_describe,
        "started": i.started,
        "ended": i.ended,
        "aborted": run.aborted,
        "limits": strict(i.limits),
        "devices": [board_to_json(b) for b in run.boards],
    }


def json_text(run: RunResult) -> str:
    return json.dumps(run_to_json(run), indent=2, ensure_ascii=False, allow_nan=False) + "\n"


# --------------------------------------------------------------------------- CSV


def _cell(value: float | int | None) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, int):
        return str(value)
    f = float(value)
    return repr(f) if math.isfinite(f) else ""


def _truth_piece(table: Any, sensor: str, piece: str) -> Mapping[str, Any] | None:
    if not isinstance(table, Mapping):
        return None
    s = table.get(sensor)
    if not isinstance(s, Mapping):
        return None
    p = s.get(piece)
    return p if isinstance(p, Mapping) else None


def _at(values: Any, i: int) -> float | None:
    try:
        v = values[i]
    except (TypeError, IndexError, KeyError):
        return None
    return None if v is None else float(v)


def _measurements(b: BoardResult) -> Iterator[tuple[str, str, str, str, float | None, str]]:
    """(sensor, piece, axis, quantity, value, unit) for every measurement of a board."""
    for name, s in b.sensors.items():
        u = s.unit
        for piece_name in PIECES:
            p: PieceCoefficients = getattr(s, piece_name)
            for i, axis in enumerate(AXES):
                yield name, piece_name, axis, "slope", _at(p.slope, i), f"{u}/°C"
                yield name, piece_name, axis, "intercept", _at(p.intercept, i), u
            yield name, piece_name, "", "n", p.n, "points"
        yield name, "", "", "residual_rms", s.residual_rms, u
        yield name, "", "", "residual_max", s.residual_max, u
        for i, axis in enumerate(AXES):
            yield name, "", axis, "jump", _at(s.jump, i), u
        if b.truth is None:
            continue
        for piece_name in PIECES:
            truth = _truth_piece(b.truth, name, piece_name) or {}
            error = _truth_piece(b.truth_error, name, piece_name) or {}
            for i, axis in enumerate(AXES):
                yield name, piece_name, axis, "truth_slope", _at(truth.get("slope"), i), f"{u}/°C"
                yield name, piece_name, axis, "truth_intercept", _at(truth.get("intercept"), i), u
                yield name, piece_name, axis, "error_slope", _at(error.get("slope"), i), f"{u}/°C"
                yield name, piece_name, axis, "error_intercept", _at(error.get("intercept"), i), u


def csv_rows(run: RunResult) -> list[dict[str, str]]:
    """Rows of the flat CSV; a board with no fit (an early ERROR) still gets one row."""
    rows: list[dict[str, str]] = []
    for b in run.boards:
        base = {
            "run_id": run.info.run_id,
            "board": str(b.board),
            "serial": b.serial or "",
            "uid": b.uid or "",
            "transport": b.transport,
            "outcome": b.outcome.value,
        }
        measured = False
        for sensor, piece, axis, quantity, value, unit in _measurements(b):
            measured = True
            rows.append(
                {
                    **base,
                    "sensor": sensor,
                    "piece": piece,
                    "axis": axis,
                    "quantity": quantity,
                    "value": _cell(value),
                    "unit": unit,
                }
            )
        if not measured:
            rows.append(
                {
                    **base,
                    "sensor": "",
                    "piece": "",
                    "axis": "",
                    "quantity": "",
                    "value": "",
                    "unit": "",
                }
            )
    return rows


def csv_text(run: RunResult) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(csv_rows(run))
    return buf.getvalue()


# --------------------------------------------------------------------------- files


def atomic_write(
    path: str | os.PathLike[str], write: Callable[[IO[bytes]], None], what: str = "export"
) -> Path:
    """Write via a temp file in the same directory, fsync, rename: a crash leaves the old file or the new."""
    target = Path(path)
    tmp_name: str | None = None
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, target)
        tmp_name = None
    except OSError as exc:
        raise RecordError(f"{target}: cannot write {what}: {exc}") from exc
    finally:
        if tmp_name is not None:
            try:
                os.unlink(tmp_name)
            except OSError:
                pass
    return target


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    data = text.encode("utf-8")

    def write(f: IO[bytes]) -> None:
        f.write(data)

    return atomic_write(path, write)


def write_json(run: RunResult, path: str | os.PathLike[str]) -> Path:
    return atomic_write_text(path, json_text(run))


def write_csv(run: RunResult, path: str | os.PathLike[str]) -> Path:
    return atomic_write_text(path, csv_text(run))
