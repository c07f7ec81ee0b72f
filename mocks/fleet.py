"""A fleet of simulated boards in one chamber: serial boards on ptys, CAN boards on a bus.

Every board shares one :class:`~mocks.chamber.SimClock` and one chamber
:class:`~mocks.chamber.Profile`, because that is what a real station faces:
boards see the same temperature history (each through its own thermal lag)
and their device clocks advance together. One I/O thread serves everything:
a selector over the pty masters and the CAN buses' sockets, and a tick every
``tick_s`` of real time on which every streaming board's due samples are made
in one numpy step (:class:`~mocks.physics.PhysicsBank`,
:func:`~mocks.board.form_blocks`, then framed for all UART boards and all
CAN boards at once), so the cost of a tick hardly grows with the number of
boards. No firmware is ever driven by two threads.

Links keep to their physical rate (:mod:`mocks.wire`): each UART carries
``baud`` / 10 bytes a second each way, each CAN bus ``can_bitrate`` bits, shared
by its boards and the station's frames. Each board's identity says what its
link carries at this speed (``max_rate``, SPEC §5.3): a fleet whose speed leaves
less than 1 Hz is refused, one that lowers ``max_rate`` says so
(:attr:`Fleet.notes`). ``can_buses`` spreads the CAN boards over several buses.

The fleet measures how far behind its schedule it runs (:meth:`Fleet.status`):
ticks that come late, samples made late, samples the boards had to skip because
the fleet fell too far behind. A station counts that as simulator lag, never as
a board fault.

Everything random (UIDs, truths, noise, fault points) derives from ``seed``
through numpy ``SeedSequence`` spawning, one child per board and purpose, so
board k is the same board whatever the number of other boards, and a fleet
restarted with the same seed and run directory is the same fleet with the
same NVM contents.

Board indices are global: serial boards first (0 … N-1), then CAN boards
(N … N+M-1). ``--faults`` indices and ``truth_overrides`` keys use them.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from selectors import EVENT_READ, EVENT_WRITE, DefaultSelector
from typing import Any, Literal, TypeVar

import numpy as np

from firmware_protocol.demo import DEMO_SECRET  # SPEC §6.1: used when IMUCAL_SECRET is unset
from firmware_protocol.fleet_contract import BoardLine
from firmware_protocol.messages import Scales
from firmware_protocol.services import STREAM_RATE_DEFAULT, STREAM_RATE_MAX, STREAM_RATE_MIN

from .board import Board, form_blocks
from .can_link import (
    DEFAULT_BITRATE,
    DEFAULT_CAN_CHANNEL,
    DEFAULT_CAN_PORT,
    DEFAULT_TX_QUEUE_FRAMES,
    CanBoardLink,
    CanBus,
    can_sample_frames,
)
from .chamber import AirSpec, ChamberModel, Profile, SimClock
from .chamber_servers import ServedChamber, serve_chamber
from .core import STALL_WINDOW_S, BlockPlan, BoardIdentity, BoardSpec
from .errors import ConfigError, FleetError
from .faults import FaultConfig, parse_faults
from .firmware import python_board
from .flash import Flash
from .physics import AirTrack, BoardPhysics, BoardTruth, PhysicsBank, SampleSource, draw_truth
from .replay import ReplaySource
from .serial_link import (
    DEFAULT_BAUD,
    DEFAULT_OUT_LIMIT,
    FAULT_WINDOW_S,
    SerialBoardLink,
    frame_sample_rows,
)
from .wire import (
    CAN_SAMPLE_BITS,
    UART_BITS_PER_BYTE,
    UART_SAMPLE_BYTES,
    can_max_rate,
    can_samples_per_s,
    uart_max_rate,
    uart_samples_per_s,
)

__all__ = [
    "DEMO_SECRET",
    "LATE_S",
    "BoardInfo",
    "BusInfo",
    "Fleet",
    "FleetConfig",
    "LagStats",
    "default_secret",
]

log = logging.getLogger(__name__)

_MIN_SECRET = 16
#: Real seconds beyond its tick after which a sample counts as made late (simulator lag).
LATE_S = 0.1
_T = TypeVar("_T")
Transport = Literal["serial", "can"]


def default_secret() -> bytes:
    """``IMUCAL_SECRET`` (hex) when set, else :data:`DEMO_SECRET`."""
    text = os.environ.get("IMUCAL_SECRET", "").strip()
    if not text:
        return DEMO_SECRET
    try:
        secret = bytes.fromhex(text)
    except ValueError as exc:
        raise ConfigError("IMUCAL_SECRET is not hex") from exc
    if len(secret) < _MIN_SECRET:
        raise ConfigError(f"IMUCAL_SECRET must be at least {_MIN_SECRET} bytes")
    return secret


@dataclass(frozen=True)
class FleetConfig:
    """Everything that makes a fleet; defaults give one healthy serial board at 120x."""

    n_serial: int = 1
    n_can: int = 0
    seed: int = 0
    faults: str | Sequence[FaultConfig] = ""
    """A ``--faults`` spec (global board indices) or one FaultConfig per board."""
    profile: Profile | str | Path | None = None
    """The chamber programme; None is :meth:`Profile.default`."""
    replay: str | Path | None = None
    """A recording every board replays instead of simulated physics (truth unknown)."""
    speed: float = 120.0
    clock: SimClock | None = None
    """Inject a clock (e.g. ``SimClock(manual=True)`` for tests); overrides ``speed``."""
    can_interface: str = "virtual"
    can_channel: str | None = None
    """None: python-can's IPv4 group for udp_multicast, ``imucal-fleet`` for virtual."""
    can_port: int = DEFAULT_CAN_PORT
    """udp_multicast: bus k uses port ``can_port + k``."""
    can_bitrate: int = DEFAULT_BITRATE
    """Bits per second of each simulated CAN bus (SPEC §4 default 500 kbit/s)."""
    can_buses: int = 1
    """The CAN boards are spread over this many buses, in blocks of consecutive boards."""
    baud: int = DEFAULT_BAUD
    """Every serial board's UART rate (8N1)."""
    first_node_id: int = 1
    """Node id of the first board on each bus."""
    rundir: str | Path | None = None
    """Where the stable pty links and the NVM images live; None: a temp dir removed at stop."""
    persist_nvm: bool = True
    secret: bytes = field(default_factory=default_secret)
    truth_overrides: Mapping[int, BoardTruth] = field(default_factory=dict)
    bump_rate_per_h: float = 0.0
    curved: bool = False
    tick_s: float = 0.02
    """Real seconds between two ticks (sample steps); services run when due, not per tick."""
    out_limit: int = DEFAULT_OUT_LIMIT
    """Bytes of a serial board's UART transmit buffer."""
    can_tx_queue_frames: int = DEFAULT_TX_QUEUE_FRAMES
    """Frames of a CAN board's transmit queue."""
    fault_window_s: tuple[float, float] = FAULT_WINDOW_S
    """Real seconds after start within which unplug faults fall."""
    stall_window_s: tuple[float, float] = STALL_WINDOW_S
    """Real seconds after start within which a stall fault begins."""
    hold_when_late: bool = False
    """When a tick comes more than LATE_S late, hold the simulated clock for that long
    (SimClock.hold): the chamber waits for an overloaded simulator, and no board misses
    samples for it; ``held_s`` in the status says how long. Not with sibling processes
    (``only``), which keep the supervisor's clock."""
    only: tuple[int, ...] | None = None
    """Build only these (global) board indices: the others run in sibling processes
    (mocks/procfleet.py). Identities, truths and faults are those of the whole fleet."""
    protocol: Literal["1.0", "1.1"] = "1.1"
    """The SPEC version the boards speak; "1.0" for compatibility tests and benchmarks."""
    chamber: AirSpec | None = None
    """A commanded chamber (mocks.chamber.ChamberModel) the boards sit in instead of the
    fixed profile; also implied by ``chamber_modbus`` / ``chamber_text``."""
    chamber_modbus: str | None = None
    """Serve that chamber over Modbus TCP on ``HOST:PORT`` (port 0: any free one)."""
    chamber_text: str | None = None
    """Serve it over SCPI text on ``HOST:PORT``."""
    hysteresis: bool | None = None
    """Boards get the hysteresis their seed draws (mocks/physics.py); None: in a commanded
    chamber only, so a fleet on the fixed profile gives the same boards as before."""

    @property
    def commanded(self) -> bool:
        """The boards follow a commanded chamber rather than the fixed profile."""
        return (self.chamber is not None or self.chamber_modbus is not None
                or self.chamber_text is not None)
    firmware: Literal["python", "c"] = "python"
    """Whose protocol side the boards run: the Python reference, or the C core
    (``mocks.cboard``: framing, UDS, NVM and estimator from firmware/ via ctypes)."""

    def __post_init__(self) -> None:
        if self.n_serial < 0 or self.n_can < 0:
            raise ConfigError("board counts must be >= 0")
        if not 1 <= self.can_buses <= max(1, self.n_can):
            raise ConfigError(f"can_buses {self.can_buses}: 1 .. the number of CAN boards "
                              f"({self.n_can})")
        per_bus = max(self.bus_sizes, default=0)
        if self.n_can and not 1 <= self.first_node_id <= 64 - per_bus:
            raise ConfigError(f"{per_bus} CAN nodes on a bus from id {self.first_node_id} "
                              "exceed 1..63 (use more can_buses)")
        if self.baud <= 0 or self.can_bitrate <= 0:
            raise ConfigError("baud and can_bitrate must be > 0")
        if self.out_limit < UART_SAMPLE_BYTES or self.can_tx_queue_frames < 3:
            raise ConfigError("out_limit must hold one sample (26 bytes), "
                              "can_tx_queue_frames one sample (3 frames)")
        self._check_speed()
        if len(self.secret) < _MIN_SECRET:
            raise ConfigError(f"secret must be at least {_MIN_SECRET} bytes")
        if not 0.001 <= self.tick_s <= 0.5:
            raise ConfigError("tick_s must be in 1 ms … 500 ms")
        if self.only is not None and any(not 0 <= i < self.n_boards for i in self.only):
            raise ConfigError(f"only={self.only}: board indices are 0..{self.n_boards - 1}")
        if self.commanded and self.replay is not None:
            raise ConfigError("a replay brings its own temperatures: no commanded chamber with it")
        if self.can_interface not in ("virtual", "udp_multicast"):
            raise ConfigError(f"can_interface {self.can_interface!r}: virtual or udp_multicast")

    @property
    def n_boards(self) -> int:
        return self.n_serial + self.n_can

    @property
    def resolved_can_channel(self) -> str:
        if self.can_channel is not None:
            return self.can_channel
        return DEFAULT_CAN_CHANNEL if self.can_interface == "udp_multicast" else "imucal-fleet"

    @property
    def effective_speed(self) -> float:
        """Simulated seconds per real second: the injected clock's, else ``speed``."""
        return self.clock.speed if self.clock is not None else self.speed

    @property
    def bus_sizes(self) -> list[int]:
        """CAN boards on each bus: consecutive blocks, the first ones one larger."""
        base, extra = divmod(self.n_can, self.can_buses)
        return [base + (k < extra) for k in range(self.can_buses)] if self.n_can else []

    def can_place(self, k: int) -> tuple[int, int]:
        """(bus, node id) of the k-th CAN board (0-based among the CAN boards)."""
        for bus, size in enumerate(self.bus_sizes):
            if k < size:
                return bus, self.first_node_id + k
            k -= size
        raise ConfigError(f"CAN board {k} beyond {self.n_can}")

    def bus_address(self, bus: int) -> tuple[str, int | None]:
        """(channel, port) of bus ``bus``: udp_multicast one port each, virtual one channel."""
        channel = self.resolved_can_channel
        if self.can_interface == "udp_multicast":
            return channel, self.can_port + bus
        return (channel if bus == 0 else f"{channel}-{bus}"), None

    def serial_max_rate(self) -> int:
        """SPEC §5.3 ``max_rate`` of a serial board: what its UART carries at this speed."""
        return uart_max_rate(self.baud, self.effective_speed)

    def can_max_rate(self, bus: int) -> int:
        """``max_rate`` of each board on CAN bus ``bus``: its equal share of the bus."""
        return can_max_rate(self.can_bitrate, self.effective_speed, self.bus_sizes[bus])

    def _check_speed(self) -> None:
        """Refuse a speed at which a link cannot carry even 1 Hz of board time."""
        speed = self.effective_speed
        if self.n_serial and self.serial_max_rate() < STREAM_RATE_MIN:
            fastest = uart_samples_per_s(self.baud) / STREAM_RATE_MIN
            raise ConfigError(
                f"speed x{speed:g} is too fast for {self.baud:,}-baud UARTs: a port carries "
                f"{uart_samples_per_s(self.baud):,.0f} samples/s ({UART_SAMPLE_BYTES} bytes, "
                f"{UART_BITS_PER_BYTE} bits a byte), "
                f"{uart_samples_per_s(self.baud) / speed:.2f} Hz of board time, below the "
                f"{STREAM_RATE_MIN} Hz minimum; use --speed {math.floor(fastest):d} or less, "
                "or a higher --baud")
        for bus, size in enumerate(self.bus_sizes):
            if self.can_max_rate(bus) >= STREAM_RATE_MIN:
                continue
            cap = can_samples_per_s(self.can_bitrate)
            need = math.ceil(self.n_can * speed * STREAM_RATE_MIN / cap)
            raise ConfigError(
                f"{size} CAN boards on one {self.can_bitrate:,} bit/s bus at x{speed:g}: "
                f"the bus carries {cap:,.0f} samples/s ({CAN_SAMPLE_BITS} bits each, SPEC §4), "
                f"{cap / size / speed:.2f} Hz of board time per board, below the "
                f"{STREAM_RATE_MIN} Hz minimum; use --can-buses {need} or more, a higher "
                f"--can-bitrate, or --speed {math.floor(cap / size / STREAM_RATE_MIN):d} or less")

    def notes(self) -> list[str]:
        """What the links impose at this speed, in words (stderr and ``--json``)."""
        speed = self.effective_speed
        out: list[str] = []
        if self.n_serial and self.serial_max_rate() < STREAM_RATE_MAX:
            rate = self.serial_max_rate()
            out.append(
                f"serial boards: a {self.baud:,}-baud UART carries "
                f"{uart_samples_per_s(self.baud):,.0f} samples/s, {rate} Hz of board time at "
                f"x{speed:g}: max_rate lowered to {rate} Hz"
                + (f", the default stream rate to {rate} Hz" if rate < STREAM_RATE_DEFAULT
                   else ""))
        for bus, size in enumerate(self.bus_sizes):
            rate = self.can_max_rate(bus)
            if rate >= STREAM_RATE_MAX:
                continue
            channel, port = self.bus_address(bus)
            where = f"{self.can_interface}:{channel}" + (f" port {port}" if port else "")
            out.append(
                f"CAN bus {bus} ({where}, {self.can_bitrate:,} bit/s): {size} board"
                f"{'s' if size != 1 else ''} share "
                f"{can_samples_per_s(self.can_bitrate):,.0f} samples/s, {rate} Hz of board "
                f"time each at x{speed:g}: max_rate lowered to {rate} Hz"
                + (f", the default stream rate to {rate} Hz" if rate < STREAM_RATE_DEFAULT
                   else ""))
        return out

    def buses(self) -> list[BusInfo]:
        """Every CAN bus of the fleet, for ``--json`` and a station's budget."""
        out = []
        first = self.n_serial
        for bus, size in enumerate(self.bus_sizes):
            channel, port = self.bus_address(bus)
            out.append(BusInfo(
                bus=bus, interface=self.can_interface, channel=channel, port=port,
                bitrate=self.can_bitrate, boards=tuple(range(first, first + size)),
                samples_per_s=can_samples_per_s(self.can_bitrate),
                max_rate=self.can_max_rate(bus)))
            first += size
        return out


@dataclass(frozen=True)
class BusInfo:
    """One simulated CAN bus: where it is, how fast, which boards share it."""

    bus: int
    interface: str
    channel: str
    port: int | None
    bitrate: int
    boards: tuple[int, ...]
    """Global board indices on this bus."""
    samples_per_s: float
    """Samples per real second the bus carries, all its boards together (405 bits each)."""
    max_rate: int
    """Each board's ``max_rate`` (Hz of board time): its equal share at the fleet's speed."""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["boards"] = list(self.boards)
        return d


@dataclass(frozen=True)
class BoardInfo:
    """How the station reaches one board, and (for tests) what the board really is."""

    index: int
    name: str
    transport: Transport
    uid: bytes
    serial: str
    url: str
    """Serial: the stable symlink path to open; CAN: ``INTERFACE:CHANNEL``."""
    pty: str | None = None
    interface: str | None = None
    channel: str | None = None
    port: int | None = None
    node_id: int | None = None
    truth: BoardTruth | None = None
    baud: int | None = None
    """Serial: the UART's rate (8N1)."""
    bus: int | None = None
    """CAN: which of the fleet's buses (``can_buses``)."""
    bitrate: int | None = None
    """CAN: the bus's bitrate."""
    max_rate: int | None = None
    """The identity's ``max_rate`` (SPEC §5.3): what this board's link carries at the
    fleet's speed, Hz of board time (CAN: the board's equal share of its bus)."""

    def line(self) -> BoardLine:
        """The board line of ``--json`` (firmware_protocol/fleet_contract.py)."""
        return BoardLine(
            index=self.index, name=self.name, transport=str(self.transport), url=self.url,
            uid=self.uid.hex(), serial=self.serial, pty=self.pty, interface=self.interface,
            channel=self.channel, port=self.port, node_id=self.node_id, baud=self.baud,
            bus=self.bus, bitrate=self.bitrate, max_rate=self.max_rate,
            truth=None if self.truth is None else self.truth.to_dict(),
        )

    def to_dict(self) -> dict[str, Any]:
        return self.line().to_dict()

    @classmethod
    def from_line(cls, b: BoardLine) -> BoardInfo:
        """The board a contract's board line describes (a ``--json`` fleet process's)."""
        if b.transport not in ("serial", "can"):
            raise FleetError(f"board line {b.index}: unknown transport {b.transport!r}")
        transport: Transport = "serial" if b.transport == "serial" else "can"
        return cls(
            index=b.index, name=b.name, transport=transport,
            uid=bytes.fromhex(b.uid), serial=b.serial, url=b.url, pty=b.pty,
            interface=b.interface, channel=b.channel, port=b.port, node_id=b.node_id,
            truth=None if b.truth is None else BoardTruth.from_dict(b.truth),
            baud=b.baud, bus=b.bus, bitrate=b.bitrate, max_rate=b.max_rate,
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BoardInfo:
        """The inverse of :meth:`to_dict`."""
        return cls.from_line(BoardLine.from_dict(d))

    def describe(self) -> str:
        """The human line of ``python -m mocks fleet``."""
        if self.transport == "serial":
            where = f"{self.url} ({self.pty})"
        else:
            port = f" port={self.port}" if self.port is not None else ""
            where = f"{self.interface}:{self.channel}{port} node={self.node_id}"
        return f"{self.name}  {where}  uid={self.uid.hex()}  serial={self.serial}"

    def describe_link(self) -> str:
        """The link's speed and what it carries, for the human output."""
        if self.transport == "serial":
            return f"{self.baud:,} baud, max_rate {self.max_rate} Hz" if self.baud else ""
        return (f"bus {self.bus}, {self.bitrate:,} bit/s, max_rate {self.max_rate} Hz"
                if self.bitrate else "")


def _hysteresis_on(cfg: FleetConfig) -> bool:
    return cfg.commanded if cfg.hysteresis is None else cfg.hysteresis


def _forced_hysteresis(truth: BoardTruth, faults: FaultConfig) -> BoardTruth:
    """``--faults INDEX:hysteresis=VALUE``: this board's hysteresis, whatever its seed drew."""
    return truth.with_hysteresis(faults.hysteresis) if faults.hysteresis > 0 else truth


def open_rundir(rundir: str | Path | None) -> tuple[Path, bool]:
    """The fleet's directory (pty links, NVM images) and whether the fleet owns it.

    None makes a fresh temporary one, which the fleet removes when it stops.
    """
    if rundir is None:
        return Path(tempfile.mkdtemp(prefix="imucal-fleet-")), True
    path = Path(rundir)
    path.mkdir(parents=True, exist_ok=True)
    return path, False


def board_maker(firmware: str) -> Callable[[BoardSpec], Board[Any]]:
    """How ``FleetConfig.firmware``'s boards are built from their spec; the C core is
    imported (and its library loaded) only when asked for."""
    if firmware == "python":
        return python_board
    if firmware == "c":
        from .cboard import c_board

        return c_board
    raise ConfigError(f"firmware must be 'python' or 'c', got {firmware!r}")


def write_manifest(rundir: Path, boards: Sequence[BoardInfo], sweep_end_s: float | None) -> None:
    """``<rundir>/fleet.json``: the board list, for a station started separately."""
    doc = {"pid": os.getpid(), "sweep_end_s": sweep_end_s,
           "boards": [b.to_dict() for b in boards]}
    tmp = rundir / ".fleet.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    os.replace(tmp, rundir / "fleet.json")


@dataclass
class _Board:
    info: BoardInfo
    firmware: Board[Any]
    link: SerialBoardLink | CanBoardLink


@dataclass
class LagStats:
    """How far behind its schedule the fleet ran; the I/O thread keeps it up to date.

    A tick is due every ``tick_s``; when the loop gets to it later, it is late by the
    difference (``lag_s`` is the latest, ``max_lag_s`` the worst). A sample is made late
    when it is made more than :data:`LATE_S` after the tick that should have made it
    (not counted on a manual clock, where simulated time jumps by design); a board
    skips samples when the fleet falls more than its backlog behind. Samples a link
    dropped in a late tick (the burst after a lag) are counted apart from a link that
    is simply too slow for the rate asked. None of these is the board's doing.
    """

    ticks: int = 0
    late_ticks: int = 0
    lag_s: float = 0.0
    max_lag_s: float = 0.0
    samples: int = 0
    late_samples: int = 0
    late_drops: int = 0
    tick_cpu_s: float = 0.0
    """Thread CPU seconds the I/O thread spent in its sample steps."""
    held_s: float = 0.0
    """Real seconds the simulated clock was held because the fleet ran late (hold_when_late)."""


class Fleet:
    """Start with :meth:`start` (or ``with Fleet(cfg) as fleet:``), stop with :meth:`stop`."""

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self.clock = config.clock if config.clock is not None else SimClock(config.speed)
        self._boards: list[_Board] = []
        self._buses: dict[int, CanBus] = {}
        self._bank: PhysicsBank | None = None
        self._selector: DefaultSelector | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._calls: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._own_rundir = False
        self.rundir: Path | None = None
        self.sweep_end_s: float | None = None
        """Simulated seconds at which the chamber programme (or the replay) ends."""
        self.loop_errors = 0
        self.lag = LagStats()
        self.notes: list[str] = config.notes()
        """What the links impose at this speed (lowered max_rate), in words."""
        self._started_at: float | None = None
        self._cpu0 = 0.0
        self._services: list[SerialBoardLink | CanBus] = []
        self._next_tick = -math.inf
        self.chamber: ChamberModel | None = None
        """The commanded chamber the boards sit in (None: the fixed profile)."""
        self.served: ServedChamber | None = None
        """Its servers, when asked for (FleetConfig.chamber_modbus / chamber_text)."""

    # -- lifecycle -------------------------------------------------------------

    def __enter__(self) -> Fleet:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def boards(self) -> list[BoardInfo]:
        return [b.info for b in self._boards]

    @property
    def buses(self) -> list[BusInfo]:
        """Every CAN bus of the whole fleet (also those of boards in sibling processes)."""
        return self.config.buses()

    def start(self, *, thread: bool = True) -> Fleet:
        """Build the boards and run them on the I/O thread; ``thread=False`` builds them
        only, for a caller that drives the fleet with :meth:`step` on a clock of its own."""
        if self._thread is not None or self._services:
            return self
        cfg = self.config
        try:
            self._build(cfg)
        except BaseException:  # a half-built fleet is torn down whatever stopped it; re-raised
            self._teardown()
            raise
        self._started_at = time.monotonic()
        self._cpu0 = time.process_time()
        self._services = [b.link for b in self._boards if isinstance(b.link, SerialBoardLink)]
        self._services += list(self._buses.values())
        if thread:
            self._thread = threading.Thread(target=self._run, name="mock-fleet-io",
                                            daemon=True)
            self._thread.start()
        return self

    def _build(self, cfg: FleetConfig) -> None:
        self.rundir, self._own_rundir = open_rundir(cfg.rundir)
        faults = (parse_faults(cfg.faults, cfg.n_boards) if isinstance(cfg.faults, str)
                  else list(cfg.faults))
        if len(faults) != cfg.n_boards:
            raise ConfigError(f"{len(faults)} fault configs for {cfg.n_boards} boards")
        profile = (cfg.profile if isinstance(cfg.profile, Profile)
                   else Profile.default() if cfg.profile is None
                   else Profile.from_file(cfg.profile))
        replay = ReplaySource(Path(cfg.replay)) if cfg.replay is not None else None
        self.sweep_end_s = replay.duration_s if replay is not None else profile.duration_s
        air = self._build_chamber(cfg) if cfg.commanded else profile
        self._selector = DefaultSelector()
        mine = range(cfg.n_boards) if cfg.only is None else sorted(set(cfg.only))
        for index in mine:
            if index >= cfg.n_serial:
                self._bus(cfg, cfg.can_place(index - cfg.n_serial)[0])
        now = time.monotonic()
        sim_t = self.clock.now()
        seeds = np.random.SeedSequence(cfg.seed).spawn(cfg.n_boards)
        for index in mine:
            board = self._make_board(cfg, index, seeds[index], faults[index], air, replay,
                                     now, sim_t)
            self._boards.append(board)
            board.link.start(now)
        self._boards = [self._refresh_info(b) for b in self._boards]
        self._bank = PhysicsBank([b.firmware.source for b in self._boards])
        if cfg.only is None:  # a part of a fleet: its supervisor writes the whole list
            self._write_manifest()

    def _build_chamber(self, cfg: FleetConfig) -> AirTrack:
        """The commanded chamber and its servers: the boards then follow its air, and the
        run has no programmed end (the station decides when it is done)."""
        if cfg.only is not None:
            raise ConfigError("a commanded chamber cannot be shared by a process-per-board fleet")
        self.chamber = ChamberModel(self.clock, cfg.chamber or AirSpec())
        self.sweep_end_s = None
        if cfg.chamber_modbus is not None or cfg.chamber_text is not None:
            self.served = serve_chamber(self.chamber, modbus=cfg.chamber_modbus,
                                        text=cfg.chamber_text, speed=cfg.effective_speed)
        return AirTrack(self.chamber)

    def chamber_urls(self) -> dict[str, str]:
        """Where the chamber is served (``modbus``, ``text``); empty when it is not."""
        return self.served.urls() if self.served is not None else {}

    def _bus(self, cfg: FleetConfig, bus: int) -> CanBus:
        host = self._buses.get(bus)
        if host is None:
            channel, port = cfg.bus_address(bus)
            host = CanBus(cfg.can_interface, channel, port, bitrate=cfg.can_bitrate, index=bus)
            self._buses[bus] = host
            fd = host.fileno()
            if fd is not None and self._selector is not None:
                self._selector.register(fd, EVENT_READ, host)
        return host

    def _make_board(
        self,
        cfg: FleetConfig,
        index: int,
        seed: np.random.SeedSequence,
        faults: FaultConfig,
        profile: Profile | AirTrack,
        replay: ReplaySource | None,
        now: float,
        sim_t: float,
    ) -> _Board:
        id_ss, truth_ss, phys_ss, fw_ss, link_ss = seed.spawn(5)
        is_serial = index < cfg.n_serial
        k = index if is_serial else index - cfg.n_serial
        name = f"serial{k}" if is_serial else f"can{k}"
        serial = f"IMU-S{k + 1:04d}" if is_serial else f"IMU-C{k + 1:04d}"
        bus, node_id = (None, 0) if is_serial else cfg.can_place(k)
        max_rate = cfg.serial_max_rate() if bus is None else cfg.can_max_rate(bus)
        identity = BoardIdentity.generate(np.random.default_rng(id_ss), serial, node_id,
                                          scales=Scales(), max_rate=max_rate)
        truth: BoardTruth | None
        source: SampleSource
        if replay is not None:
            truth, source = None, replay
        else:
            truth = cfg.truth_overrides.get(index)
            if truth is None:
                truth = draw_truth(np.random.default_rng(truth_ss), curved=cfg.curved,
                                   bump_rate_per_h=cfg.bump_rate_per_h,
                                   hysteresis=_hysteresis_on(cfg))
            truth = _forced_hysteresis(truth, faults)
            source = BoardPhysics(truth, profile, np.random.default_rng(phys_ss))
        assert self.rundir is not None
        flash = Flash(self.rundir / "nvm" / f"{identity.uid.hex()}.json"
                      if cfg.persist_nvm else None)
        spec = BoardSpec(identity, cfg.secret, source, faults, np.random.default_rng(fw_ss),
                         flash=flash, truth=truth, sim_t=sim_t, now=now,
                         stall_window_s=cfg.stall_window_s, protocol=cfg.protocol)
        fw = board_maker(cfg.firmware)(spec)
        link_rng = np.random.default_rng(link_ss)
        link: SerialBoardLink | CanBoardLink
        if bus is None:
            path = self.rundir / name
            link = SerialBoardLink(name, fw, path, faults, link_rng, selector=self._selector,
                                   baud=cfg.baud, out_limit=cfg.out_limit,
                                   fault_window_s=cfg.fault_window_s)
            info = BoardInfo(index=index, name=name, transport="serial", uid=identity.uid,
                             serial=serial, url=str(path), truth=truth, baud=cfg.baud,
                             max_rate=max_rate)
        else:
            host = self._buses[bus]
            link = CanBoardLink(name, fw, host, node_id, faults, link_rng,
                                fault_window_s=cfg.fault_window_s,
                                tx_queue_frames=cfg.can_tx_queue_frames)
            info = BoardInfo(index=index, name=name, transport="can", uid=identity.uid,
                             serial=serial, url=f"{host.interface}:{host.channel}",
                             interface=host.interface, channel=host.channel, port=host.port,
                             node_id=node_id, truth=truth, bus=bus, bitrate=host.bitrate,
                             max_rate=max_rate)
        return _Board(info, fw, link)

    def _refresh_info(self, b: _Board) -> _Board:
        if isinstance(b.link, SerialBoardLink):
            return _Board(replace(b.info, pty=b.link.pty_path), b.firmware, b.link)
        return b

    def _write_manifest(self) -> None:
        assert self.rundir is not None
        write_manifest(self.rundir, [b.info for b in self._boards], self.sweep_end_s)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the I/O thread, close every pty and the buses; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("fleet I/O thread did not stop within %.1f s", timeout)
            self._thread = None
        self._teardown()

    def _teardown(self) -> None:
        for b in self._boards:
            with contextlib.suppress(Exception):
                b.link.close()
        for host in self._buses.values():  # closed, but kept: their counters stay readable
            with contextlib.suppress(Exception):
                host.close()
        if self._selector is not None:
            self._selector.close()
            self._selector = None
        if self.served is not None:
            with contextlib.suppress(Exception):
                self.served.stop()
            self.served = None
        if self._own_rundir and self.rundir is not None:
            shutil.rmtree(self.rundir, ignore_errors=True)
            self._own_rundir = False

    # -- access for tests and tools ---------------------------------------------------

    def firmware(self, index: int) -> Board[Any]:
        """The board (its core is ``.core``, the spec it was built from ``.spec``).
        Read-only outside :meth:`call`: the I/O thread owns it."""
        return self._boards[index].firmware

    def link(self, index: int) -> SerialBoardLink | CanBoardLink:
        return self._boards[index].link

    def bus(self, bus: int) -> CanBus:
        """A CAN bus of this process (its wire accounting and counters, for tests)."""
        return self._buses[bus]

    def pty_path(self, index: int) -> str | None:
        """The board's current ``/dev/pts/N`` (changes after an unplug; None while unplugged)."""
        link = self._boards[index].link
        return link.pty_path if isinstance(link, SerialBoardLink) else None

    def call(self, fn: Callable[[], _T], timeout: float = 2.0) -> _T:
        """Run ``fn`` on the I/O thread (between ticks) and return its result.

        The one safe way to change a running board (faults, flash, unplug) or
        to read several of its counters consistently.
        """
        if self._thread is None or not self._thread.is_alive():
            return fn()
        done = threading.Event()
        box: list[Any] = []

        def run() -> None:
            try:
                box.append((True, fn()))
            except BaseException as exc:  # handed back to the caller
                box.append((False, exc))
            finally:
                done.set()

        self._calls.put(run)
        if not done.wait(timeout):
            raise FleetError(f"fleet I/O thread did not run the call within {timeout} s")
        ok, value = box[0]
        if not ok:
            raise value
        return value  # type: ignore[no-any-return]

    def set_faults(self, index: int, faults: FaultConfig) -> None:
        """Replace one board's faults (link and firmware) at run time."""
        b = self._boards[index]

        def apply() -> None:
            b.firmware.faults = faults
            b.link.set_faults(faults)

        self.call(apply)

    def unplug(self, index: int, duration_s: float) -> None:
        """Unplug one board now for ``duration_s`` real seconds."""
        link = self._boards[index].link
        self.call(lambda: link.unplug(time.monotonic(), duration_s))

    def status(self) -> dict[str, Any]:
        """The fleet's schedule and load so far (the ``--json`` status line's fields)."""
        lag = self.lag
        now = time.monotonic()
        fws = [b.firmware for b in self._boards]
        return {
            "t_s": round(now - self._started_at, 3) if self._started_at is not None else 0.0,
            "sim_t_s": round(self.clock.now(), 3),
            "speed": self.config.effective_speed,
            "boards": len(self._boards),
            "streaming": sum(fw.streaming for fw in fws),
            "samples": lag.samples,
            "lag_s": round(lag.lag_s, 4),
            "max_lag_s": round(lag.max_lag_s, 4),
            "ticks": lag.ticks,
            "late_ticks": lag.late_ticks,
            "late_samples": lag.late_samples,
            "skipped_samples": sum(fw.counters.backlog_dropped for fw in fws),
            "late_drops": lag.late_drops,
            "link_drops": sum(b.link.stats.samples_dropped for b in self._boards),
            "cpu_s": round(time.process_time() - self._cpu0, 3),
            "tick_cpu_s": round(lag.tick_cpu_s, 3),
            "held_s": round(lag.held_s, 3),
            "loop_errors": self.loop_errors,
            "buses": [{"bus": k, "bitrate": bus.bitrate, "board_bits": bus.stats.board_bits,
                       "host_bits": bus.stats.host_bits, "busy_s": round(bus.wire.busy_s, 4)}
                      for k, bus in sorted(self._buses.items())],
        }

    # -- the I/O thread -----------------------------------------------------------

    def step(self, now: float) -> None:
        """One turn of the I/O loop at real time ``now``, for a fleet started with
        ``thread=False``: what the pty and bus sockets hold, the tick if one is due
        (every ``tick_s`` from the first step, late if ``now`` is past it), and every
        link that is due. Lets a test run the wires and the schedule on its own clock."""
        if self._thread is not None:
            raise FleetError("step() is for a fleet started with thread=False")
        if self._next_tick == -math.inf:
            self._next_tick = now
        self._turn(now, 0.0)

    def _run(self) -> None:
        self._next_tick = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = max(0.0, self._next_tick - now)
            for svc in self._services:
                due = svc.next_due()
                if due is not None and due - now < timeout:
                    timeout = max(0.0, due - now)
            self._turn(None, timeout)

    def _turn(self, at: float | None, timeout: float) -> None:
        sel = self._selector
        assert sel is not None
        try:
            events = sel.select(timeout)
        except (OSError, ValueError):  # a pty closed under us (unplug); retry
            events = []
        now = time.monotonic() if at is None else at
        if self.config.hold_when_late and self.config.only is None and now - self._next_tick > LATE_S:
            held = now - self._next_tick
            self.clock.hold(held)
            self.lag.held_s += held
        sim_t = self.clock.now()
        for key, mask in events:
            obj = key.data
            if mask & EVENT_READ:
                self._guard(obj.on_readable, now, sim_t)
            if mask & EVENT_WRITE:
                self._guard(obj.on_writable, now)
        while True:
            try:
                call = self._calls.get_nowait()
            except queue.Empty:
                break
            call()
        tick_due = now >= self._next_tick
        if tick_due:
            self._note_tick(now - self._next_tick)
            self._guard(self._stream_tick, now, sim_t)
        for svc in self._services:
            due = svc.next_due()
            if tick_due or (due is not None and due <= now):
                self._guard(svc.service, now, sim_t)
        if tick_due:
            self._next_tick = max(self._next_tick + self.config.tick_s, now)

    def _note_tick(self, late: float) -> None:
        lag = self.lag
        lag.ticks += 1
        lag.lag_s = late
        if late > lag.max_lag_s:
            lag.max_lag_s = late
        if late > LATE_S:
            lag.late_ticks += 1

    def _stream_tick(self, now: float, sim_t: float) -> None:
        """Every board's due samples, made, framed and queued in one step."""
        c0 = time.thread_time()
        boards = self._boards
        plans: list[BlockPlan] = []
        which: list[int] = []
        for i, b in enumerate(boards):
            plan = b.firmware.plan_block(sim_t, now)
            if plan is not None:
                plans.append(plan)
                which.append(i)
        if plans:
            self._stream_blocks(now, sim_t, plans, which)
        self.lag.tick_cpu_s += time.thread_time() - c0

    def _stream_blocks(self, now: float, sim_t: float, plans: list[BlockPlan],
                       which: list[int]) -> None:
        assert self._bank is not None
        boards = self._boards
        bank = self._bank.samples(which, [p.t0 for p in plans], [p.dt for p in plans],
                                  [p.n for p in plans])
        starts = bank.starts
        rows = form_blocks([boards[i].firmware for i in which], plans, bank.block, starts)
        lag = self.lag
        lag.samples += int(starts[-1])
        late = lag.lag_s > LATE_S
        due = now - lag.lag_s  # when this tick should have run
        speed = self.config.effective_speed
        count_late = not self.clock.manual
        serial_parts: list[tuple[SerialBoardLink, int, int]] = []
        can_parts: list[tuple[CanBoardLink, int, int]] = []
        for j, i in enumerate(which):
            a, b = int(starts[j]), int(starts[j + 1])
            link = boards[i].link
            dropped_before = link.stats.samples_dropped
            keep = link.accept_samples(rows[a:b], now, due)
            if late:
                lag.late_drops += link.stats.samples_dropped - dropped_before
            if count_late:
                # samples taken more than a tick and LATE_S ago, in simulated seconds
                edge = sim_t - (self.config.tick_s + LATE_S) * speed
                p = plans[j]
                if p.t0 < edge:
                    lag.late_samples += min(p.n, math.floor((edge - p.t0) / p.dt) + 1)
            if keep:
                if isinstance(link, SerialBoardLink):
                    serial_parts.append((link, a, a + keep))
                else:
                    can_parts.append((link, a, a + keep))
        for parts, framer in ((serial_parts, frame_sample_rows), (can_parts, can_sample_frames)):
            if not parts:
                continue
            sel = np.concatenate([np.arange(a, e) for _, a, e in parts])
            frames = framer(rows[sel])
            pos = 0
            for link, a, e in parts:
                link.send_sample_frames(frames[pos:pos + e - a], now,  # type: ignore[attr-defined]
                                        due)
                pos += e - a

    def _guard(self, fn: Callable[..., None], *args: float) -> None:
        """Run one board's step; a bug in one board must not stop the others.

        The error is logged and counted (``loop_errors``) and the fleet goes on;
        a test that expects a clean run asserts ``loop_errors == 0``.
        """
        try:
            fn(*args)
        except Exception:  # one board's I/O bug must not stop the others; counted and logged
            self.loop_errors += 1
            log.exception("fleet I/O error in %r", fn)
