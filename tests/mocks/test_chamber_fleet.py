"""Boards in a commanded chamber: they follow the ChamberModel's air with their own lag.

Everything runs on a manual SimClock; the expected die temperatures come from a fine
numerical integration of dT/dt = (air + self_heating - T) / tau, independent of the
AirTrack's closed form.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from mocks.chamber import AirSpec, ChamberModel, SimClock
from mocks.errors import ConfigError
from mocks.fleet import Fleet, FleetConfig
from mocks.physics import AirTrack, BoardPhysics, PhysicsBank, draw_truth
from station.chamber import open_chamber

from .conftest import read_lines_until

SPEC = AirSpec(max_rate_c_per_min=3.0, settle_tau_s=60.0, start_c=25.0, running=True)


def _euler(model: ChamberModel, tau: float, heat: float, t_end: float, start: float,
           dt: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, t_end + dt / 2, dt)
    air = np.array([model.air_c(float(x)) for x in t])
    tb = np.empty_like(t)
    tb[0] = start
    for k in range(1, t.size):
        tb[k] = tb[k - 1] + dt * (0.5 * (air[k - 1] + air[k]) + heat - tb[k - 1]) / tau
    return t, tb


def test_boards_follow_the_commanded_air_with_their_own_lag() -> None:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, SPEC)
    track = AirTrack(model)
    rng = np.random.default_rng(3)
    fast = BoardPhysics(draw_truth(rng), track, np.random.default_rng(1))
    slow_truth = draw_truth(rng)
    slow_truth = dataclasses.replace(slow_truth, thermal_tau_s=400.0)
    slow = BoardPhysics(slow_truth, track, np.random.default_rng(2))
    temps: dict[str, list[float]] = {"fast": [], "slow": []}
    times: list[float] = []
    # the station's commands, at simulated times the boards cannot know in advance
    commands = {0.0: 60.0, 1500.0: -10.0}
    for step in range(0, 3000, 10):
        t = float(step)
        clock.advance(t - clock.now())
        if t in commands:
            model.set_setpoint(commands[t])
        times.append(t)
        temps["fast"].append(float(fast.board_temperature(t)))
        temps["slow"].append(float(slow.board_temperature(t)))
    for name, board in (("fast", fast), ("slow", slow)):
        tr = board.truth
        _, ref = _euler(model, tr.thermal_tau_s, tr.self_heating_c, 2990.0,
                        25.0 + tr.self_heating_c)
        got = np.array(temps[name])
        want = ref[::200]
        assert np.max(np.abs(got - want)) < 0.05, name
    # on the ramp (0.05 °C/s) the slow board lags further behind: ~0.05 x 400 s against ~6 °C
    i = times.index(700.0)
    assert temps["slow"][i] < temps["fast"][i] - 5.0
    # and the air really went there at the chamber's rate
    assert model.air_c(1400.0) == pytest.approx(60.0, abs=0.5)


def test_the_bank_gives_each_board_the_same_samples_as_alone() -> None:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, SPEC)
    seeds = [11, 12, 13]

    def boards(track: AirTrack) -> list[BoardPhysics]:
        return [BoardPhysics(draw_truth(np.random.default_rng(s)), track,
                             np.random.default_rng(s + 100)) for s in seeds]

    model.set_setpoint(50.0)
    alone = boards(AirTrack(model))
    banked = boards(AirTrack(model))
    bank = PhysicsBank(banked)
    assert bank.vectorised
    for k in range(40):
        t0 = 10.0 * k
        clock.advance(t0 + 10.0 - clock.now())
        got = bank.samples([0, 1, 2], [t0] * 3, [0.2] * 3, [50] * 3)
        for i, b in enumerate(alone):
            one = b.samples(t0, 0.2, 50)
            a, e = int(got.starts[i]), int(got.starts[i + 1])
            np.testing.assert_allclose(got.block.temp_c[a:e], one.temp_c, atol=1e-9)
            np.testing.assert_allclose(got.block.gyro_dps[a:e], one.gyro_dps, atol=1e-12)


def test_knots_are_bounded_by_the_minimum_step() -> None:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, SPEC)
    track = AirTrack(model, min_step_s=1.0)
    b = BoardPhysics(draw_truth(np.random.default_rng(0)), track, np.random.default_rng(0))
    for k in range(1000):
        b.board_temperature(0.1 * k)  # 100 s asked in 0.1 s steps
    assert track.knots <= 101


def test_a_fleet_serves_its_chamber_and_the_boards_sit_in_it() -> None:
    clock = SimClock(manual=True)
    cfg = FleetConfig(n_serial=1, clock=clock, chamber=SPEC,
                      chamber_modbus="127.0.0.1:0", chamber_text="127.0.0.1:0")
    fleet = Fleet(cfg).start(thread=False)
    try:
        urls = fleet.chamber_urls()
        assert set(urls) == {"modbus", "text"}
        assert fleet.sweep_end_s is None
        src = fleet.firmware(0).source
        assert isinstance(src, BoardPhysics) and src.track is not None
        for url in urls.values():
            ch = open_chamber(url, timeout_s=3.0)
            try:
                ch.set_setpoint(40.0)
                assert ch.status().target_c == pytest.approx(40.0, abs=0.05)
            finally:
                ch.close()
        clock.advance(1200.0)
        assert fleet.chamber is not None
        assert fleet.chamber.air_c() == pytest.approx(40.0, abs=0.5)
        # the die follows: well above where it started (25 °C + self heating)
        assert float(src.board_temperature(1200.0)) > 33.0
    finally:
        fleet.stop()


def test_a_commanded_chamber_refuses_a_replay() -> None:
    with pytest.raises(ConfigError, match="replay"):
        FleetConfig(n_serial=1, clock=SimClock(manual=True), chamber=SPEC,
                    replay="tests/mocks/data/recording.csv")


def test_fleet_cli_prints_the_chamber_urls_in_json() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocks", "fleet", "--serial", "1", "--json",
         "--chamber-modbus", "127.0.0.1:0", "--chamber-text", "127.0.0.1:0",
         "--exit-on-stdin-eof", "--status-interval", "0"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = read_lines_until(proc, lambda ls: "ready" in ls, timeout=30.0)
        fleet_line = [json.loads(x) for x in lines if x.startswith("{") and "sweep_end_s" in x]
        assert fleet_line and fleet_line[0]["sweep_end_s"] is None
        urls = fleet_line[0]["chamber"]
        assert urls["modbus"].startswith("modbus-tcp://127.0.0.1:")
        assert urls["text"].startswith("scpi-tcp://127.0.0.1:")
        ch = open_chamber(urls["text"], timeout_s=3.0)
        try:
            assert -50.0 < ch.air_temperature() < 100.0
        finally:
            ch.close()
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        proc.wait(timeout=10)


def test_fleet_cli_refuses_a_chamber_with_a_process_per_board() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "mocks", "fleet", "--serial", "2", "--process-per-board",
         "--chamber-text", "127.0.0.1:0"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert "process-per-board" in out.stderr
