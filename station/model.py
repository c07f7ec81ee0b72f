"""The station's plain-data records: what a run produced, as frozen dataclasses.

Everything a report, an export or the TUI shows is one of these; none of them
holds a live object (a port, a thread), so they can be stored, compared in
tests and sent between threads freely.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class Outcome(StrEnum):
    PASS = "pass"
    FAIL = "fail"
    ERROR = "error"
    ABORTED = "aborted"


class Step(StrEnum):
    """The board state machine, in order (README: "The run, step by step")."""

    PENDING = "pending"
    CONNECT = "connect"
    IDENTIFY = "identify"
    READ_AS_FOUND = "read_as_found"
    COLLECT = "collect"
    FIT = "fit"
    JUDGE = "judge"
    UNLOCK = "unlock"
    WRITE = "write"
    COMMIT = "commit"
    READBACK = "readback"
    RESET = "reset"
    READBACK_AFTER_RESET = "readback_after_reset"
    VERIFY = "verify"
    DONE = "done"
    LOST = "lost"


@dataclass(frozen=True)
class Point:
    """One accepted calibration point: a still window's means (journaled at once)."""

    board: int
    """Index of the board in the run."""
    index: int
    """0-based order of acceptance for this board (the journal key)."""
    t_us: int
    """Board time of the window end, unwrapped, µs."""
    temperature: float
    gyro: tuple[float, float, float]
    """Mean gyro offset, dps."""
    accel: tuple[float, float, float]
    """Mean accel minus the fixture's gravity, g."""
    gyro_accepted: bool = True
    accel_accepted: bool = True


@dataclass(frozen=True)
class PieceCoefficients:
    n: float
    solvable: bool
    slope: tuple[float, float, float] | None
    """Units per °C."""
    intercept: tuple[float, float, float] | None
    """Offset at T = 0 °C of this piece's line."""
    spread_c: float


@dataclass(frozen=True)
class SensorResult:
    sensor: str
    """'gyro' (dps) or 'accel' (g)."""
    unit: str
    low: PieceCoefficients
    high: PieceCoefficients
    residual_rms: float | None
    residual_max: float | None
    jump: tuple[float, float, float] | None
    """high(bp) - low(bp) per axis."""
    state: tuple[float, ...]
    """The 35 terms written to NVM."""


@dataclass(frozen=True)
class LimitCheck:
    name: str
    """e.g. 'slope', 'intercept', 'residual_rms', 'coverage_span'."""
    sensor: str
    piece: str | None
    axis: str | None
    value: float | None
    low: float | None
    high: float | None
    unit: str
    passed: bool
    marginal: bool = False

    def describe(self) -> str:
        where = ".".join(p for p in (self.sensor, self.piece, self.axis) if p)
        bounds = []
        if self.low is not None:
            bounds.append(f">= {self.low:g}")
        if self.high is not None:
            bounds.append(f"<= {self.high:g}")
        value = "n/a" if self.value is None else f"{self.value:.6g}"
        return f"{self.name} {where} = {value} {self.unit} (limit {' and '.join(bounds)})"


@dataclass(frozen=True)
class NvmOutcome:
    written: bool = False
    verified: bool = False
    sequence: int | None = None
    slot: int | None = None
    as_found: dict[str, Any] = field(default_factory=dict)
    """NVM status and the active record's summary before writing."""
    as_left: dict[str, Any] = field(default_factory=dict)
    record_hex: str | None = None
    """The 628 bytes written, hex."""
    post_write_residual: tuple[float, ...] | None = None
    """Compensated output after reset at the current temperature (gyro dps xyz, accel g xyz)."""


@dataclass(frozen=True)
class BoardResult:
    board: int
    port: str
    transport: str
    """'serial' or 'can'."""
    uid: str | None
    serial: str | None
    firmware: str | None
    outcome: Outcome
    reasons: tuple[str, ...]
    failed_step: str | None
    marginal: bool
    sensors: dict[str, SensorResult]
    checks: tuple[LimitCheck, ...]
    nvm: NvmOutcome
    points: int
    rejected_windows: int
    stats: dict[str, int]
    """Link counters: frames, crc errors, lost samples, retries, ..."""
    truth: dict[str, Any] | None = None
    """Simulated boards only: the mock's true offset model."""
    truth_error: dict[str, Any] | None = None
    """Simulated boards only: estimate minus truth per sensor/piece/axis."""


@dataclass(frozen=True)
class RunInfo:
    run_id: str
    station_id: str
    operator: str
    lot: str
    software_version: str
    git_describe: str
    config_hash: str
    limits_hash: str
    started: str
    """ISO 8601 UTC."""
    ended: str | None = None
    config_toml: str = ""
    limits: dict[str, Any] = field(default_factory=dict)
    """Limits as numbers with units (what the boards were judged against)."""


@dataclass(frozen=True)
class RunResult:
    info: RunInfo
    boards: tuple[BoardResult, ...]
    aborted: bool = False
    paths: dict[str, str] = field(default_factory=dict)
    """Where the database, JSON, CSV and plots were written."""
