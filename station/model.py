"""The station's vocabulary and plain data: what every layer above may name.

Everything a report, an export or the TUI shows is one of these; none of them
holds a live object (a port, a thread), so they can be stored, compared in
tests and sent between threads freely. This is the bottom of the station's
layers (cli -> batch -> run -> transport / store -> model -> firmware_protocol):
it imports nothing of the station but its errors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from typing import Any

from firmware_protocol.vocabulary import AXES, MODEL_NAMES, PIECES, SENSORS, UNITS

__all__ = [
    "AXES",
    "MODEL_NAMES",
    "PIECES",
    "SENSORS",
    "UNITS",
    "BoardProgress",
    "BoardResult",
    "ExitCode",
    "LimitCheck",
    "NvmOutcome",
    "Outcome",
    "PieceCoefficients",
    "Point",
    "ResumeEntry",
    "RunInfo",
    "RunResult",
    "SensorResult",
    "Step",
    "Target",
    "Transport",
    "exit_code",
]


class Transport(StrEnum):
    """How a board is reached; the value is what records and exports store."""

    SERIAL = "serial"
    CAN = "can"


class ExitCode(IntEnum):
    """Exit codes of `station calibrate` (and `tui`); scripts depend on them."""

    OK = 0
    """Every board passed."""
    FAIL = 1
    """At least one board failed its limits."""
    USAGE = 2
    """A usage, configuration or input error: nothing was touched."""
    STATION = 3
    """A station or transport error: at least one board ended ERROR."""
    ABORTED = 4
    """The run was aborted (Ctrl-C, the operator)."""


class Outcome(StrEnum):
    PASS = "pass"
    FAIL = "fail"
    ERROR = "error"
    ABORTED = "aborted"


class Step(StrEnum):
    """The board state machine's states, in order (README: "The run, step by step");
    which may follow which, and their phases: :mod:`station.run.steps`."""

    PENDING = "pending"
    CONNECT = "connect"
    IDENTIFY = "identify"
    READ_AS_FOUND = "read_as_found"
    PREFLIGHT = "preflight"
    """Prove the product key before the sweep (unlock, back to the default session)."""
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
class Target:
    """Where a board is: a serial URL, or a node on a CAN bus."""

    transport: Transport
    url: str = ""
    interface: str = ""
    channel: str = ""
    node_id: int = 0
    port: int = 0
    """udp_multicast port of a simulated CAN bus (0: python-can's default)."""
    truth: dict[str, Any] | None = None
    """Simulated boards: the mock's truth, reported next to the estimate."""

    def __post_init__(self) -> None:
        # "serial"/"can" as plain strings (scripts, old records) become the enum
        object.__setattr__(self, "transport", Transport(self.transport))

    @property
    def label(self) -> str:
        if self.transport == Transport.SERIAL:
            return self.url
        return f"{self.interface}:{self.channel}:{self.node_id}"

    @property
    def bus(self) -> tuple[str, str, int]:
        """The CAN bus this target sits on (interface, channel, port); empty for serial."""
        return (self.interface, self.channel, self.port) if self.transport == Transport.CAN else ("", "", 0)

    def to_record(self) -> dict[str, Any]:
        """The target as plain data (the run records it, so a resume needs no command line)."""
        return {"transport": self.transport.value, "url": self.url, "interface": self.interface,
                "channel": self.channel, "node_id": self.node_id, "port": self.port}

    @classmethod
    def from_record(cls, d: dict[str, Any]) -> Target:
        return cls(Transport(d["transport"]), url=str(d.get("url", "")),
                   interface=str(d.get("interface", "")), channel=str(d.get("channel", "")),
                   node_id=int(d.get("node_id", 0)), port=int(d.get("port", 0)))


@dataclass
class BoardProgress:
    """What the operator sees of one board, copied out by `Engine.snapshot()`."""

    board: int
    port: str
    transport: str
    step: Step = Step.PENDING
    serial: str = ""
    uid: str = ""
    temperature: float | None = None
    n_low: int = 0
    n_high: int = 0
    span_low: float = 0.0
    span_high: float = 0.0
    coverage: float = 0.0
    rejected: int = 0
    residual: float | None = None
    outcome: Outcome | None = None
    reason: str = ""
    marginal: bool = False
    attempt: int = 1
    log: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Point:
    """One accepted calibration point: a still window's means (journaled at once)."""

    board: int
    """Index of the board in the run."""
    index: int
    """0-based order of acceptance for this board within its attempt."""
    t_us: int
    """Board time of the window end, unwrapped, µs."""
    temperature: float
    gyro: tuple[float, float, float]
    """Mean gyro offset, dps."""
    accel: tuple[float, float, float]
    """Mean accel minus the fixture's gravity, g."""
    gyro_accepted: bool = True
    accel_accepted: bool = True
    attempt: int = 1
    """The board's collection attempt: 1, then one more each time it is retried from zero
    (a retry that keeps its points continues the same attempt). The journal key is
    (board, attempt, index), so a retried board's points never collide with the earlier ones."""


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
    """The 648-byte record written, hex."""
    post_write_residual: tuple[float, ...] | None = None
    """Compensated output after reset at the current temperature (gyro dps xyz, accel g xyz)."""


@dataclass(frozen=True)
class BoardResult:
    board: int
    port: str
    transport: str
    """A Transport value: 'serial' or 'can'."""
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
    batch: dict[str, Any] = field(default_factory=dict)
    """How the batch was made: its targets and, when simulated, the fleet's seed, faults and
    replay file; what `--resume` restarts from when no target is given again."""


@dataclass(frozen=True)
class RunResult:
    info: RunInfo
    boards: tuple[BoardResult, ...]
    aborted: bool = False
    paths: dict[str, str] = field(default_factory=dict)
    """Where the database, JSON, CSV and plots were written."""


@dataclass(frozen=True)
class ResumeEntry:
    """What an interrupted run left of one board (matched by UID on resume)."""

    board: int
    points: tuple[Point, ...]
    step: str | None
    result: BoardResult | None
    """Set only when the board had finished PASS with a verified write."""
    as_found: dict[str, Any]


def exit_code(run: RunResult | None, boards: Sequence[BoardResult] = ()) -> ExitCode:
    """The exit code a run ends with: aborted beats error beats fail beats pass."""
    results = list(run.boards) if run is not None else list(boards)
    if (run is not None and run.aborted) or any(b.outcome == Outcome.ABORTED for b in results):
        return ExitCode.ABORTED
    if any(b.outcome == Outcome.ERROR for b in results):
        return ExitCode.STATION
    if any(b.outcome == Outcome.FAIL for b in results):
        return ExitCode.FAIL
    return ExitCode.OK
