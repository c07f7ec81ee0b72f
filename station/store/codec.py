"""Plain data <-> the station's records: the one codec of the store, the spool and the exports.

Two renderings of the same walk over a value:

- :func:`plain` is what the database and the spool keep: JSON-shaped (lists, string
  keys), NaN and infinities kept exactly, bytes as hex, numpy values as numbers, and
  anything else degraded to its repr rather than refused (a refusal would lose a whole
  result over one odd value in a free-form dict);
- :func:`strict` is what leaves the station (JSON export, factory upload): the same,
  with NaN and infinities turned into null, because other languages' parsers reject them.

Round trips: ``board_from_record(board_to_record(r)) == r`` (tuples and enums
restored), and the same for points, NVM outcomes and run infos.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

from station.model import (
    BoardResult,
    LimitCheck,
    NvmOutcome,
    Outcome,
    PieceCoefficients,
    Point,
    RunInfo,
    SensorResult,
)

__all__ = [
    "board_from_record",
    "board_to_record",
    "dumps",
    "info_from_record",
    "info_to_record",
    "nvm_from_record",
    "nvm_to_record",
    "pending_board",
    "plain",
    "point_from_record",
    "point_to_record",
    "strict",
]



def _default(obj: Any) -> Any:
    """numpy values become plain numbers; anything else degrades rather than refuses.

    Refusing to encode would lose the whole result over one odd value in a
    free-form dict (``as_found``, ``stats``), so bytes are kept as hex and other
    objects as their repr: the record is stored, slightly less typed.
    """
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    if isinstance(obj, bytes | bytearray | memoryview):
        return bytes(obj).hex()
    if isinstance(obj, set | frozenset):
        return sorted(obj, key=repr)
    return repr(obj)


def dumps(value: Any) -> str:
    # allow_nan: the database keeps NaN/inf exactly (strict JSON is the export's job).
    return json.dumps(value, default=_default, separators=(",", ":"), ensure_ascii=False)


def _tuple3(value: Any) -> tuple[float, float, float] | None:
    if value is None:
        return None
    a, b, c = value
    return (a, b, c)


def _real(value: float | None) -> float:
    """SQLite stores NaN as NULL; turn it back so points keep their shape."""
    return math.nan if value is None else float(value)


def point_to_record(p: Point) -> dict[str, Any]:
    return plain(asdict(p))


def point_from_record(d: Mapping[str, Any]) -> Point:
    gyro = _tuple3(d["gyro"])
    accel = _tuple3(d["accel"])
    assert gyro is not None and accel is not None
    return Point(
        board=int(d["board"]),
        index=int(d["index"]),
        t_us=int(d["t_us"]),
        temperature=d["temperature"],
        gyro=gyro,
        accel=accel,
        gyro_accepted=bool(d.get("gyro_accepted", True)),
        accel_accepted=bool(d.get("accel_accepted", True)),
        # spool lines and outbox rows written before schema 4 name no attempt: the first
        attempt=int(d.get("attempt", 1)),
    )


def plain(value: Any) -> Any:
    """A JSON round trip, so the dict we store equals the dict a replay would read."""
    return json.loads(dumps(value))


def strict(value: Any) -> Any:
    """:func:`plain`, with NaN and infinities as None: what strict JSON consumers accept."""
    return _finite(plain(value))


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def _piece_from(d: Mapping[str, Any]) -> PieceCoefficients:
    return PieceCoefficients(
        n=d["n"],
        solvable=bool(d["solvable"]),
        slope=_tuple3(d["slope"]),
        intercept=_tuple3(d["intercept"]),
        spread_c=d["spread_c"],
    )


def _sensor_from(d: Mapping[str, Any]) -> SensorResult:
    return SensorResult(
        sensor=d["sensor"],
        unit=d["unit"],
        low=_piece_from(d["low"]),
        high=_piece_from(d["high"]),
        residual_rms=d["residual_rms"],
        residual_max=d["residual_max"],
        jump=_tuple3(d["jump"]),
        state=tuple(d["state"]),
    )


def _check_from(d: Mapping[str, Any]) -> LimitCheck:
    return LimitCheck(
        name=d["name"],
        sensor=d["sensor"],
        piece=d["piece"],
        axis=d["axis"],
        value=d["value"],
        low=d["low"],
        high=d["high"],
        unit=d["unit"],
        passed=bool(d["passed"]),
        marginal=bool(d.get("marginal", False)),
    )


def nvm_to_record(n: NvmOutcome) -> dict[str, Any]:
    return plain(asdict(n))


def nvm_from_record(d: Mapping[str, Any]) -> NvmOutcome:
    pwr = d.get("post_write_residual")
    return NvmOutcome(
        written=bool(d.get("written", False)),
        verified=bool(d.get("verified", False)),
        sequence=d.get("sequence"),
        slot=d.get("slot"),
        as_found=dict(d.get("as_found") or {}),
        as_left=dict(d.get("as_left") or {}),
        record_hex=d.get("record_hex"),
        post_write_residual=None if pwr is None else tuple(pwr),
    )


def board_to_record(result: BoardResult) -> dict[str, Any]:
    """The JSON shape a BoardResult is stored (and spooled) in."""
    return plain(asdict(result))


def board_from_record(d: Mapping[str, Any]) -> BoardResult:
    """Inverse of :func:`board_to_record`: tuples and enums restored, so results compare equal."""
    return BoardResult(
        board=int(d["board"]),
        port=d["port"],
        transport=d["transport"],
        uid=d["uid"],
        serial=d["serial"],
        firmware=d["firmware"],
        outcome=Outcome(d["outcome"]),
        reasons=tuple(d["reasons"]),
        failed_step=d["failed_step"],
        marginal=bool(d["marginal"]),
        sensors={name: _sensor_from(s) for name, s in d["sensors"].items()},
        checks=tuple(_check_from(c) for c in d["checks"]),
        nvm=nvm_from_record(d["nvm"]),
        points=int(d["points"]),
        rejected_windows=int(d["rejected_windows"]),
        stats=dict(d["stats"]),
        truth=d.get("truth"),
        truth_error=d.get("truth_error"),
    )


def info_to_record(info: RunInfo) -> dict[str, Any]:
    return plain(asdict(info))


def info_from_record(d: Mapping[str, Any]) -> RunInfo:
    return RunInfo(
        run_id=d["run_id"],
        station_id=d["station_id"],
        operator=d["operator"],
        lot=d["lot"],
        software_version=d["software_version"],
        git_describe=d["git_describe"],
        config_hash=d["config_hash"],
        limits_hash=d["limits_hash"],
        started=d["started"],
        ended=d.get("ended"),
        config_toml=d.get("config_toml", ""),
        limits=dict(d.get("limits") or {}),
        batch=dict(d.get("batch") or {}),
    )


def pending_board(board: int, port: str, transport: str, uid: str | None, serial: str | None,
                  firmware: str | None, step: str | None, nvm: NvmOutcome | None,
                  points: int) -> BoardResult:
    """A board that has no result yet (a run in progress, or one that crashed), as a report
    shows it: ABORTED, with its last step as the reason."""
    return BoardResult(
        board=board, port=port, transport=transport, uid=uid, serial=serial, firmware=firmware,
        outcome=Outcome.ABORTED, reasons=(f"no result recorded (last step: {step or 'none'})",),
        failed_step=step, marginal=False, sensors={}, checks=(), nvm=nvm or NvmOutcome(),
        points=points, rejected_windows=0, stats={},
    )
