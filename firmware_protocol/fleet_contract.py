"""The contract between the station and the simulated fleet (``python -m mocks fleet``).

Both sides import this module and nothing of each other: the station renders a
:class:`FleetSpec` into the fleet's command line and reads its stdout with
:func:`parse_line`; the fleet prints its lines with the same dataclasses' ``to_line``
and reads its stdin commands with :func:`parse_command`. A field added here is added
for both sides at once, and the round trip (spec -> argv -> the fleet's parser -> spec,
line -> parse -> line) is tested (tests/mocks/test_fleet_contract.py).

The stdout of a ``--json`` fleet, in order::

    {"v": 1, "index": 0, "transport": "serial", ...}       BoardLine, one per board
    {"v": 1, "sweep_end_s": 5250.0, "speed": 120.0, ...}   FleetLine
    ready                                                  READY (the bare word in both modes)
    {"v": 1, "status": {...}}                              StatusLine, every --status-interval
    {"v": 1, "speed": 40.0, "sim_t_s": 812.5}              SpeedAnswer, to a ``speed X`` command
    {"v": 1, "error": "..."}                               ErrorLine, to a bad command
    {"v": 1, "summary": {...}}                             StatusLine (final), when it stops

A line without ``v`` is version 1 (the fleet before this contract). A line of a newer
major version is refused (:class:`~firmware_protocol.errors.FleetContractError`), not
misread.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

from firmware_protocol.errors import FleetContractError

__all__ = [
    "CONTRACT_VERSION",
    "FIRST_NODE",
    "READY",
    "STATUS_INTERVAL_S",
    "BoardLine",
    "ErrorLine",
    "FleetLine",
    "FleetSpec",
    "Line",
    "SpeedAnswer",
    "SpeedCommand",
    "StatusLine",
    "parse_command",
    "parse_line",
]

CONTRACT_VERSION = 1
"""The version every line carries as ``v``."""
READY = "ready"
"""The line after the announcements: the fleet's boards are up."""
STATUS_INTERVAL_S = 1.0
"""Seconds between two status lines of a ``--json`` fleet unless ``--status-interval`` says."""
FIRST_NODE = 1
"""The CAN node id of the fleet's first CAN board unless ``--first-node`` says."""


def _number(value: float) -> str:
    """A float as the command line carries it: short where that is exact (``55``), else
    every digit (an epoch on the monotonic clock must reach a child exactly)."""
    short = f"{value:g}"
    return short if float(short) == value else repr(float(value))


@dataclass(frozen=True)
class FleetSpec:
    """What fleet to start: renders the command line of ``python -m mocks fleet``.

    None (or the empty string) leaves an option to the fleet's own default.
    """

    serial: int = 0
    can: int = 0
    seed: int = 0
    speed: float | None = None
    can_interface: str | None = None
    can_channel: str | None = None
    can_port: int | None = None
    can_buses: int | None = None
    can_bitrate: int | None = None
    baud: int | None = None
    json: bool = True
    exit_on_stdin_eof: bool = True
    """Stop when stdin closes: a parent that dies takes its fleet with it."""
    hold_when_late: bool = False
    process_per_board: bool = False
    faults: str = ""
    profile: str | None = None
    replay: str | None = None
    rundir: str | None = None
    protocol: str | None = None
    start_speed: float | None = None
    """Run the clock at this speed until a :class:`SpeedCommand`."""
    firmware: str | None = None
    qemu: int = 0
    chamber_modbus: str | None = None
    chamber_text: str | None = None
    first_node: int = FIRST_NODE
    status_interval: float = STATUS_INTERVAL_S
    verbose: bool = False
    only: int | None = None
    """A child of a process-per-board fleet (mocks/procfleet.py): build only this board."""
    epoch: float | None = None
    """... on the supervisor's clock, started at this ``time.monotonic()``."""

    def argv(self) -> list[str]:
        """The arguments after ``python -m mocks``."""
        out = ["fleet", "--serial", str(self.serial), "--can", str(self.can), "--seed", str(self.seed)]
        for flag, value in (("--speed", self.speed), ("--start-speed", self.start_speed),
                            ("--epoch", self.epoch)):
            if value is not None:
                out += [flag, _number(value)]
        if self.first_node != FIRST_NODE:
            out += ["--first-node", str(self.first_node)]
        if self.status_interval != STATUS_INTERVAL_S:
            out += ["--status-interval", _number(self.status_interval)]
        for flag, text in (
            ("--can-interface", self.can_interface), ("--can-channel", self.can_channel),
            ("--can-port", self.can_port), ("--can-buses", self.can_buses),
            ("--can-bitrate", self.can_bitrate), ("--baud", self.baud), ("--faults", self.faults),
            ("--profile", self.profile), ("--replay", self.replay), ("--rundir", self.rundir),
            ("--protocol", self.protocol), ("--firmware", self.firmware),
            ("--qemu", self.qemu or None), ("--chamber-modbus", self.chamber_modbus),
            ("--chamber-text", self.chamber_text), ("--only", self.only),
        ):
            if text is not None and text != "":
                out += [flag, str(text)]
        for flag, on in (("--json", self.json), ("--exit-on-stdin-eof", self.exit_on_stdin_eof),
                         ("--hold-when-late", self.hold_when_late),
                         ("--process-per-board", self.process_per_board),
                         ("--verbose", self.verbose)):
            if on:
                out.append(flag)
        return out

    def command(self, python: str = sys.executable) -> list[str]:
        """The whole command line, run by ``python``."""
        return [python, "-m", "mocks", *self.argv()]

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> FleetSpec:
        """The spec of parsed options (the fleet's ``vars(argparse.Namespace)``): the inverse
        of :meth:`argv` for every option it gives."""
        names = {f.name for f in fields(cls)}
        values = {k: v for k, v in options.items() if k in names}
        for key in ("profile", "replay", "rundir"):  # argparse gives paths
            if values.get(key) is not None:
                values[key] = str(values[key])
        values["faults"] = values.get("faults") or ""
        values["qemu"] = int(values.get("qemu") or 0)
        return cls(**values)


def _versioned(obj: Mapping[str, Any]) -> int:
    v = obj.get("v", 1)
    if not isinstance(v, int) or v > CONTRACT_VERSION:
        raise FleetContractError(f"fleet line of contract version {v!r}; this side speaks "
                                 f"{CONTRACT_VERSION}")
    return v


def _dumps(doc: Mapping[str, Any]) -> str:
    return json.dumps({"v": CONTRACT_VERSION, **doc})


@dataclass(frozen=True)
class BoardLine:
    """How the station reaches one board, and (simulated boards) the board's truth."""

    index: int
    name: str
    transport: str
    """``serial`` or ``can``."""
    url: str
    """Serial: the stable symlink path to open; CAN: ``INTERFACE:CHANNEL``."""
    uid: str
    """The board's UID, hex."""
    serial: str
    pty: str | None = None
    interface: str | None = None
    channel: str | None = None
    port: int | None = None
    node_id: int | None = None
    baud: int | None = None
    bus: int | None = None
    bitrate: int | None = None
    max_rate: int | None = None
    """The identity's ``max_rate`` (SPEC §5.3) at the fleet's speed, Hz of board time."""
    truth: dict[str, Any] | None = None
    v: int = CONTRACT_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def to_line(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BoardLine:
        def opt_int(key: str) -> int | None:
            return None if d.get(key) is None else int(d[key])

        return cls(
            index=int(d["index"]), name=str(d["name"]), transport=str(d["transport"]),
            url=str(d["url"]), uid=str(d["uid"]), serial=str(d["serial"]), pty=d.get("pty"),
            interface=d.get("interface"),
            channel=None if d.get("channel") is None else str(d["channel"]),
            port=opt_int("port"), node_id=opt_int("node_id"), baud=opt_int("baud"),
            bus=opt_int("bus"), bitrate=opt_int("bitrate"), max_rate=opt_int("max_rate"),
            truth=d.get("truth"), v=_versioned(d),
        )


@dataclass(frozen=True)
class FleetLine:
    """The fleet's own line: its programme, its links and what they impose."""

    sweep_end_s: float | None
    """Simulated seconds at which the programme or the replay ends; None in a commanded
    chamber (no end)."""
    speed: float
    rundir: str | None = None
    baud: int | None = None
    can_bitrate: int | None = None
    can_buses: tuple[dict[str, Any], ...] = ()
    """One object per bus (``bus``, ``port``, ``boards``, ``max_rate``, ...)."""
    notes: tuple[str, ...] = ()
    demo_secret: str | None = None
    chamber: dict[str, str] = field(default_factory=dict)
    """Where the fleet serves its chamber (``modbus``, ``text``), when asked to."""
    v: int = CONTRACT_VERSION

    def to_line(self) -> str:
        doc: dict[str, Any] = {
            "sweep_end_s": self.sweep_end_s, "speed": self.speed, "rundir": self.rundir,
            "baud": self.baud, "can_bitrate": self.can_bitrate, "can_buses": list(self.can_buses),
            "notes": list(self.notes), "demo_secret": self.demo_secret,
        }
        if self.chamber:
            doc["chamber"] = dict(self.chamber)
        return _dumps(doc)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FleetLine:
        sweep = d.get("sweep_end_s")
        chamber = d.get("chamber")
        return cls(
            sweep_end_s=None if sweep is None else float(sweep), speed=float(d.get("speed") or 0.0),
            rundir=d.get("rundir"), baud=d.get("baud"), can_bitrate=d.get("can_bitrate"),
            can_buses=tuple(d.get("can_buses") or ()), notes=tuple(d.get("notes") or ()),
            demo_secret=d.get("demo_secret"),
            chamber={str(k): str(v) for k, v in chamber.items()} if isinstance(chamber, dict) else {},
            v=_versioned(d),
        )


@dataclass(frozen=True)
class StatusLine:
    """One status line of the fleet: how far behind its schedule it runs (simulator lag).

    ``lag_s`` is how late its latest tick came, ``max_lag_s`` the worst so far; samples
    it made late or had to skip because it fell behind, and samples its links dropped
    in such a late stretch, are the simulator's doing, not the boards'.
    """

    t_s: float
    sim_t_s: float
    lag_s: float
    max_lag_s: float
    late_ticks: int
    samples: int
    late_samples: int
    skipped_samples: int
    late_drops: int
    cpu_s: float
    held_s: float
    """Real seconds the fleet held its simulated clock because it ran late."""
    final: bool
    """True for the summary the fleet prints when it stops."""
    raw: dict[str, Any] = field(default_factory=dict, compare=False)
    """Every figure of the line (buses, ticks, ...), the named ones included."""
    v: int = CONTRACT_VERSION

    def to_line(self) -> str:
        return _dumps({"summary" if self.final else "status": dict(self.raw)})

    @classmethod
    def of(cls, doc: Mapping[str, Any], final: bool = False) -> StatusLine:
        """The line of a status document (``lag_s`` and ``max_lag_s`` are required)."""
        return cls(
            t_s=float(doc.get("t_s", 0.0)), sim_t_s=float(doc.get("sim_t_s", 0.0)),
            lag_s=float(doc["lag_s"]), max_lag_s=float(doc["max_lag_s"]),
            late_ticks=int(doc.get("late_ticks", 0)), samples=int(doc.get("samples", 0)),
            late_samples=int(doc.get("late_samples", 0)),
            skipped_samples=int(doc.get("skipped_samples", 0)),
            late_drops=int(doc.get("late_drops", 0)), cpu_s=float(doc.get("cpu_s", 0.0)),
            held_s=float(doc.get("held_s", 0.0)), final=final, raw=dict(doc),
        )


@dataclass(frozen=True)
class SpeedAnswer:
    """The fleet's answer to a :class:`SpeedCommand`: the speed from ``sim_t_s`` on."""

    speed: float
    sim_t_s: float
    v: int = CONTRACT_VERSION

    def to_line(self) -> str:
        return _dumps({"speed": self.speed, "sim_t_s": self.sim_t_s})


@dataclass(frozen=True)
class ErrorLine:
    """The fleet's answer to a command it could not carry out (never fatal)."""

    error: str
    v: int = CONTRACT_VERSION

    def to_line(self) -> str:
        return _dumps({"error": self.error})


Line = BoardLine | FleetLine | StatusLine | SpeedAnswer | ErrorLine | str
"""What :func:`parse_line` gives: a line dataclass, or :data:`READY`."""


def parse_line(line: str) -> Line | None:
    """One line of the fleet's stdout; None for a line that is none of the contract's
    (a human line, a status without its lag figures)."""
    line = line.strip()
    if line == READY:
        return READY
    try:
        obj = json.loads(line)
    except json.JSONDecodeError:
        return None
    if not isinstance(obj, dict):
        return None
    _versioned(obj)
    try:
        if "transport" in obj:
            return BoardLine.from_dict(obj)
        if "sweep_end_s" in obj:
            return FleetLine.from_dict(obj)
        for key, final in (("status", False), ("summary", True)):
            if isinstance(obj.get(key), dict):
                return StatusLine.of(obj[key], final)
        if "error" in obj:
            return ErrorLine(str(obj["error"]))
        if "speed" in obj and "sim_t_s" in obj:
            return SpeedAnswer(float(obj["speed"]), float(obj["sim_t_s"]))
    except (KeyError, TypeError, ValueError):
        return None
    return None


@dataclass(frozen=True)
class SpeedCommand:
    """``speed X`` on the fleet's stdin: its simulated clock runs at X from now."""

    speed: float

    def to_line(self) -> str:
        return f"speed {self.speed:g}\n"


def parse_command(words: Sequence[str]) -> SpeedCommand:
    """A stdin line of the fleet, split in words, as its command."""
    if len(words) != 2 or words[0] != "speed":
        raise FleetContractError(f"unknown command {' '.join(words)!r} (speed X)")
    try:
        return SpeedCommand(float(words[1]))
    except ValueError:
        raise FleetContractError(f"speed {words[1]!r}: not a number") from None
