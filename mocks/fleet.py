"""A fleet of simulated boards in one chamber: serial boards on ptys, CAN boards on a bus.

Every board shares one :class:`~mocks.chamber.SimClock` and one chamber
:class:`~mocks.chamber.Profile`, because that is what a real station faces:
boards see the same temperature history (each through its own thermal lag)
and their device clocks advance together. One I/O thread serves all serial
boards (a selector over the pty masters) and ticks every board's firmware
every ``tick_s`` of real time; CAN requests arrive through the bus's notifier
and ISO-TP stacks and are handed to the firmware on the same thread, so no
firmware is ever driven by two threads.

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
import os
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from selectors import EVENT_READ, EVENT_WRITE, DefaultSelector
from typing import Any, Literal, TypeVar

import numpy as np

from firmware_protocol.demo import DEMO_SECRET  # SPEC §6.1: used when IMUCAL_SECRET is unset
from firmware_protocol.messages import Scales

from .can_link import DEFAULT_CAN_CHANNEL, DEFAULT_CAN_PORT, CanBoardLink, CanBusHost
from .chamber import Profile, SimClock
from .errors import ConfigError, FleetError
from .faults import FaultConfig, parse_faults
from .firmware import STALL_WINDOW_S, BoardFirmware, BoardIdentity
from .flash import Flash
from .physics import BoardPhysics, BoardTruth, SampleSource, draw_truth
from .replay import ReplaySource
from .serial_link import DEFAULT_OUT_LIMIT, FAULT_WINDOW_S, SerialBoardLink

__all__ = [
    "DEMO_SECRET",
    "BoardInfo",
    "Fleet",
    "FleetConfig",
    "default_secret",
]

log = logging.getLogger(__name__)

_MIN_SECRET = 16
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
    first_node_id: int = 1
    rundir: str | Path | None = None
    """Where the stable pty links and the NVM images live; None: a temp dir removed at stop."""
    persist_nvm: bool = True
    secret: bytes = field(default_factory=default_secret)
    truth_overrides: Mapping[int, BoardTruth] = field(default_factory=dict)
    bump_rate_per_h: float = 0.0
    curved: bool = False
    tick_s: float = 0.01
    out_limit: int = DEFAULT_OUT_LIMIT
    fault_window_s: tuple[float, float] = FAULT_WINDOW_S
    """Real seconds after start within which unplug faults fall."""
    stall_window_s: tuple[float, float] = STALL_WINDOW_S
    """Real seconds after start within which a stall fault begins."""
    only: tuple[int, ...] | None = None
    """Build only these (global) board indices: the others run in sibling processes
    (mocks/procfleet.py). Identities, truths and faults are those of the whole fleet."""
    protocol: Literal["1.0", "1.1"] = "1.1"
    """The SPEC version the boards speak; "1.0" for compatibility tests and benchmarks."""

    def __post_init__(self) -> None:
        if self.n_serial < 0 or self.n_can < 0:
            raise ConfigError("board counts must be >= 0")
        if self.n_can and not 1 <= self.first_node_id <= 64 - self.n_can:
            raise ConfigError(f"{self.n_can} CAN nodes from id {self.first_node_id} exceed 1..63")
        if len(self.secret) < _MIN_SECRET:
            raise ConfigError(f"secret must be at least {_MIN_SECRET} bytes")
        if not 0.001 <= self.tick_s <= 0.5:
            raise ConfigError("tick_s must be in 1 ms … 500 ms")
        if self.only is not None and any(not 0 <= i < self.n_boards for i in self.only):
            raise ConfigError(f"only={self.only}: board indices are 0..{self.n_boards - 1}")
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

    def to_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "name": self.name,
            "transport": self.transport,
            "url": self.url,
            "pty": self.pty,
            "interface": self.interface,
            "channel": self.channel,
            "port": self.port,
            "node_id": self.node_id,
            "uid": self.uid.hex(),
            "serial": self.serial,
            "truth": None if self.truth is None else self.truth.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BoardInfo:
        """The inverse of :meth:`to_dict` (a board line of a ``--json`` fleet process)."""
        return cls(
            index=int(d["index"]), name=str(d["name"]), transport=d["transport"],
            uid=bytes.fromhex(d["uid"]), serial=str(d["serial"]), url=str(d["url"]),
            pty=d.get("pty"), interface=d.get("interface"), channel=d.get("channel"),
            port=d.get("port"), node_id=d.get("node_id"),
            truth=None if d.get("truth") is None else BoardTruth.from_dict(d["truth"]),
        )

    def describe(self) -> str:
        """The human line of ``python -m mocks fleet``."""
        if self.transport == "serial":
            where = f"{self.url} ({self.pty})"
        else:
            port = f" port={self.port}" if self.port is not None else ""
            where = f"{self.interface}:{self.channel}{port} node={self.node_id}"
        return f"{self.name}  {where}  uid={self.uid.hex()}  serial={self.serial}"


def open_rundir(rundir: str | Path | None) -> tuple[Path, bool]:
    """The fleet's directory (pty links, NVM images) and whether the fleet owns it.

    None makes a fresh temporary one, which the fleet removes when it stops.
    """
    if rundir is None:
        return Path(tempfile.mkdtemp(prefix="imucal-fleet-")), True
    path = Path(rundir)
    path.mkdir(parents=True, exist_ok=True)
    return path, False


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
    firmware: BoardFirmware
    link: SerialBoardLink | CanBoardLink


class Fleet:
    """Start with :meth:`start` (or ``with Fleet(cfg) as fleet:``), stop with :meth:`stop`."""

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self.clock = config.clock if config.clock is not None else SimClock(config.speed)
        self._boards: list[_Board] = []
        self._can_host: CanBusHost | None = None
        self._selector: DefaultSelector | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._calls: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._own_rundir = False
        self.rundir: Path | None = None
        self.sweep_end_s: float | None = None
        """Simulated seconds at which the chamber programme (or the replay) ends."""
        self.loop_errors = 0

    # -- lifecycle -------------------------------------------------------------

    def __enter__(self) -> Fleet:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def boards(self) -> list[BoardInfo]:
        return [b.info for b in self._boards]

    def start(self) -> Fleet:
        if self._thread is not None:
            return self
        cfg = self.config
        try:
            self._build(cfg)
        except BaseException:
            self._teardown()
            raise
        self._thread = threading.Thread(target=self._run, name="mock-fleet-io", daemon=True)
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
        self._selector = DefaultSelector()
        mine = range(cfg.n_boards) if cfg.only is None else sorted(set(cfg.only))
        if any(i >= cfg.n_serial for i in mine):
            self._can_host = CanBusHost(cfg.can_interface, cfg.resolved_can_channel,
                                        cfg.can_port)
        now = time.monotonic()
        sim_t = self.clock.now()
        seeds = np.random.SeedSequence(cfg.seed).spawn(cfg.n_boards)
        for index in mine:
            board = self._make_board(cfg, index, seeds[index], faults[index], profile, replay,
                                     now, sim_t)
            self._boards.append(board)
            board.link.start(now)
        self._boards = [self._refresh_info(b) for b in self._boards]
        if cfg.only is None:  # a part of a fleet: its supervisor writes the whole list
            self._write_manifest()

    def _make_board(
        self,
        cfg: FleetConfig,
        index: int,
        seed: np.random.SeedSequence,
        faults: FaultConfig,
        profile: Profile,
        replay: ReplaySource | None,
        now: float,
        sim_t: float,
    ) -> _Board:
        id_ss, truth_ss, phys_ss, fw_ss, link_ss = seed.spawn(5)
        is_serial = index < cfg.n_serial
        k = index if is_serial else index - cfg.n_serial
        name = f"serial{k}" if is_serial else f"can{k}"
        serial = f"IMU-S{k + 1:04d}" if is_serial else f"IMU-C{k + 1:04d}"
        node_id = 0 if is_serial else cfg.first_node_id + k
        identity = BoardIdentity.generate(np.random.default_rng(id_ss), serial, node_id,
                                          scales=Scales())
        truth: BoardTruth | None
        source: SampleSource
        if replay is not None:
            truth, source = None, replay
        else:
            truth = cfg.truth_overrides.get(index)
            if truth is None:
                truth = draw_truth(np.random.default_rng(truth_ss), curved=cfg.curved,
                                   bump_rate_per_h=cfg.bump_rate_per_h)
            source = BoardPhysics(truth, profile, np.random.default_rng(phys_ss))
        assert self.rundir is not None
        flash = Flash(self.rundir / "nvm" / f"{identity.uid.hex()}.json"
                      if cfg.persist_nvm else None)
        fw = BoardFirmware(identity, cfg.secret, source, faults, np.random.default_rng(fw_ss),
                           flash=flash, truth=truth, sim_t=sim_t, now=now,
                           stall_window_s=cfg.stall_window_s, protocol=cfg.protocol)
        link_rng = np.random.default_rng(link_ss)
        link: SerialBoardLink | CanBoardLink
        if is_serial:
            path = self.rundir / name
            link = SerialBoardLink(name, fw, path, faults, link_rng, selector=self._selector,
                                   out_limit=cfg.out_limit, fault_window_s=cfg.fault_window_s)
            info = BoardInfo(index=index, name=name, transport="serial", uid=identity.uid,
                             serial=serial, url=str(path), truth=truth)
        else:
            host = self._can_host
            assert host is not None
            link = CanBoardLink(name, fw, host, node_id, faults, link_rng,
                                fault_window_s=cfg.fault_window_s)
            info = BoardInfo(index=index, name=name, transport="can", uid=identity.uid,
                             serial=serial, url=f"{host.interface}:{host.channel}",
                             interface=host.interface, channel=host.channel, port=host.port,
                             node_id=node_id, truth=truth)
        return _Board(info, fw, link)

    def _refresh_info(self, b: _Board) -> _Board:
        if isinstance(b.link, SerialBoardLink):
            return _Board(replace(b.info, pty=b.link.pty_path), b.firmware, b.link)
        return b

    def _write_manifest(self) -> None:
        assert self.rundir is not None
        write_manifest(self.rundir, [b.info for b in self._boards], self.sweep_end_s)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the I/O thread, close every pty and the bus; idempotent."""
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
        if self._can_host is not None:
            self._can_host.close()
            self._can_host = None
        if self._selector is not None:
            self._selector.close()
            self._selector = None
        if self._own_rundir and self.rundir is not None:
            shutil.rmtree(self.rundir, ignore_errors=True)
            self._own_rundir = False

    # -- access for tests and tools ---------------------------------------------------

    def firmware(self, index: int) -> BoardFirmware:
        """The board's firmware object. Read-only outside :meth:`call`: the I/O thread owns it."""
        return self._boards[index].firmware

    def link(self, index: int) -> SerialBoardLink | CanBoardLink:
        return self._boards[index].link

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

    # -- the I/O thread -----------------------------------------------------------

    def _run(self) -> None:
        sel = self._selector
        assert sel is not None
        tick = self.config.tick_s
        next_tick = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = max(0.0, next_tick - now)
            for b in self._boards:
                due = b.link.next_due()
                if due is not None:
                    timeout = min(timeout, max(0.0, due - now))
            try:
                events = sel.select(timeout)
            except (OSError, ValueError):  # a pty closed under us (unplug); retry
                events = []
            now = time.monotonic()
            sim_t = self.clock.now()
            for key, mask in events:
                link = key.data
                if mask & EVENT_READ:
                    self._guard(link.on_readable, now, sim_t)
                if mask & EVENT_WRITE:
                    self._guard(link.on_writable)
            while True:
                try:
                    call = self._calls.get_nowait()
                except queue.Empty:
                    break
                call()
            tick_due = now >= next_tick
            for b in self._boards:
                due = b.link.next_due()
                if tick_due or (due is not None and due <= now):
                    self._guard(b.link.tick, now, sim_t)
            if tick_due:
                next_tick = max(next_tick + tick, now)

    def _guard(self, fn: Callable[..., None], *args: float) -> None:
        """Run one board's step; a bug in one board must not stop the others.

        The error is logged and counted (``loop_errors``) and the fleet goes on;
        a test that expects a clean run asserts ``loop_errors == 0``.
        """
        try:
            fn(*args)
        except Exception:
            self.loop_errors += 1
            log.exception("fleet I/O error in %r", fn)
