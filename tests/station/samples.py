"""The sample run that the record, export, plot and report tests share.

Plain data builders (not tests), kept in one module so every test file builds
exactly the same run.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from station.model import (
    BoardResult,
    LimitCheck,
    NvmOutcome,
    Outcome,
    PieceCoefficients,
    Point,
    RunInfo,
    RunResult,
    SensorResult,
    Step,
)
from station.store import RecordStore

REPO = Path(__file__).resolve().parents[2]
BREAKPOINT = 25.0

# --------------------------------------------------------------------------- samples

TRUE_LINES = {
    # sensor: (unit, slope_low, slope_high, at_knot)
    "gyro": ("dps", (0.02, -0.03, 0.05), (0.03, -0.02, 0.04), (0.5, -0.2, 0.1)),
    "accel": ("g", (0.001, -0.0008, 0.0012), (0.0011, -0.0009, 0.001), (0.01, -0.02, 0.005)),
}


def true_offset(sensor: str, t: float) -> tuple[float, float, float]:
    _, lo, hi, at = TRUE_LINES[sensor]
    s = lo if t < BREAKPOINT else hi
    return (
        at[0] + s[0] * (t - BREAKPOINT),
        at[1] + s[1] * (t - BREAKPOINT),
        at[2] + s[2] * (t - BREAKPOINT),
    )


def truth_dict() -> dict[str, Any]:
    """The shape mocks.physics.BoardTruth.to_dict() produces (the parts reports read)."""
    out: dict[str, Any] = {}
    for sensor, (unit, lo, hi, at) in TRUE_LINES.items():
        entry: dict[str, Any] = {
            "unit": unit,
            "knot_c": BREAKPOINT,
            "at_knot": list(at),
            "curvature": [0.0, 0.0, 0.0],
        }
        for piece, slope in (("low", lo), ("high", hi)):
            entry[piece] = {
                "slope": list(slope),
                "intercept": [a - s * BREAKPOINT for a, s in zip(at, slope, strict=True)],
            }
        out[sensor] = entry
    out["gravity"] = [0.0, 0.0, 1.0]
    return out


def sample_points(board: int, n: int = 24) -> list[Point]:
    pts = []
    for i in range(n):
        t = -20.0 + i * (105.0 / (n - 1))
        wobble = 0.001 * ((i % 3) - 1)
        g = true_offset("gyro", t)
        a = true_offset("accel", t)
        pts.append(
            Point(
                board=board,
                index=i,
                t_us=1_000_000 * (60 * i + 2),
                temperature=t,
                gyro=(g[0] + wobble, g[1] - wobble, g[2]),
                accel=(a[0] + wobble / 20, a[1], a[2] - wobble / 20),
                gyro_accepted=i != 5,
                accel_accepted=True,
            )
        )
    return pts


def _sensor(sensor: str, scale: float = 1.0) -> SensorResult:
    unit, lo, hi, at = TRUE_LINES[sensor]

    def piece(slope: tuple[float, float, float], n: float) -> PieceCoefficients:
        s = tuple(v * scale for v in slope)
        icpt = tuple(a - v * BREAKPOINT for a, v in zip(at, s, strict=True))
        return PieceCoefficients(
            n=n,
            solvable=True,
            slope=(s[0], s[1], s[2]),
            intercept=(icpt[0], icpt[1], icpt[2]),
            spread_c=17.25,
        )

    return SensorResult(
        sensor=sensor,
        unit=unit,
        low=piece(lo, 11.0),
        high=piece(hi, 13.0),
        residual_rms=0.0011 if sensor == "gyro" else 0.00004,
        residual_max=0.0031 if sensor == "gyro" else 0.0001,
        jump=(1e-4, -2e-4, 0.0),
        state=tuple(float(k) * 0.5 for k in range(35)),
    )


def _checks(sensor: str, passed: bool) -> tuple[LimitCheck, ...]:
    return (
        LimitCheck("slope", sensor, "low", "x", 0.02, -0.1, 0.1, "dps/°C", True),
        LimitCheck(
            "residual_rms", sensor, None, None, 0.0011, None, 0.02, "dps", passed, not passed
        ),
    )


def sample_boards() -> tuple[BoardResult, BoardResult]:
    ok = BoardResult(
        board=0,
        port="socket://localhost:7001",
        transport="serial",
        uid="0011223344556677",
        serial="SN-0001",
        firmware="1.2.3",
        outcome=Outcome.PASS,
        reasons=(),
        failed_step=None,
        marginal=False,
        sensors={"gyro": _sensor("gyro"), "accel": _sensor("accel")},
        checks=_checks("gyro", True) + _checks("accel", True),
        nvm=NvmOutcome(
            written=True,
            verified=True,
            sequence=4,
            slot=1,
            as_found={"status": "ok", "active": {"sequence": 3, "slot": 0, "station": "S-0"}},
            as_left={"status": "ok", "active": {"sequence": 4, "slot": 1}},
            record_hex="ab" * 628,
            post_write_residual=(0.001, -0.002, 0.0, 1e-5, 0.0, -2e-5),
        ),
        points=24,
        rejected_windows=3,
        stats={"frames": 12000, "crc_errors": 2, "lost_samples": 0, "retries": 1},
        truth=truth_dict(),
        truth_error={
            "gyro": {
                "low": {"slope": [1e-4, 0.0, -1e-4], "intercept": [0.001, 0.0, 0.0]},
                "high": {"slope": [0.0, 2e-4, 0.0], "intercept": [0.0, -0.001, 0.0]},
            },
            "accel": {"low": {"slope": [0.0, 0.0, 0.0], "intercept": [0.0, 0.0, 0.0]}},
        },
    )
    bad = BoardResult(
        board=1,
        port="udp_multicast:239.74.163.2:2",
        transport="can",
        uid="8899aabbccddeeff",
        serial="SN-0002",
        firmware="1.2.3",
        outcome=Outcome.FAIL,
        reasons=("slope gyro.high.x = 0.3 dps/°C (limit <= 0.1)", "residual too large"),
        failed_step=Step.JUDGE.value,
        marginal=False,
        sensors={"gyro": _sensor("gyro", 10.0), "accel": _sensor("accel")},
        checks=_checks("gyro", False),
        nvm=NvmOutcome(as_found={"status": "no_cal"}),
        points=24,
        rejected_windows=0,
        stats={"frames": 11000, "crc_errors": 0},
    )
    return ok, bad


def sample_info(run_id: str = "20250101T000000Z-S01") -> RunInfo:
    return RunInfo(
        run_id=run_id,
        station_id="STATION-01",
        operator="ada",
        lot="LOT-7",
        software_version="0.1.0",
        git_describe="v0.1.0-3-gabc123",
        config_hash="c" * 64,
        limits_hash="l" * 64,
        started="2025-01-01T00:00:00+00:00",
        config_toml="[station]\nid = 'STATION-01'\n",
        limits={
            "marginal_fraction": 0.8,
            "gyro": {
                "slope_min": {"value": [-0.1, -0.1, -0.1], "unit": "dps/°C"},
                "slope_max": {"value": [0.1, 0.1, 0.1], "unit": "dps/°C"},
                "residual_max": {"value": 0.08, "unit": "dps"},
            },
            "accel": {
                "slope_min": {"value": [-0.003, -0.003, -0.003], "unit": "g/°C"},
                "slope_max": {"value": [0.003, 0.003, 0.003], "unit": "g/°C"},
            },
        },
    )


def sample_run(run_id: str = "20250101T000000Z-S01") -> RunResult:
    info = dataclasses.replace(sample_info(run_id), ended="2025-01-01T02:00:00+00:00")
    return RunResult(info=info, boards=sample_boards(), aborted=False, paths={"db": "x.db"})


def store_sample_run(store: RecordStore, run: RunResult) -> None:
    """Write a run the way the engine does, call by call."""
    info = dataclasses.replace(run.info, ended=None)
    store.start_run(info)
    for b in run.boards:
        store.add_board(info.run_id, b.board, b.port, b.transport, b.uid, b.serial, b.firmware)
        store.set_step(info.run_id, b.board, Step.COLLECT.value)
        store.journal_points(info.run_id, sample_points(b.board))
        store.save_result(info.run_id, b)
        store.set_step(info.run_id, b.board, Step.DONE.value)
    assert run.info.ended is not None
    store.end_run(info.run_id, run.info.ended, run.aborted)
    store.set_paths(info.run_id, run.paths)
