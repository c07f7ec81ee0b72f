"""ChamberModel: the air follows setpoints at a limited rate and settles, on simulated time.

Every figure is checked against the closed-form physics on the model's own (manual) clock,
never against wall time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mocks.chamber import AirSpec, ChamberModel, SimClock
from mocks.errors import ConfigError, UsageError

# max rate 3 °C/min = 0.05 °C/s with tau 60 s: saturated while |setpoint - air| > 3 °C
SPEC = AirSpec(max_rate_c_per_min=3.0, settle_tau_s=60.0, ambient_c=23.0, idle_tau_s=1800.0,
               start_c=25.0, running=True)


def model(spec: AirSpec = SPEC) -> tuple[SimClock, ChamberModel]:
    clock = SimClock(manual=True)
    return clock, ChamberModel(clock, spec)


def test_far_from_the_setpoint_the_air_moves_at_the_chamber_s_rate() -> None:
    clock, m = model()
    m.set_setpoint(85.0)
    assert m.air_c(600.0) == pytest.approx(25.0 + 0.05 * 600.0, abs=1e-9)
    # linear until 3 °C (= rate x tau) from the setpoint: at t = (85 - 3 - 25) / 0.05
    t_edge = (85.0 - 3.0 - 25.0) / 0.05
    assert m.air_c(t_edge) == pytest.approx(82.0, abs=1e-9)
    # then a first-order settle
    assert m.air_c(t_edge + 60.0) == pytest.approx(85.0 - 3.0 / math.e, abs=1e-9)
    assert m.air_c(t_edge + 1200.0) == pytest.approx(85.0, abs=1e-6)


def test_cooling_is_limited_the_same_way_and_never_overshoots() -> None:
    clock, m = model()
    m.set_setpoint(-20.0)
    t = np.linspace(0.0, 3600.0, 3601)
    air = np.array([m.air_c(float(x)) for x in t])
    rate = np.diff(air) / np.diff(t)
    assert rate.min() >= -0.05 - 1e-9          # never faster than 3 °C/min
    assert np.all(rate <= 1e-12)               # monotonic towards the setpoint
    assert air.min() >= -20.0 - 1e-9           # no overshoot
    assert air[-1] == pytest.approx(-20.0, abs=1e-3)


def test_a_controller_ramp_slower_than_the_chamber_is_followed_with_a_lag() -> None:
    clock, m = model()
    m.set_ramp_rate(1.0)              # 1 °C/min, the chamber could do 3
    m.set_setpoint(45.0)              # 20 min of ramp
    a = 1.0 / 60.0
    for t in (60.0, 300.0, 900.0):
        st = m.state(t)
        assert st.active_setpoint_c == pytest.approx(25.0 + a * t, abs=1e-9)
        # error from 0 towards a*tau = 1 °C: e(t) = a tau (1 - exp(-t / tau))
        assert st.active_setpoint_c - st.air_c == pytest.approx(
            a * 60.0 * (1.0 - math.exp(-t / 60.0)), abs=1e-9)
    after = m.state(1200.0 + 600.0)
    assert after.active_setpoint_c == 45.0
    assert after.air_c == pytest.approx(45.0, abs=1e-3)


def test_a_controller_ramp_faster_than_the_chamber_is_limited_by_the_chamber() -> None:
    clock, m = model()
    m.set_ramp_rate(10.0)
    m.set_setpoint(85.0)
    t = np.linspace(0.0, 2400.0, 241)
    air = np.array([m.air_c(float(x)) for x in t])
    assert np.max(np.diff(air) / np.diff(t)) <= 0.05 + 1e-9
    # the error grows from 0 towards a*tau = 10 °C and saturates at 3 °C after t2 s ...
    a = 10.0 / 60.0
    t2 = -60.0 * math.log((3.0 - 10.0) / (0.0 - 10.0))
    air_t2 = 25.0 + a * t2 - 3.0
    # ... after which the air moves at the chamber's 3 °C/min while the setpoint runs away
    assert m.air_c(1000.0) == pytest.approx(air_t2 + 0.05 * (1000.0 - t2), abs=1e-9)


def test_stopped_the_air_drifts_to_the_room() -> None:
    clock, m = model(AirSpec(max_rate_c_per_min=3.0, start_c=60.0, ambient_c=23.0,
                             idle_tau_s=1800.0, running=False))
    m.set_setpoint(-20.0)             # a setpoint does nothing while not conditioning
    assert m.air_c(1800.0) == pytest.approx(23.0 + 37.0 / math.e, abs=1e-9)
    clock.advance(1800.0)
    m.run()
    assert m.state().running
    assert m.air_c(1800.0 + 60.0) == pytest.approx(m.air_c(1800.0) - 3.0, abs=1e-9)


def test_the_result_does_not_depend_on_how_often_anyone_looks() -> None:
    results = []
    for look_every in (1.0, 97.0):
        clock, m = model()

        def run_until(t_end: float, m: ChamberModel = m, clock: SimClock = clock,
                      step: float = look_every) -> None:
            while clock.now() < t_end:
                m.air_c()                                  # someone looks
                clock.advance(min(step, t_end - clock.now()))

        run_until(600.0)
        m.set_setpoint(70.0)
        run_until(1500.0)
        m.set_setpoint(10.0)
        run_until(3600.0)
        results.append([m.air_c(t) for t in (0.0, 300.0, 600.0, 900.0, 1500.0, 2000.0, 3600.0)])
    # the same commands at the same simulated times give exactly the same chamber
    assert results[0] == results[1]


def test_history_answers_for_the_past_after_later_commands() -> None:
    clock, m = model()
    m.set_setpoint(85.0)
    clock.advance(600.0)
    seen_then = m.air_c()
    m.set_setpoint(0.0)
    clock.advance(600.0)
    assert m.air_c(600.0) == seen_then
    assert m.air_c(300.0) == pytest.approx(25.0 + 0.05 * 300.0, abs=1e-9)
    with pytest.raises(UsageError):
        m.air_c(-1.0)


def test_temperature_has_the_profile_s_signature() -> None:
    clock, m = model()
    m.set_setpoint(85.0)
    t = np.array([[0.0, 60.0], [120.0, 600.0]])
    out = m.temperature(t)
    assert out.shape == (2, 2)
    assert out[1, 1] == m.temperature(600.0) == pytest.approx(55.0, abs=1e-9)
    assert isinstance(m.temperature(60.0), float)


def test_the_chamber_runs_at_the_clock_s_speed() -> None:
    real = [100.0]
    clock = SimClock(120.0, real_clock=lambda: real[0])
    m = ChamberModel(clock, SPEC)
    m.set_setpoint(85.0)
    real[0] += 5.0                     # five real seconds = ten simulated minutes
    assert clock.now() == pytest.approx(600.0)
    assert m.air_c() == pytest.approx(25.0 + 30.0, abs=1e-6)


def test_an_alarm_stops_conditioning_at_its_simulated_time_and_latches() -> None:
    clock, m = model(AirSpec(start_c=25.0, running=True, alarm_at_s=300.0, alarm_code=7))
    m.set_setpoint(85.0)
    clock.advance(400.0)
    st = m.state()
    assert [a.code for a in st.alarms] == [7]
    assert not st.running
    assert m.state(299.0).running and not m.state(299.0).alarms
    peak = m.air_c(300.0)
    assert m.air_c(400.0) < peak        # drifting back to the room since the alarm
    with pytest.raises(UsageError, match="alarm"):
        m.run()
    m.clear_alarms()
    assert not m.state().running         # still off until told to run
    m.run()
    assert m.state().running and not m.state().alarms


def test_commands_outside_the_controller_s_domain_are_refused() -> None:
    clock, m = model()
    for bad in (-80.0, 200.0, math.nan, math.inf):
        with pytest.raises(ConfigError):
            m.set_setpoint(bad)
    with pytest.raises(ConfigError):
        m.set_ramp_rate(-1.0)
    assert m.state().setpoint_c == 25.0
    with pytest.raises(ConfigError):
        AirSpec(max_rate_c_per_min=0.0)
    with pytest.raises(ConfigError):
        AirSpec(min_setpoint_c=10.0, max_setpoint_c=0.0)
