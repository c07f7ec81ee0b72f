"""The chamber drive against the mock chamber over both protocols, step by step.

The chamber model runs on a manual clock that the test advances in step with the drive's
own (fake) clock, and a few boards follow the model's air with their own lag (exactly as
the station would see them: accepted points every 1 °C, their latest reading). Every
assertion is on the model's state, the plan's phases and counts: nothing depends on how
fast this machine is.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest

from mocks.chamber import AirSpec, ChamberModel, SimClock
from mocks.chamber_servers import FaultControl
from station.chamber import ChamberSettings, open_chamber
from station.chamber.drive import BoardReading, ChamberDrive
from station.chamber.plan import PlanConfig, Planner

from .chamber_rig import PROTOCOLS, start_server

# the mock chamber can do 5 °C/min; the station allows itself 3
SPEC = AirSpec(max_rate_c_per_min=5.0, settle_tau_s=60.0, start_c=23.0, ambient_c=23.0)
SETTINGS = ChamberSettings(timeout_s=1.0, connect_timeout_s=1.0, reconnect_attempts=1,
                           reconnect_backoff_s=0.0, max_rate_c_per_min=3.0)
STEP_S = 5.0


@dataclass
class Boards:
    model: ChamberModel
    taus: tuple[float, ...] = (100.0, 120.0, 150.0)
    temp: list[float] = field(default_factory=list)
    points: list[list[float]] = field(default_factory=list)
    t: float = 0.0

    def __post_init__(self) -> None:
        self.temp = [self.model.air_c(0.0) + 1.5 for _ in self.taus]
        self.points = [[x] for x in self.temp]

    def advance(self, t: float) -> None:
        while self.t < t:
            dt = min(1.0, t - self.t)
            self.t += dt
            air = self.model.air_c(self.t)
            for i, tau in enumerate(self.taus):
                self.temp[i] += (air + 1.5 - self.temp[i]) * dt / tau
                if abs(self.temp[i] - self.points[i][-1]) >= 1.0:
                    self.points[i].append(self.temp[i])

    def readings(self, drive: list[ChamberDrive]) -> list[BoardReading]:
        return [BoardReading(i, not (drive and drive[0].collect_until(i)),
                             tuple(self.points[i]), (self.t, self.temp[i]))
                for i in range(len(self.taus))]


@dataclass
class World:
    protocol: str
    clock: SimClock
    model: ChamberModel
    server: object
    faults: FaultControl
    boards: Boards
    drive: ChamberDrive
    now: float = 0.0
    setpoints: list[float] = field(default_factory=list)
    phases: list[str] = field(default_factory=list)

    def tick(self) -> None:
        self.now += STEP_S
        self.clock.advance(self.now - self.clock.now())
        self.boards.advance(self.now)
        self.drive.tick(self.now)
        v = self.drive.view()
        self.phases.append(v.phase)
        self.setpoints.append(self.model.state().setpoint_c)

    def run(self, limit: int = 3000) -> int:
        for k in range(limit):
            if self.drive.finished:
                return k
            self.tick()
        return limit


@pytest.fixture(params=PROTOCOLS)
def world(request: pytest.FixtureRequest) -> Iterator[World]:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, SPEC)
    faults = FaultControl(seed=3)
    server = start_server(request.param, model, faults)
    boards = Boards(model)
    holder: list[ChamberDrive] = []
    chamber = open_chamber(server.url, settings=SETTINGS)
    drive = ChamberDrive(chamber, Planner(PlanConfig(rate_c_per_min=3.0, end_c=25.0)),
                         lambda: boards.readings(holder), time_scale=1.0,
                         retry_interval_s=STEP_S, clock=lambda: 0.0)
    holder.append(drive)
    try:
        yield World(request.param, clock, model, server, faults, boards, drive)
    finally:
        drive.stop()
        server.stop()


def test_the_plan_runs_to_the_end_and_leaves_the_chamber_safe(world: World) -> None:
    steps = world.run()
    assert world.drive.finished, world.drive.view().reason
    # every board got what it needs both ways
    assert all(world.drive.collect_until(i) for i in range(3))
    assert all(world.drive.planner.board_done(b) for b in world.drive._plan_boards())
    sp = world.setpoints
    assert min(sp) >= SETTINGS.min_c and max(sp) <= SETTINGS.max_c
    # down, up, down: the setpoint's extremes in that order
    lo, hi = sp.index(min(sp)), sp.index(max(sp))
    assert 0 < lo < hi
    # the planned setpoint never moved faster than the station's 3 °C/min (one decimal
    # sent); the last step is safe(), which the controller ramps where it can
    planned = sp[:-1]
    assert all(abs(b - a) <= 3.0 / 60.0 * STEP_S + 0.051
               for a, b in zip(planned, planned[1:], strict=False))
    # the run ended at the safe temperature, conditioning on
    st = world.model.state()
    assert st.setpoint_c == pytest.approx(25.0) and st.running
    assert world.drive.view().safe is not None and world.drive.view().safe.ok
    # well within the fixed profile's 87.5 minutes
    assert steps * STEP_S < 87.5 * 60


def test_a_dropped_connection_is_invisible_to_the_plan(world: World) -> None:
    for _ in range(50):
        world.tick()
    before = world.drive.chamber.stats.disconnects
    world.faults.drop_next(1)
    world.tick()
    assert world.drive.chamber.stats.disconnects == before + 1
    assert world.phases[-1] != "paused"   # repeated once within the same timeout
    world.run()
    assert world.drive.finished


def test_a_chamber_that_stays_away_pauses_the_plan_and_it_continues_after(world: World) -> None:
    for _ in range(60):
        world.tick()
    held = world.model.state().setpoint_c
    world.server.drop_connections()  # type: ignore[attr-defined]
    world.faults.set(refuse=True)
    for _ in range(30):
        world.tick()
    assert world.phases[-30:].count("paused") >= 29
    assert "unreachable" in world.drive.view().reason or "lost" in world.drive.view().reason
    # the boards were not told to stop, and the chamber kept its last setpoint
    assert not any(world.drive.collect_until(i) for i in range(3))
    assert world.model.state().setpoint_c == pytest.approx(held, abs=0.05)
    world.faults.set(refuse=False)
    world.tick()
    world.tick()
    assert world.phases[-1] not in ("paused",)
    # the setpoint continues from where it was held, at the allowed rate
    assert abs(world.model.state().setpoint_c - held) <= 2 * 3.0 / 60.0 * STEP_S + 0.1
    world.run()
    assert world.drive.finished


def test_a_chamber_answering_garbage_pauses_the_plan_until_it_makes_sense(world: World) -> None:
    for _ in range(40):
        world.tick()
    world.faults.set(garbage_every=1)
    for _ in range(10):
        world.tick()
    assert world.phases[-10:].count("paused") >= 9
    assert world.drive.chamber.stats.protocol_errors >= 1
    world.faults.set(garbage_every=0)
    world.run()
    assert world.drive.finished
    assert world.model.state().setpoint_c == pytest.approx(25.0)


def test_stop_mid_run_leaves_the_chamber_safe(world: World) -> None:
    for _ in range(80):
        world.tick()
    assert world.model.state().setpoint_c < 15.0  # on the way down
    outcome = world.drive.stop()
    assert outcome is not None and outcome.ok
    assert world.model.state().setpoint_c == pytest.approx(25.0)
    assert world.drive.stop() is None  # once


def test_a_crash_in_the_drive_still_leaves_the_chamber_safe() -> None:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, SPEC)
    server = start_server("scpi", model, FaultControl())
    try:
        chamber = open_chamber(server.url, settings=SETTINGS)
        chamber.set_setpoint(-10.0)

        def broken() -> list[BoardReading]:
            raise RuntimeError("bug in the run")

        drive = ChamberDrive(chamber, Planner(PlanConfig()), broken, interval_s=0.01)
        drive.start()
        assert drive._thread is not None
        drive._thread.join(10.0)
        assert "crashed" in drive.view().error
        assert model.state().setpoint_c == pytest.approx(25.0)
    finally:
        server.stop()
