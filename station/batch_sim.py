"""A batch's simulated fleet: how fast it may run, its links' plan, its start-up in real time,
its lag record.

Pure functions of the configuration, the :class:`~station.batch_parts.SimSpec` and the
fleet's status line, so :class:`~station.batch.Batch` only calls them and says what they
found.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from firmware_protocol.fleet_contract import StatusLine
from station.batch_parts import BatchFleet, SimSpec
from station.config import Config
from station.model import Target, Transport
from station.run.budget import Link, Plan, fastest_speed, links_of, plan

__all__ = ["STARTUP_LIMIT_S", "STARTUP_SPEED", "link_plan", "simulated_links",
           "simulation_speed", "simulator_record", "startup_speed"]

#: The simulated clock's speed while the boards come up (identify, NVM as found,
#: pre-flight), for a fleet on its fixed profile: real time. Those steps are request-answer
#: exchanges in real seconds; at x55 a 20-s start-up on a busy machine costs a late board
#: 18 simulated minutes of the sweep (its low soak), and the full-speed streams of the
#: boards already collecting are what makes the start-up slow. A line likewise starts the
#: chamber program once its boards are checked.
STARTUP_SPEED = 1.0
#: Real seconds the fleet waits at STARTUP_SPEED for boards still coming up, before the
#: sweep runs at full speed anyway (a board stuck in its start-up must not hold the others).
STARTUP_LIMIT_S = 120.0


def simulated_links(config: Config, first: int, n_serial: int, n_can: int, buses: int) -> list[Link]:
    """The links a simulated fleet will have, before it is started (mocks/fleet.py: serial
    boards first, then the CAN boards in blocks, the first `n_can mod buses` one larger)."""
    s = config.simulate
    out = [Link(Transport.SERIAL, f"simulated serial {i}", s.baud, (first + i,), True)
           for i in range(n_serial)]
    start = first + n_serial
    for k in range(buses if n_can else 0):
        size = n_can // buses + (1 if k < n_can % buses else 0)
        out.append(Link(Transport.CAN, f"simulated bus {k}", s.can_bitrate,
                        tuple(range(start, start + size)), True))
        start += size
    return out


def simulation_speed(config: Config, real: list[Target], sim: SimSpec,
                     ui: bool = False) -> tuple[Config, SimSpec, str | None]:
    """How fast a simulated fleet may run: what its links carry at a useful rate and what
    this machine receives beside the simulator (and beside a TUI, with `ui`); lowered (with
    the note that says why) rather than failing."""
    s = config.simulate
    n_serial, n_can = sim.serial, sim.can
    buses = sim.can_buses or (math.ceil(n_can / s.can_boards_per_bus) if n_can else 1)
    wanted = sim.speed or s.speed
    links = links_of(real, config) + simulated_links(config, len(real), n_serial, n_can, buses)
    link_speed = fastest_speed(config, links, wanted)
    ui_cost = s.ui_board_events_per_s if ui else 0.0
    speed = fastest_speed(config, links, wanted, s.max_events_per_s, config.stream.rate_hz,
                          s.board_events_per_s, ui_cost)
    note = None
    if speed < wanted:
        tui = (f" and {ui_cost:,.0f} a board for the TUI (simulate.ui_board_events_per_s)"
               if ui_cost else "")
        reason = (f"the simulated links carry a useful rate only up to x{link_speed:g}"
                  if speed >= link_speed else
                  f"this machine's station takes about {s.max_events_per_s:,.0f} frames/s, less"
                  f" {s.board_events_per_s:,.0f} a board{tui}, from a simulator running beside"
                  " it (simulate.max_events_per_s, simulate.board_events_per_s)")
        note = f"simulated speed x{speed:g} instead of x{wanted:g}: {reason}"
    config = dataclasses.replace(config, simulate=dataclasses.replace(s, speed=speed))
    return config, dataclasses.replace(sim, can_buses=buses, speed=speed), note


def link_plan(config: Config, targets: list[Target], n_real: int, speed: float,
              fleet: BatchFleet | None) -> Plan:
    """Every board's stream rate (station/run/budget.py), the fleet's boards at the rates their
    links really have; a batch its links cannot carry is refused here, before any board is
    touched (BudgetError names the link and how many would carry it)."""
    serial_baud: dict[int, int] = {}
    can_bitrate: dict[tuple[str, str, int], int] = {}
    if fleet is not None:
        for k, (t, b) in enumerate(zip(fleet.targets, fleet.boards, strict=False)):
            if b.baud:
                serial_baud[n_real + k] = int(b.baud)
            if b.bitrate:
                can_bitrate[t.bus] = int(b.bitrate)
    links = links_of(targets, config, serial_baud=serial_baud, can_bitrate=can_bitrate,
                     simulated=frozenset(range(n_real, len(targets))))
    return plan(config, links, speed)


def startup_speed(config: Config, sim: SimSpec) -> float | None:
    """STARTUP_SPEED for a fleet whose sweep is its own fixed profile (or a replay);
    None when there is nothing to gain or the clock is not one the station may set: a
    driven chamber (the drive's plan waits for the boards anyway, in its own time scale),
    one process per board (a clock each), QEMU boards (their own fleet)."""
    if config.simulate.speed <= STARTUP_SPEED or config.simulate.process_per_board:
        return None
    if sim.chamber or sim.qemu:
        return None
    return STARTUP_SPEED


def simulator_record(status: StatusLine,
                     startup: dict[str, Any] | None) -> tuple[dict[str, Any], list[str]]:
    """What the run records of the fleet's lag, late and skipped samples, and the lines
    that say it: a run on a simulator that fell behind is told apart from one whose
    boards failed."""
    summary: dict[str, Any] = {
        "max_lag_s": round(status.max_lag_s, 4), "samples": status.samples,
        "late_samples": status.late_samples, "skipped_samples": status.skipped_samples,
        "late_drops": status.late_drops, "fleet_cpu_s": round(status.cpu_s, 2),
        "held_s": round(status.held_s, 2)}
    notes = [f"simulator: max lag {status.max_lag_s:.3f} s, {status.late_samples:,} of"
             f" {status.samples:,} samples late, {status.skipped_samples:,} skipped;"
             f" the simulated chamber waited {status.held_s:.1f} s for it (fleet CPU"
             f" {status.cpu_s:.1f} s)"]
    if startup is not None:
        summary["startup"] = dict(startup)
        late = startup["still_starting"]
        notes.append(f"simulator: the boards came up in {startup['real_s']:.1f} s at"
                     f" x{STARTUP_SPEED:g} before the sweep ran at full speed"
                     + (f" ({late} still starting: the {STARTUP_LIMIT_S:g} s limit)" if late else ""))
    return summary, notes
