"""A synthetic station writing a realistic batch through the real RecordStore (tests and bench).

Each board gets what the engine writes for it -- add_board twice (port, then
identity), every step of the state machine, accepted points journaled as they
come, the NVM as found and as left, the result -- with fit figures drawn around
a lot's typical values, so a constructed lot has a known population and, where
asked, known outliers.
"""

from __future__ import annotations

import random
import zlib
from collections.abc import Callable, Mapping

from firmware_protocol import nvm
from firmware_protocol.estimator import empty_state
from station.model import (
    BoardResult,
    LimitCheck,
    NvmOutcome,
    Outcome,
    PieceCoefficients,
    Point,
    RunInfo,
    SensorResult,
    Step,
)
from station.store import RecordStore

STEPS = [Step.CONNECT, Step.IDENTIFY, Step.READ_AS_FOUND, Step.PREFLIGHT, Step.COLLECT, Step.FIT,
         Step.JUDGE, Step.UNLOCK, Step.WRITE, Step.COMMIT, Step.READBACK, Step.RESET,
         Step.READBACK_AFTER_RESET, Step.VERIFY, Step.DONE]

TYPICAL = {"gyro": (0.01, 0.5, 0.0012), "accel": (0.0004, 0.02, 0.00005)}
"""sensor: (slope, intercept, residual_rms) of a typical board."""

LIMITS = {"marginal_fraction": 0.8, "gyro": {"slope_max": {"value": [0.1, 0.1, 0.1], "unit": "dps/°C"}}}


def info(run_id: str, lot: str, station: str = "ST-01", operator: str = "ada",
         started: str = "2026-12-13T08:00:00+00:00") -> RunInfo:
    return RunInfo(run_id=run_id, station_id=station, operator=operator, lot=lot, software_version="0.1.0",
                   git_describe="v0.1.0", config_hash="c" * 16, limits_hash="l" * 16, started=started,
                   config_toml="[station]\nid = 'x'\n", limits=LIMITS)


def record_hex(uid: bytes, sequence: int, station: str) -> str:
    """A real, CRC-sealed NVM record (what the station wrote and proved)."""
    rec = nvm.NvmRecord(sequence=sequence, uid=uid, model=0, flags=1, breakpoint=25.0, t_ref=25.0,
                        min_dt=1.0, n_cap=3000.0, decay=0.9, t_min=-20.0, t_max=85.0, min_spread=2.0,
                        cal_time=1_700_000_000, station_id=station[:16],
                        gyro_state=tuple(empty_state()), accel_state=tuple(empty_state()))
    return nvm.encode_record(rec).hex()


def board_result(index: int, uid: str, serial: str, rng: random.Random, *, station: str = "ST-01",
                 scale: Mapping[str, float] | None = None, outcome: Outcome = Outcome.PASS,
                 position: float | None = None) -> BoardResult:
    """A PASS board whose figures scatter within ±5 % of TYPICAL; `scale` multiplies one metric,
    e.g. {"gyro.slope.low.x": 8.0}, to make a known outlier.

    With `position` (the board's place in its lot, 0..1) every figure sits on an evenly spaced
    grid over the lot, shifted per figure: a lot of such boards has no outlier by chance (a grid's
    modified z-scores stay below 1.6), so a constructed lot has exactly the outliers asked for.
    """
    scale = dict(scale or {})

    def fig(name: str, typical: float) -> float:
        if position is None:
            u = rng.uniform(-1.0, 1.0)
        else:
            u = 2.0 * ((position + (zlib.crc32(name.encode()) % 997) / 997) % 1.0) - 1.0
        return typical * (1.0 + 0.05 * u) * scale.get(name, 1.0)

    sensors = {}
    for sensor, (slope, icpt, rms) in TYPICAL.items():
        unit = "dps" if sensor == "gyro" else "g"

        def piece(name: str, sensor: str = sensor, slope: float = slope, icpt: float = icpt) -> PieceCoefficients:
            s = tuple(fig(f"{sensor}.slope.{name}.{a}", slope) for a in "xyz")
            i = tuple(fig(f"{sensor}.intercept.{name}.{a}", icpt) for a in "xyz")
            return PieceCoefficients(n=12.0, solvable=True, slope=(s[0], s[1], s[2]),
                                     intercept=(i[0], i[1], i[2]), spread_c=20.0)

        sensors[sensor] = SensorResult(
            sensor=sensor, unit=unit, low=piece("low"), high=piece("high"),
            residual_rms=fig(f"{sensor}.residual.rms", rms), residual_max=fig(f"{sensor}.residual.max", 3 * rms),
            jump=tuple(fig(f"{sensor}.jump.{a}", rms / 4) for a in "xyz"),  # type: ignore[arg-type]
            state=tuple(0.0 for _ in range(35)))
    seq = 1
    written = outcome == Outcome.PASS
    return BoardResult(
        board=index, port=f"/dev/ttyUSB{index}", transport="serial", uid=uid, serial=serial,
        firmware="1.2.3", outcome=outcome, reasons=() if written else ("slope out of limits",),
        failed_step=None if written else Step.JUDGE.value, marginal=False, sensors=sensors,
        checks=(LimitCheck("slope", "gyro", "low", "x", sensors["gyro"].low.slope[0], -0.1, 0.1,  # type: ignore[index]
                           "dps/°C", True),),
        nvm=NvmOutcome(written=written, verified=written, sequence=seq if written else None,
                       slot=0 if written else None, as_found={"status": "no_cal"},
                       as_left={"status": "ok", "active": {"sequence": seq, "slot": 0}} if written else {},
                       record_hex=record_hex(bytes.fromhex(uid), seq, station) if written else None),
        points=24, rejected_windows=2, stats={"frames": 1000})


def points(board: int, n: int, rng: random.Random) -> list[Point]:
    out = []
    for k in range(n):
        t = -20.0 + 105.0 * k / max(1, n - 1)
        out.append(Point(board=board, index=k, t_us=k * 4_000_000, temperature=t,
                         gyro=(0.01 * t + rng.gauss(0, 1e-3), 0.02 * t, -0.01 * t),
                         accel=(1e-4 * t, 2e-4 * t, -1e-4 * t)))
    return out


def write_batch(store: RecordStore, run_id: str, lot: str, n_boards: int, *, station: str = "ST-01",
                operator: str = "ada", seed: int = 1, uid_base: int = 0,
                outliers: Mapping[int, Mapping[str, float]] | None = None, n_points: int = 24,
                started: str = "2026-12-13T08:00:00+00:00",
                on_result: Callable[[int], None] | None = None,
                pace: Callable[[], None] | None = None) -> list[BoardResult]:
    """One batch, written the way the engine writes it; `on_result(board)` after each result commit."""
    rng = random.Random(seed)
    outliers = outliers or {}
    store.start_run(info(run_id, lot, station, operator, started))
    results = []
    for b in range(n_boards):
        store.add_board(run_id, b, f"/dev/ttyUSB{b}", "serial")
    uids = [f"{uid_base + b:024x}" for b in range(n_boards)]
    for b in range(n_boards):
        store.add_board(run_id, b, f"/dev/ttyUSB{b}", "serial", uids[b], f"SN-{uid_base + b:06d}", "1.2.3")
        for step in STEPS[:5]:
            store.set_step(run_id, b, step.value)
    pts = {b: points(b, n_points, rng) for b in range(n_boards)}
    for k in range(0, n_points, 4):  # the pump journals every board's new points together
        store.journal_points(run_id, [p for b in range(n_boards) for p in pts[b][k:k + 4]])
        if pace is not None:
            pace()
    for b in range(n_boards):
        store.save_nvm(run_id, b, NvmOutcome(as_found={"status": "no_cal"}))
        for step in STEPS[5:]:
            store.set_step(run_id, b, step.value)
        r = board_result(b, uids[b], f"SN-{uid_base + b:06d}", rng, station=station, scale=outliers.get(b),
                         position=(b + 0.5) / n_boards)
        store.log_event(run_id, b, "info", f"NVM written to slot A seq {r.nvm.sequence}, verified after reset")
        store.save_result(run_id, r)
        results.append(r)
        if on_result is not None:
            on_result(b)
        if pace is not None:
            pace()
    store.end_run(run_id, "2026-12-13T09:00:00+00:00")
    return results
