"""Station configuration: one TOML file, every key documented with its default.

Why a schema of frozen dataclasses instead of a dict: a typo in a config file on a
production line must stop the run before any board is touched, and the error must
name the key and the line so the test engineer can fix it without reading code.
The defaults live here once; `station config --defaults` prints them as TOML and
`station.sample.toml` is generated from the same table.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

from station.central_url import check_central_url
from station.config_chamber import ChamberSettings
from station.errors import ConfigError
from station.model import MODEL_NAMES, SENSORS


@dataclass(frozen=True)
class StationSection:
    id: str = "STATION-01"
    """Station id written into every NVM record and result (max 16 ASCII chars)."""
    output_dir: str = "station-output"
    """Directory for the database, exports and plots unless given separately."""
    db: str = ""
    """SQLite path; empty = <output_dir>/station.db."""
    json: str = ""
    """JSON export path; empty = <output_dir>/run-<run_id>.json."""
    csv: str = ""
    """CSV export path; empty = <output_dir>/run-<run_id>.csv."""
    report_dir: str = ""
    """Directory for PNG plots; empty = <output_dir>/plots-<run_id>."""
    plots: bool = True
    """Write per-board and batch PNG plots."""
    search_ports: tuple[str, ...] = ("/dev/serial/by-id/*", "/dev/ttyUSB*", "/dev/ttyACM*")
    """Where a lost serial board is looked for (glob patterns) when its own port does not
    come back: a board found there with the same UID continues on that port."""


@dataclass(frozen=True)
class EstimatorSection:
    breakpoint_c: float = 25.0
    """Temperature splitting the two linear pieces; the high piece owns T == breakpoint."""
    min_dt_c: float = 1.0
    """ΔT gate: a point is accepted only this far from the last accepted one (seed [0038])."""
    n_cap: float = 3000.0
    """When a piece's N reaches this, all its terms are multiplied by `decay`."""
    decay: float = 0.9
    min_spread_c: float = 2.0
    """A piece whose root-mean-quartic pairwise spread is below this is not solvable."""
    model: str = "weighted"
    """weighted (seed eq. 7/13, default) | ols | hinge."""


@dataclass(frozen=True)
class StreamSection:
    rate_hz: int = 10
    """Sample rate the station asks of each board (board clock), where its link carries it."""
    link_share: float = 0.7
    """Share of each CAN bus / serial port the sample streams may take; the rest is for the
    service exchanges (ISO-TP) and bursts. Boards on a fuller link get a lower rate; a batch
    whose boards would get less than window.min_samples per window.duration_s is refused."""


@dataclass(frozen=True)
class SerialSection:
    baud: int = 115200
    """Baud rate of the serial ports (SPEC §1 default); what the link budget counts on."""


@dataclass(frozen=True)
class WindowSection:
    duration_s: float = 4.0
    """Length of one stillness window in board time."""
    min_samples: int = 10
    """A window with fewer valid samples is discarded (lost samples, bad frames)."""
    merge_until_gate: bool = True
    """Average the still windows between two ΔT-gate crossings into the next point
    (station/run/binning.py); false offers each window alone and the gate drops most of them."""


@dataclass(frozen=True)
class StillnessSection:
    gyro_std_max_dps: float = 0.25
    """Per-axis standard deviation of the gyro within a window."""
    accel_std_max_g: float = 0.02
    accel_norm_tol_g: float = 0.2
    """|mean accel| must be within this of 1 g (offsets of up to ~0.1 g at the extremes are normal)."""
    temp_rate_max_c_per_s: float = 0.25
    """A window whose temperature moves faster is rejected (the sensor lags the die)."""


@dataclass(frozen=True)
class FixtureSection:
    gravity_g: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """The gravity vector the fixture puts on the board, in g, in the board's axes."""


@dataclass(frozen=True)
class CompletionSection:
    min_points_per_piece: int = 10
    min_span_low_c: float = 25.0
    """Required temperature span of the accepted points below the breakpoint."""
    min_span_high_c: float = 40.0
    stall_timeout_s: float = 900.0
    """Board time without a temperature change of `stall_dt_c`: collection stops."""
    stall_dt_c: float = 0.5
    max_collect_s: float = 0.0
    """Board time limit for collecting; 0 = none (the sweep or the stall timeout ends it)."""


@dataclass(frozen=True)
class IntegritySection:
    """When a board's data is whole enough to be judged (station/run/integrity.py).

    Beyond any of these the board ends ERROR with the figures, never FAIL: a verdict
    on a sensor needs data the station has proven whole, and lost samples, windows cut
    short and holes in the sweep are the station's or the link's trouble, not the board's.
    """

    max_lost_fraction: float = 0.02
    """Samples missing from the stream (sequence gaps) beyond the frames the link damaged
    (counted by CRC and framing errors): what the station's sockets or a starved reader
    dropped, as a fraction of the samples the board sent while collecting."""
    max_short_fraction: float = 0.05
    """Windows cut short (fewer than `window.min_samples` valid samples) as a fraction of all."""
    min_windows_judged: int = 20
    """`max_short_fraction` is judged only over at least this many windows: of a retry that
    kept its points and collected two windows, one cut short by the end of collection says
    nothing about the station."""
    max_point_gap_c: float = 10.0
    """Largest temperature step between two consecutive points: a larger one is a hole in
    the sweep. Hysteresis and coverage are computed only over stretches without such
    holes; a hole after the stream was lost while collecting makes the board ERROR."""
    max_simulator_lag_s: float = 2.0
    """How far behind its schedule (real s) a simulated fleet may have run while the board
    collected: beyond it the samples came late and in bursts that the station's sockets and
    windows were not sized for, so the data is not proven whole (the fleet's own figure,
    not the board's). Shipped runs measure 0.03-0.06 s (BENCHMARKS.md)."""
    retries: int = 1
    """Automatic retries of a board that ended ERROR for one of these reasons (the station's
    own trouble, never the board's), while a retry can still collect: a driven chamber
    that accepts it, or a programmed sweep with as much left as the first attempt used.
    Each attempt is recorded; 0: the operator retries by hand."""


@dataclass(frozen=True)
class SensorLimits:
    slope_min: tuple[float, float, float] = (-0.1, -0.1, -0.1)
    slope_max: tuple[float, float, float] = (0.1, 0.1, 0.1)
    intercept_min: tuple[float, float, float] = (-5.0, -5.0, -5.0)
    intercept_max: tuple[float, float, float] = (5.0, 5.0, 5.0)
    residual_rms_max: float = 0.02
    residual_max: float = 0.08
    jump_max: float = 0.05
    """Largest allowed step between the two pieces at the breakpoint."""
    hysteresis_max: float = 1.0
    """Largest allowed gap between the heating and the cooling curve at equal temperature,
    per axis (station/run/hysteresis.py); judged when the points cover both directions.
    The real board in data/recorded measures 0.52 dps (gyro x): a tighter limit fails it."""


def _accel_limits() -> SensorLimits:
    return SensorLimits(
        slope_min=(-0.003, -0.003, -0.003),
        slope_max=(0.003, 0.003, 0.003),
        intercept_min=(-0.15, -0.15, -0.15),
        intercept_max=(0.15, 0.15, 0.15),
        residual_rms_max=0.002,
        residual_max=0.008,
        jump_max=0.005,
        hysteresis_max=0.005,
    )


@dataclass(frozen=True)
class LimitsSection:
    gyro: SensorLimits = field(default_factory=SensorLimits)
    """Gyro limits in dps and dps/°C; intercept is the offset at 0 °C."""
    accel: SensorLimits = field(default_factory=_accel_limits)
    """Accel limits in g and g/°C."""
    marginal_fraction: float = 0.8
    """A PASS with any metric beyond this fraction of its limit is flagged marginal."""


@dataclass(frozen=True)
class TimeoutsSection:
    request_s: float = 1.0
    """One UDS request (P2* from a responsePending extends it)."""
    commit_s: float = 10.0
    connect_s: float = 5.0
    reset_s: float = 3.0
    no_data_s: float = 10.0
    """Real seconds without a sample while streaming before the link is declared lost."""
    reconnect_s: float = 60.0
    """How long a lost board is searched for before it is reported ERROR."""


@dataclass(frozen=True)
class RetriesSection:
    service: int = 3
    """Attempts per UDS request (timeouts, corrupted replies)."""
    transaction: int = 3
    """Attempts of the whole NVM write transaction."""


@dataclass(frozen=True)
class CanSection:
    interface: str = "udp_multicast"
    channel: str = "239.74.163.2"
    bitrate: int = 500000
    """Passed to can.Bus for real interfaces; 0 passes none, so python-can's configuration
    (CAN_BITRATE, ~/.canrc) or the interface's own default decides."""
    port: int = 0
    """udp_multicast port (0 = python-can's default)."""
    receive_buffer: int = 16 << 20
    """Bytes asked for a udp_multicast bus socket's receive buffer (SO_RCVBUFFORCE where
    permitted, else SO_RCVBUF, capped by net.core.rmem_max; the log says what the kernel
    gave). Every frame is one datagram of ~1 KiB of buffer; 0 leaves the OS default. A
    tiny one starves the station on purpose (tests/station/test_starved.py)."""


@dataclass(frozen=True)
class SimulateSection:
    speed: float = 120.0
    """Simulated seconds per real second for --simulate fleets."""
    rate_hz: int = 5
    """Stream rate asked of simulated boards (replaces stream.rate_hz) where the link budget
    allows: the simulated links keep their physical rate while the boards' clocks run `speed`
    times fast, so a bus carries 1/speed of the board-time rate it would carry for real."""
    baud: int = 921600
    """Baud of every simulated serial board's UART (a USB-UART bridge's usual top rate)."""
    can_bitrate: int = 1000000
    """Bitrate of every simulated CAN bus (SPEC §4 supports 1 Mbit/s)."""
    can_boards_per_bus: int = 8
    """Simulated CAN boards per bus: M boards are spread over ceil(M / this) buses, as a
    chamber's harness spreads them over several adapters."""
    max_events_per_s: float = 36000.0
    """What this machine's station takes from a simulated fleet running beside it, in frames a
    second (CAN frames + serial frames) plus `board_events_per_s` for every board; the speed
    is lowered until the plan stays within it. Measured on 2 cores (BENCHMARKS.md §6): the
    station used 0.93 cores for 64 boards at 24,640 frames/s and 0.98 for 128 at 15,360, i.e.
    about 38,500 frames/s a core and 175 frames/s-worth a board (its threads and ISO-TP stack);
    64 boards passed at ~36,000, 128 failed 45 CAN boards at ~46,700."""
    board_events_per_s: float = 175.0
    """The cost of one board to the station, whatever its rate, in frames a second (see above)."""
    ui_board_events_per_s: float = 65.0
    """What one board costs a TUI that shows it (its row, redrawn twice a second in the UI's
    process, on the same cores as the engine and the fleet), in the same frames-a-second
    currency; counted only when a TUI is attached. Measured with `python -m bench.ui_cost`
    (its docstring has the table): the UI process used 0.10-0.12 cores for 64 boards, 0.8-0.9
    ms a board and refresh, i.e. 60-72 frames/s-worth a board at 38,500 frames/s a core."""
    profile: str = ""
    """Chamber profile TOML for --simulate (empty = the built-in -20 to 85 °C sweep)."""
    process_per_board: bool = False
    """Run each simulated serial board in a process of its own (mocks/procfleet.py), as real
    boards are independent; costs CPU: on 2 cores keep it for a handful of boards."""


@dataclass(frozen=True)
class RecordsSection:
    central: str = ""
    """The factory's PostgreSQL, e.g. "postgresql://station@factory-db/imucal" (empty: none).
    Records go to the local database first and are synced in the background; the password
    never goes here: PGPASSWORD, PGPASSFILE / ~/.pgpass or a service file (docs/factory.md)."""
    sync_interval_s: float = 1.0
    """How often the background sync looks for new records while the factory is reachable."""
    retry_max_s: float = 30.0
    """Longest wait between attempts while the factory is away (the wait doubles up to this)."""
    connect_timeout_s: float = 5.0
    """One connection attempt to the factory's database."""
    finish_timeout_s: float = 10.0
    """The last sync attempt when a batch finishes; what it cannot send waits for the next sync."""
    certificates: bool = True
    """Issue a signed certificate for every board written and verified (needs a signing key:
    IMUCAL_SIGNING_KEY or IMUCAL_SIGNING_KEY_FILE; simulated runs use the demo key)."""
    certificate_dir: str = ""
    """Directory for the certificates; empty = <report_dir or output_dir>/certificates-<run_id>."""


@dataclass(frozen=True)
class ScreeningSection:
    outlier_z: float = 3.5
    """Modified z-score (0.6745 (x - median) / MAD) beyond which a board is an outlier of its lot."""
    min_boards: int = 5
    """Fewer fitted boards in a lot than this: distributions are shown, no outlier is called."""
    metrics: tuple[str, ...] = ("slope", "intercept", "residual", "jump", "hysteresis")
    """Per-board figures screened: built-in families, or a result field holding numbers by name
    (e.g. "hysteresis"), flattened to sensor/axis names."""


@dataclass(frozen=True)
class Config:
    station: StationSection = field(default_factory=StationSection)
    estimator: EstimatorSection = field(default_factory=EstimatorSection)
    stream: StreamSection = field(default_factory=StreamSection)
    serial: SerialSection = field(default_factory=SerialSection)
    window: WindowSection = field(default_factory=WindowSection)
    stillness: StillnessSection = field(default_factory=StillnessSection)
    fixture: FixtureSection = field(default_factory=FixtureSection)
    completion: CompletionSection = field(default_factory=CompletionSection)
    integrity: IntegritySection = field(default_factory=IntegritySection)
    """When the data is whole enough for a verdict (station/run/integrity.py)."""
    limits: LimitsSection = field(default_factory=LimitsSection)
    timeouts: TimeoutsSection = field(default_factory=TimeoutsSection)
    retries: RetriesSection = field(default_factory=RetriesSection)
    can: CanSection = field(default_factory=CanSection)
    simulate: SimulateSection = field(default_factory=SimulateSection)
    records: RecordsSection = field(default_factory=RecordsSection)
    """The factory's central database, sync and certificates (docs/factory.md)."""
    screening: ScreeningSection = field(default_factory=ScreeningSection)
    """Lot screening: `station report --lot L --spc` and the TUI's batch summary."""
    chamber: ChamberSettings = field(default_factory=ChamberSettings)
    """The thermal chamber the station commands (station/config_chamber.py, docs/chamber.md)."""
    ports: tuple[str, ...] = ()
    """Serial URLs (pyserial serial_for_url: /dev/ttyUSB0, socket://, rfc2217://, hwgrep://)."""
    buses: tuple[str, ...] = ()
    """CAN targets INTERFACE:CHANNEL[:NODES], NODES like 1,2,5-8, e.g. socketcan:can0:1-3."""

    def validate(self) -> None:
        _check_values(self)


def _line_of(text: str, dotted: str) -> int | None:
    """Best-effort line number of a key in TOML text (tomllib does not report it)."""
    parts = dotted.split(".")
    key = parts[-1]
    section = ".".join(parts[:-1])
    current = ""
    pattern = re.compile(r"^\s*\[+\s*([^\]]+?)\s*\]+")
    for number, line in enumerate(text.splitlines(), start=1):
        m = pattern.match(line)
        if m:
            current = m.group(1).strip()
            continue
        if current == section and re.match(rf"^\s*\"?{re.escape(key)}\"?\s*=", line):
            return number
    return None


def _where(source: str, text: str, dotted: str) -> str:
    line = _line_of(text, dotted)
    return f"{source}:{line}" if line else source


def _coerce(value: Any, typ: Any, dotted: str) -> Any:
    origin = getattr(typ, "__origin__", None)
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{dotted}: expected true/false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{dotted}: expected an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{dotted}: expected a number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{dotted}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typ.__args__
        if not isinstance(value, list):
            raise ConfigError(f"{dotted}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], dotted) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{dotted}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, dotted) for v, a in zip(value, args, strict=True))
    raise ConfigError(f"{dotted}: unsupported type")  # pragma: no cover


def _build(cls: Any, data: dict[str, Any], prefix: str, source: str, text: str) -> Any:
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in names:
            known = ", ".join(sorted(names))
            raise ConfigError(
                f"{_where(source, text, dotted)}: unknown key '{dotted}' (known here: {known})"
            )
        typ = hints[key]
        if dataclasses.is_dataclass(typ):
            if not isinstance(value, dict):
                raise ConfigError(f"{_where(source, text, dotted)}: '{dotted}' must be a table")
            kwargs[key] = _build(typ, value, f"{dotted}.", source, text)
        else:
            try:
                kwargs[key] = _coerce(value, typ, dotted)
            except ConfigError as exc:
                raise ConfigError(f"{_where(source, text, dotted)}: {exc}") from None
    return cls(**kwargs)


def _check_values(cfg: Config) -> None:
    def need(ok: bool, key: str, why: str) -> None:
        if not ok:
            raise ConfigError(f"{key}: {why}")

    e = cfg.estimator
    need(e.min_dt_c >= 0, "estimator.min_dt_c", "must be >= 0")
    need(e.n_cap >= 10, "estimator.n_cap", "must be >= 10")
    need(0 < e.decay < 1, "estimator.decay", "must be between 0 and 1")
    need(e.min_spread_c >= 0, "estimator.min_spread_c", "must be >= 0")
    need(e.model in MODEL_NAMES, "estimator.model", " or ".join(MODEL_NAMES))
    need(1 <= cfg.stream.rate_hz <= 1000, "stream.rate_hz", "must be 1..1000")
    need(0 < cfg.stream.link_share <= 1, "stream.link_share", "must be in (0, 1]")
    need(cfg.serial.baud >= 300, "serial.baud", "must be >= 300")
    need(cfg.simulate.baud >= 300, "simulate.baud", "must be >= 300")
    need(cfg.simulate.can_bitrate >= 10000, "simulate.can_bitrate", "must be >= 10000")
    need(cfg.simulate.can_boards_per_bus >= 1, "simulate.can_boards_per_bus", "must be >= 1")
    need(cfg.can.receive_buffer >= 0, "can.receive_buffer", "must be >= 0 (0: the OS default)")
    need(cfg.simulate.max_events_per_s > 0, "simulate.max_events_per_s", "must be > 0")
    need(cfg.simulate.board_events_per_s >= 0, "simulate.board_events_per_s", "must be >= 0")
    need(cfg.simulate.ui_board_events_per_s >= 0, "simulate.ui_board_events_per_s", "must be >= 0")
    need(cfg.window.duration_s > 0, "window.duration_s", "must be > 0")
    need(cfg.window.min_samples >= 2, "window.min_samples", "must be >= 2")
    i = cfg.integrity
    need(0 <= i.max_lost_fraction <= 1, "integrity.max_lost_fraction", "must be in [0, 1]")
    need(0 <= i.max_short_fraction <= 1, "integrity.max_short_fraction", "must be in [0, 1]")
    need(i.min_windows_judged >= 1, "integrity.min_windows_judged", "must be >= 1")
    need(i.max_point_gap_c > 0, "integrity.max_point_gap_c", "must be > 0")
    need(i.max_simulator_lag_s > 0, "integrity.max_simulator_lag_s", "must be > 0")
    need(0 <= i.retries <= 10, "integrity.retries", "must be in 0..10")
    need(len(cfg.station.id.encode("ascii", "replace")) <= 16, "station.id", "at most 16 chars")
    need(cfg.station.id.isascii(), "station.id", "must be ASCII")
    g = cfg.fixture.gravity_g
    norm = sum(v * v for v in g) ** 0.5
    need(abs(norm - 1.0) < 0.01, "fixture.gravity_g", f"must be a unit vector (|g| = {norm:.3f})")
    for name in SENSORS:
        lim: SensorLimits = getattr(cfg.limits, name)
        for axis in range(3):
            need(lim.slope_min[axis] < lim.slope_max[axis], f"limits.{name}.slope_min", "min < max")
            need(
                lim.intercept_min[axis] < lim.intercept_max[axis],
                f"limits.{name}.intercept_min",
                "min < max",
            )
        need(lim.residual_rms_max > 0, f"limits.{name}.residual_rms_max", "must be > 0")
    need(0 < cfg.limits.marginal_fraction <= 1, "limits.marginal_fraction", "in (0, 1]")
    need(cfg.retries.service >= 1, "retries.service", "must be >= 1")
    need(cfg.retries.transaction >= 1, "retries.transaction", "must be >= 1")
    need(cfg.simulate.speed > 0, "simulate.speed", "must be > 0")
    need(cfg.can.bitrate >= 0, "can.bitrate", "must be >= 0 (0: python-can's configuration decides)")
    need(0 <= cfg.can.port <= 65535, "can.port", "must be 0..65535")
    r = cfg.records
    if r.central:
        try:
            check_central_url(r.central, "records.central")
        except ConfigError as exc:
            why = str(exc).removeprefix("records.central").lstrip(": ")
            raise type(exc)(f"records.central: {why}") from None
    need(r.sync_interval_s > 0, "records.sync_interval_s", "must be > 0")
    need(r.retry_max_s >= r.sync_interval_s, "records.retry_max_s", "must be >= records.sync_interval_s")
    need(r.connect_timeout_s > 0, "records.connect_timeout_s", "must be > 0")
    need(r.finish_timeout_s >= 0, "records.finish_timeout_s", "must be >= 0")
    need(cfg.screening.outlier_z > 0, "screening.outlier_z", "must be > 0")
    need(cfg.screening.min_boards >= 3, "screening.min_boards", "must be >= 3 (a median and a MAD)")
    for key, why in cfg.chamber.problems():
        need(False, f"chamber.{key}", why)


def load_config(path: str | Path | None) -> Config:
    """Read a TOML file (or the defaults when path is None) and validate every value."""
    if path is None:
        cfg = Config()
        cfg.validate()
        return cfg
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config: {exc.strerror}") from None
    return loads_config(text, str(p))


def loads_config(text: str, source: str = "<config>") -> Config:
    """A configuration from TOML text (a file's, or the one a run recorded); errors name `source`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    cfg = _build(Config, data, "", source, text)
    try:
        cfg.validate()
    except ConfigError as exc:
        key = str(exc).split(":", 1)[0]
        raise ConfigError(f"{_where(source, text, key)}: {exc}") from None
    return cfg


def with_overrides(cfg: Config, **sections: dict[str, Any]) -> Config:
    """Return a copy with some keys of some sections replaced (CLI options)."""
    changes: dict[str, Any] = {}
    for name, values in sections.items():
        if not values:
            continue
        changes[name] = dataclasses.replace(getattr(cfg, name), **values)
    out = dataclasses.replace(cfg, **changes)
    out.validate()
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def _docs(cls: Any) -> dict[str, str]:
    """Attribute docstrings (the string literal after a field) from the source."""
    import ast
    import inspect

    try:
        tree = ast.parse(inspect.getsource(cls))
    except (OSError, TypeError):  # pragma: no cover
        return {}
    out: dict[str, str] = {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    for a, b in zip(body, body[1:], strict=False):
        if (
            isinstance(a, ast.AnnAssign)
            and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr)
            and isinstance(b.value, ast.Constant)
            and isinstance(b.value.value, str)
        ):
            out[a.target.id] = " ".join(b.value.value.split())
    return out


def defaults_toml() -> str:
    """The default configuration as commented TOML (the shipped sample file)."""
    return dump_toml(Config(), "# Station configuration: every key with its default value.")


def dump_toml(cfg: Config, title: str = "# Station configuration.") -> str:
    """Every key of `cfg` as commented TOML; `loads_config(dump_toml(cfg)) == cfg`.

    A run records its configuration this way, so a resume (or an auditor) gets back
    exactly what the boards were calibrated with, readable and diffable.
    """
    lines = [title, ""]
    top_docs = _docs(Config)
    for f in dataclasses.fields(Config):
        value = getattr(cfg, f.name)
        if not dataclasses.is_dataclass(value):
            if f.name in top_docs:
                lines.append(f"# {top_docs[f.name]}")
            lines.append(f"{f.name} = {_toml_value(value)}")
    lines.append("")
    for f in dataclasses.fields(Config):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            _section_toml(lines, f.name, value)
    return "\n".join(lines) + "\n"


def _section_toml(lines: list[str], name: str, value: Any) -> None:
    docs = _docs(type(value))
    lines.append(f"[{name}]")
    nested = []
    for f in dataclasses.fields(value):
        v = getattr(value, f.name)
        if dataclasses.is_dataclass(v):
            nested.append((f.name, v))
            continue
        if f.name in docs:
            lines.append(f"# {docs[f.name]}")
        lines.append(f"{f.name} = {_toml_value(v)}")
    lines.append("")
    for sub, v in nested:
        _section_toml(lines, f"{name}.{sub}", v)
