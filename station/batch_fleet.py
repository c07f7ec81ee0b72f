"""A batch's simulated fleet while it lives: started for the run, its clock at real time while
the boards come up, its lag in the run's record.

Why apart from :class:`~station.batch.Batch`: the fleet is a process (or a thread) with a
clock the station may set, and a batch with real boards has none of it. What a simulated
batch asks for is its :class:`~station.batch_parts.SimSpec`; how fast it may run and what
its record says are the pure functions of station/batch_sim.py; this module holds the
running fleet and its one background thread (the start-up at real time).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from firmware_protocol.demo import DEMO_SECRET
from firmware_protocol.fleet_contract import StatusLine
from station.batch_parts import BatchEngine, BatchFleet, SimSpec
from station.batch_sim import (
    STARTUP_LIMIT_S,
    STARTUP_SPEED,
    simulation_speed,
    simulator_record,
    startup_speed,
)
from station.config import Config
from station.model import Target
from station.run.steps import STARTUP

__all__ = ["BatchSimulation", "FleetFactory", "SecretLoader", "merged_args"]

FleetFactory = Callable[..., BatchFleet]
"""Called like `start_fleet(config, serial, can, seed=..., faults=..., replay=..., secret=..., rundir=...)`."""
SecretLoader = Callable[..., bytes]
"""Called like `load_secret(fallback=...)`."""


def merged_args(*parts: dict[str, Any]) -> dict[str, Any]:
    """Fleet factory keyword arguments from several sources; their extra_args add up."""
    out: dict[str, Any] = {}
    for part in parts:
        for key, value in part.items():
            out[key] = (*out.get(key, ()), *value) if key == "extra_args" else value
    return out


class BatchSimulation:
    """The simulated fleet of one batch (None until :meth:`launch`, again after :meth:`stop`)."""

    def __init__(self, fleet_factory: FleetFactory, secret_loader: SecretLoader) -> None:
        self._fleet_factory = fleet_factory
        self._secret_loader = secret_loader
        self.fleet: BatchFleet | None = None
        self.start_speed: float | None = None
        """The fleet's clock while the boards come up (None: it runs at the run's speed)."""
        self.startup: dict[str, Any] | None = None
        """How the simulated start-up went: real seconds at STARTUP_SPEED, boards still
        starting when the sweep went to full speed (None: no slow start)."""

    def launch(self, config: Config, real: list[Target], sim: SimSpec, run_id: str,
               chamber: str, notes: list[str],
               ui: bool = False) -> tuple[Config, SimSpec, bytes, BatchFleet]:
        """Start the fleet: the configuration it runs under (its stream rate and speed), the
        spec as chosen, the secret its boards were given and the fleet; a lowered speed is said in
        ``notes`` (before the fleet starts, so a fleet that fails to start still says it).
        `ui`: a TUI is attached (the host budget counts its cost, station/run/budget.py)."""
        # the stream rate a simulated board can carry (its clock runs `speed` times fast)
        config = dataclasses.replace(
            config, stream=dataclasses.replace(config.stream, rate_hz=config.simulate.rate_hz))
        secret = self._secret_loader(fallback=DEMO_SECRET)
        rundir = sim.rundir or str(Path(config.station.output_dir) / f"fleet-{run_id}")
        config, sim, note = simulation_speed(config, real, sim, ui=ui)
        if note is not None:
            notes.append(note)
        sim = dataclasses.replace(sim, rundir=rundir, chamber=sim.chamber or chamber)
        fleet_args = merged_args(*({"extra_args": a} for a in (sim.chamber_args(),
                                                                 sim.firmware_args()) if a))
        self.start_speed = startup_speed(config, sim)
        if self.start_speed is not None:
            fleet_args["start_speed"] = self.start_speed
        fleet = self.fleet = self._fleet_factory(
            config, sim.serial, sim.can, seed=sim.seed, faults=sim.faults, replay=sim.replay,
            secret=secret, rundir=rundir, can_buses=sim.can_buses, **fleet_args,
        )
        return config, sim, secret, fleet

    def watch_startup(self, engine: BatchEngine, speed: float) -> None:
        """A fleet started slow goes to ``speed`` once its boards are up (a thread of its own)."""
        if self.start_speed is not None:
            threading.Thread(target=self._full_speed_when_up, args=(engine, speed),
                             name="sim-startup", daemon=True).start()

    def _full_speed_when_up(self, engine: BatchEngine, speed: float) -> None:
        """Once no board is still in its start-up (or STARTUP_LIMIT_S has passed, or the run
        ended), the fleet's clock goes to the run's speed."""
        t0 = time.monotonic()
        while True:
            starting = sum(1 for b in engine.snapshot()
                           if b.outcome is None and b.step in STARTUP)
            if not starting or time.monotonic() - t0 >= STARTUP_LIMIT_S:
                break
            if engine.wait(0.1):
                return
        took = time.monotonic() - t0
        fleet = self.fleet
        if fleet is not None and fleet.set_speed(speed):
            self.startup = {"real_s": round(took, 2), "speed": STARTUP_SPEED,
                            "still_starting": starting}

    def status(self) -> StatusLine | None:
        """The latest status line of a fleet in its own process (None: no such fleet)."""
        status: StatusLine | None = getattr(self.fleet, "status", None)  # a test's fleet: none
        return status

    def lag_s(self) -> float:
        """How far the fleet's clock is behind (0 without a status line)."""
        status = self.status()
        return status.lag_s if status is not None else 0.0

    def record(self, engine: BatchEngine) -> list[str]:
        """The fleet's lag goes into the run record; the lines that say it are returned."""
        status = self.status()
        if status is None:
            return []
        summary, notes = simulator_record(status, self.startup)
        engine.note_batch("simulator", summary)
        return notes

    def stop(self) -> None:
        """Stop the fleet (once)."""
        if self.fleet is not None:
            try:
                self.fleet.stop()
            finally:
                self.fleet = None
