"""What each bus and port can carry, and the stream rate every board is asked for.

Why the station plans this and does not just ask every board for `stream.rate_hz`: a
classic CAN bus carries about 8,000 frames a second at 1 Mbit/s and a sample takes three
(SPEC §4), a UART 1/26th of its byte rate; a chamber of boards that all stream at the
rate a single board could take swamps its bus, and what suffers first are the service
exchanges (ISO-TP) that the NVM write depends on. So each link gets a share of its
capacity (`stream.link_share`, default 70 %: the rest is for services and bursts), its
boards divide that share, and a batch whose boards would get less than the minimum
useful rate (enough samples for one still window, `window.min_samples` in
`window.duration_s`) is refused before any board is touched, with the number of buses
that would carry it.

A simulated board's clock runs `speed` times the wall clock while its link does not
(mocks/wire.py keeps the physical rate), so a simulated link carries `1 / speed` of the
board-time rate: the same plan, with the speed as one more factor, and for a simulated
fleet the station may lower the speed until the plan fits instead of refusing.

The host has a budget as well: a simulated fleet runs on the station's own cores, and so
does a TUI when one is attached (in a process of its own, station/tui/engine_process.py).
`fastest_speed` keeps the frames a second the station receives, plus a fixed cost per
board in the engine and, with a TUI, per board in the UI, within what the machine takes
(`simulate.max_events_per_s`, `simulate.board_events_per_s`,
`simulate.ui_board_events_per_s`; measured in BENCHMARKS.md).

Pure arithmetic: no I/O, the same answer for the same inputs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from station.config import Config
from station.errors import ConfigError
from station.model import Target, Transport
from station.transport import transport_capabilities
from station.transport.base import LinkCapabilities

__all__ = [
    "CAN_FRAME_BITS",
    "CAN_SAMPLE_BITS",
    "UART_SAMPLE_BITS",
    "BudgetError",
    "Link",
    "LinkPlan",
    "Plan",
    "fastest_speed",
    "links_of",
    "min_useful_rate",
    "plan",
]

#: worst-case bits of one classic 8-byte data frame with stuffing (SPEC §4: 47 + 64 + 24)
CAN_FRAME_BITS = 135
#: one sample on CAN: the A, G and X frames (SPEC §4)
CAN_SAMPLE_BITS = 3 * CAN_FRAME_BITS
#: one sample on UART: 26 framed bytes (SPEC §3) of 10 bits each (8N1)
UART_SAMPLE_BITS = 26 * 10
#: the fastest rate a board may be asked for (SPEC §3)
MAX_RATE_HZ = 1000


class BudgetError(ConfigError):
    """The batch's boards cannot all stream at a useful rate on the links they are on."""


@dataclass(frozen=True)
class Link:
    """One shared medium: a serial port (one board) or a CAN bus (all its nodes)."""

    kind: Transport
    name: str
    """A serial URL, or INTERFACE:CHANNEL[@PORT] of a bus."""
    capacity_bps: int
    """Baud of a serial port, bitrate of a CAN bus."""
    boards: tuple[int, ...]
    """Indices (in the batch) of the boards on this link."""
    simulated: bool = False
    """A simulated board's link: its boards' clocks run at the simulation's speed."""

    @property
    def caps(self) -> LinkCapabilities:
        """What a link of this transport can do (the registry's, station/transport)."""
        return transport_capabilities(self.kind)

    @property
    def shared(self) -> bool:
        """A bus its boards share (CAN), rather than a port of one board's own."""
        return self.caps.shared_medium

    @property
    def sample_bits(self) -> int:
        return self.caps.wire_bits_per_sample

    @property
    def events_per_sample(self) -> int:
        """What one sample costs a host: 3 CAN frames, or one serial frame."""
        return self.caps.frames_per_sample

    def describe_capacity(self) -> str:
        c = self.capacity_bps
        if not self.shared:
            return f"{c:,} baud"
        return f"{c // 1000:,} kbit/s" if c % 1000 == 0 else f"{c:,} bit/s"


@dataclass(frozen=True)
class LinkPlan:
    link: Link
    rate_hz: int
    """What every board on this link is asked to stream (board clock)."""
    load: float
    """The share of the link the boards' samples take at that rate (real time)."""

    def describe(self, speed: float = 1.0) -> str:
        n = len(self.link.boards)
        what = "bus" if self.link.shared else "port"
        boards = f"{n} board{'s' if n != 1 else ''}"
        sim = f" (board clocks x{speed:g})" if speed != 1.0 and self.link.simulated else ""
        return (f"{what} {self.link.name}: {boards} at {self.rate_hz} Hz = {self.load:.0%}"
                f" of {self.link.describe_capacity()}{sim}")


@dataclass(frozen=True)
class Plan:
    links: tuple[LinkPlan, ...]
    speed: float
    """Board seconds per real second the plan assumes (1 for real boards)."""
    min_rate_hz: int

    def rate_of(self, board: int) -> int:
        for lp in self.links:
            if board in lp.link.boards:
                return lp.rate_hz
        raise KeyError(board)

    def rates(self) -> dict[int, int]:
        return {b: lp.rate_hz for lp in self.links for b in lp.link.boards}

    def describe(self) -> list[str]:
        """One line per link, busiest CAN buses first: what the batch header shows."""
        order = sorted(self.links, key=lambda lp: (not lp.link.shared, -lp.load, lp.link.name))
        return [lp.describe(self.speed) for lp in order]

    def summary(self) -> str:
        """One line for a batch header: buses with the same plan grouped, ports in aggregate,
        e.g. "4 CAN buses: 8 boards at 3 Hz = 53% of 1,000 kbit/s each; 32 serial ports at
        5 Hz, at most 8% each; simulated board clocks x55"."""
        groups: dict[tuple[int, int, int, str], list[LinkPlan]] = {}
        for lp in sorted((x for x in self.links if x.link.shared), key=lambda x: x.link.name):
            key = (len(lp.link.boards), lp.rate_hz, round(lp.load * 100), lp.link.describe_capacity())
            groups.setdefault(key, []).append(lp)
        parts = []
        for (n, rate, pct, cap), lps in groups.items():
            boards = f"{n} board{'s' if n != 1 else ''} at {rate} Hz = {pct}% of {cap}"
            parts.append(f"{len(lps)} CAN buses: {boards} each" if len(lps) > 1
                         else f"bus {lps[0].link.name}: {boards}")
        ser = [lp for lp in self.links if not lp.link.shared]
        if ser:
            rates = sorted({lp.rate_hz for lp in ser})
            worst = max(lp.load for lp in ser)
            parts.append(f"{len(ser)} serial port{'s' if len(ser) != 1 else ''} at "
                         f"{'/'.join(str(r) for r in rates)} Hz, at most {worst:.0%} each")
        sim = (f"; simulated board clocks x{self.speed:g}"
               if self.speed != 1.0 and any(lp.link.simulated for lp in self.links) else "")
        return "; ".join(parts) + sim

    def events_per_s(self) -> float:
        """CAN frames and serial frames a second the host receives at this plan (real time)."""
        return sum(len(lp.link.boards) * lp.link.events_per_sample * lp.rate_hz
                   * (self.speed if lp.link.simulated else 1.0) for lp in self.links)

    def to_record(self) -> dict[str, object]:
        return {"speed": self.speed, "min_rate_hz": self.min_rate_hz,
                "links": [{"kind": lp.link.kind.value, "name": lp.link.name,
                           "capacity": lp.link.capacity_bps, "boards": len(lp.link.boards),
                           "rate_hz": lp.rate_hz, "load": round(lp.load, 4),
                           "simulated": lp.link.simulated} for lp in self.links]}


def min_useful_rate(config: Config) -> int:
    """The lowest rate that fills one still window with `window.min_samples` (whole Hz)."""
    return max(1, math.ceil(config.window.min_samples / config.window.duration_s - 1e-9))


def links_of(targets: Sequence[Target], config: Config, *, serial_baud: dict[int, int] | None = None,
             can_bitrate: dict[tuple[str, str, int], int] | None = None,
             simulated: frozenset[int] = frozenset()) -> list[Link]:
    """The links a batch's targets sit on, with their capacities.

    A port of one board's own carries `serial.baud` unless a simulated fleet said otherwise
    (per board); the boards of a shared bus are one link, of `can.bitrate` (or python-can's
    default of 500 kbit/s when that is 0) unless the fleet named the bus's own.
    `simulated`: the indices of simulated boards.
    """
    out: list[Link] = []
    buses: dict[tuple[Transport, tuple[str, str, int]], list[int]] = {}
    for i, t in enumerate(targets):
        if not transport_capabilities(t.transport).shared_medium:
            baud = (serial_baud or {}).get(i, config.serial.baud)
            out.append(Link(t.transport, t.url, baud, (i,), i in simulated))
        else:
            buses.setdefault((t.transport, t.bus), []).append(i)
    for (kind, bus), boards in buses.items():
        rate = (can_bitrate or {}).get(bus) or config.can.bitrate or 500_000
        interface, channel, port = bus
        name = f"{interface}:{channel}" + (f"@{port}" if port else "")
        out.append(Link(kind, name, int(rate), tuple(boards),
                        any(b in simulated for b in boards)))
    return out


def _rate_on(link: Link, share: float, speed: float) -> float:
    """The board-time rate each board of the link may have (not rounded)."""
    return share * link.capacity_bps / (len(link.boards) * link.sample_bits * _speed(link, speed))


def _speed(link: Link, speed: float) -> float:
    return speed if link.simulated else 1.0


def plan(config: Config, links: Sequence[Link], speed: float = 1.0,
         wanted_hz: int | None = None) -> Plan:
    """Every link's rate: `wanted_hz` (default `stream.rate_hz`) where it fits, less where not.

    Raises BudgetError when a link cannot give its boards the minimum useful rate,
    naming the link and how many links of its kind would carry its boards.
    """
    share = config.stream.link_share
    wanted = int(wanted_hz if wanted_hz is not None else config.stream.rate_hz)
    # a rate asked below the useful minimum is the configuration's choice: not second-guessed
    floor_hz = min(min_useful_rate(config), wanted)
    plans: list[LinkPlan] = []
    for link in links:
        fits = _rate_on(link, share, speed)
        rate = min(wanted, MAX_RATE_HZ, math.floor(fits + 1e-9))
        if rate < floor_hz:
            raise BudgetError(_refusal(link, share, _speed(link, speed), floor_hz))
        load = len(link.boards) * link.sample_bits * rate * _speed(link, speed) / link.capacity_bps
        plans.append(LinkPlan(link, int(rate), load))
    return Plan(tuple(plans), speed, floor_hz)


def fastest_speed(config: Config, links: Sequence[Link], wanted: float,
                  max_events_per_s: float | None = None, wanted_hz: int | None = None,
                  board_events_per_s: float = 0.0, ui_board_events_per_s: float = 0.0) -> float:
    """The highest simulation speed, at most `wanted`, at which every simulated link gives its
    boards the minimum useful rate (a simulated fleet slows down rather than failing boards),
    and, with `max_events_per_s`, at which the host receives no more frames a second than it
    can sustain while the simulator runs beside it on the same machine. Each board also costs
    the host `board_events_per_s` whatever its rate (its thread, its ISO-TP stack), and
    `ui_board_events_per_s` more when a TUI draws it (its row, redrawn at every refresh, in
    the UI's own process on the same cores): those parts do not fall with the speed, so
    many boards, and a UI, leave less room for frames."""
    share = config.stream.link_share
    floor_hz = min_useful_rate(config)
    speed = wanted
    for link in links:
        if link.simulated:
            speed = min(speed, share * link.capacity_bps / (len(link.boards) * link.sample_bits * floor_hz))
    if speed < wanted:
        speed = max(1.0, math.floor(speed))  # a round figure below the limit: it certainly fits
    if max_events_per_s is not None:
        fixed = (board_events_per_s + ui_board_events_per_s) * sum(len(link.boards) for link in links)
        room = max(max_events_per_s - fixed, 0.05 * max_events_per_s)
        for _ in range(8):  # rates rise as the speed falls (up to wanted_hz): settle in a few steps
            events = plan(config, links, speed, wanted_hz).events_per_s()
            if events <= room or speed <= 1.0:
                break
            speed = max(1.0, math.floor(speed * room / events))
    return speed


def _refusal(link: Link, share: float, speed: float, floor_hz: int) -> str:
    n = len(link.boards)
    per_board = link.sample_bits * floor_hz * speed
    fits = max(0, math.floor(share * link.capacity_bps / per_board))
    sim = f" at x{speed:g} simulated speed" if speed != 1.0 else ""
    need = f"{n} boards x {floor_hz} Hz x {link.sample_bits} bit{sim}"
    carries = f"{share:.0%} of {link.describe_capacity()} carries {fits} such board{'s' if fits != 1 else ''}"
    if link.shared:
        buses = math.ceil(n / fits) if fits else None
        spread = (f"; spread them over {buses} buses (--can IF:CH:NODES once per bus)" if buses
                  else "; a faster bus, fewer boards per bus or a lower speed is needed")
        return (f"bus {link.name}: {need} = {n * per_board / 1000:,.0f} kbit/s, but {carries}"
                f" (stream.link_share; SPEC §4: 3 frames of up to {CAN_FRAME_BITS} bits a sample;"
                f" minimum useful rate window.min_samples / window.duration_s){spread}")
    return (f"port {link.name}: 1 board x {floor_hz} Hz x {link.sample_bits} bit{sim} needs"
            f" {per_board:,.0f} baud, but {carries}; use a faster baud rate (serial.baud)")
