"""Both network drivers (Modbus TCP, SCPI) against the simulated chamber on loopback.

What the station relies on: setpoints reach the chamber and are checked, the air read is
the model's air on its own clock, run/stop and safe() act on the chamber, the guard band
stops a bad command before anything is sent, and every failure (lost connection, garbage,
silence, refusal) is a typed error with ``available`` telling the station to pause.
"""

# ruff: noqa: F811  (the rig fixture is imported, and pytest passes it by name)

from __future__ import annotations

import socket
import threading
from dataclasses import replace

import pytest

from mocks.chamber import AirSpec, ChamberModel, SimClock
from mocks.chamber_servers import F4T_LAYOUT, FaultControl, ModbusLayout
from station.chamber import (
    ChamberError,
    ChamberLimitError,
    ChamberLinkError,
    ChamberProtocolError,
    ChamberRefused,
    ChamberSettings,
    ChamberTimeout,
    ChamberUnsupported,
    Phase,
    RegisterMap,
    open_chamber,
)
from tests.station.chamber_rig import RESOLUTION, Rig, rig, start_server  # noqa: F401

FAST = ChamberSettings(timeout_s=1.0, connect_timeout_s=1.0, reconnect_backoff_s=0.05)


def test_connects_and_reads_the_model(rig: Rig) -> None:
    c = rig.open()
    assert c.available and c.info is not None
    st = c.status()
    assert st.air_c == pytest.approx(25.0, abs=RESOLUTION[rig.protocol])
    assert st.running is False and st.phase is Phase.STOPPED and st.alarms == ()
    assert c.air_temperature() == pytest.approx(25.0, abs=RESOLUTION[rig.protocol])
    c.close()


def test_the_air_follows_the_setpoint_in_simulated_time(rig: Rig) -> None:
    c = rig.open()
    c.set_setpoint(60.0)
    c.run()
    assert rig.model.state().setpoint_c == 60.0 and rig.model.state().running
    tol = RESOLUTION[rig.protocol]
    rig.clock.advance(600.0)                     # 10 simulated minutes at 3 °C/min
    st = c.status()
    assert st.air_c == pytest.approx(rig.model.air_c(), abs=tol)
    assert st.air_c == pytest.approx(25.0 + 30.0, abs=tol)
    assert (st.setpoint_c, st.target_c, st.running, st.phase) == (60.0, 60.0, True,
                                                                  Phase.HEATING)
    rig.clock.advance(1800.0)                    # long enough to settle
    st = c.status()
    assert st.air_c == pytest.approx(60.0, abs=0.01)
    assert st.phase is Phase.HOLDING
    c.set_setpoint(-20.0)
    rig.clock.advance(60.0)
    assert c.status().phase is Phase.COOLING
    assert c.air_temperature() == pytest.approx(rig.model.air_c(), abs=tol)
    c.close()


def test_run_stop_and_the_alarm_phase(rig: Rig) -> None:
    c = rig.open()
    c.run()
    assert rig.model.state().running and c.status().running
    c.stop()
    assert not rig.model.state().running
    assert c.status().phase is Phase.STOPPED
    c.run()
    rig.model.raise_alarm()
    st = c.status()
    assert st.phase is Phase.ALARM and st.alarms and st.running is False
    c.close()


@pytest.mark.parametrize("mode", ["setpoint", "stop"])
def test_safe_puts_the_chamber_in_its_safe_state(rig: Rig, mode: str) -> None:
    c = rig.open(replace(FAST, safe_mode=mode, safe_c=22.0))
    c.set_setpoint(80.0)
    c.run()
    outcome = c.safe()
    assert outcome.ok, outcome.detail
    state = rig.model.state()
    if mode == "setpoint":
        assert (outcome.action, outcome.setpoint_c, state.setpoint_c) == ("setpoint", 22.0, 22.0)
        assert state.running                      # left running: it drives the air to 22
        if rig.protocol == "scpi":                # the controller ramps: at the guard band
            assert state.ramp_rate_c_per_min == FAST.max_rate_c_per_min
    else:
        assert outcome.action == "stop" and not state.running
        assert state.setpoint_c == 80.0
    c.close()


def test_safe_reports_instead_of_raising_when_the_chamber_is_gone(rig: Rig) -> None:
    c = rig.open(FAST)
    rig.faults.set(refuse=True)
    rig.server.drop_connections()
    outcome = c.safe(timeout_s=2.0)
    assert not outcome.ok and "failed" in outcome.detail
    assert not c.available
    c.close()


def test_the_guard_band_refuses_before_anything_is_sent(rig: Rig) -> None:
    c = rig.open(replace(FAST, min_c=-40.0, max_c=85.0, max_rate_c_per_min=3.0))
    before = rig.faults.counters.requests
    for bad in (90.0, -41.0, float("nan")):
        with pytest.raises(ChamberLimitError):
            c.set_setpoint(bad)
    for bad_rate in (3.5, 0.0, -1.0):
        with pytest.raises((ChamberLimitError, ChamberUnsupported)):
            c.set_ramp_rate(bad_rate)
    assert rig.faults.counters.requests == before
    assert rig.model.state().setpoint_c == 25.0
    assert c.available
    c.close()


def test_a_value_the_controller_does_not_take_is_refused(rig: Rig) -> None:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, AirSpec(start_c=25.0, min_setpoint_c=0.0))
    server = start_server(rig.protocol, model, FaultControl())
    try:
        c = open_chamber(server.url, settings=FAST)
        with pytest.raises(ChamberRefused, match="setpoint"):
            c.set_setpoint(-10.0)             # within the station's range, not the controller's
        assert model.state().setpoint_c == 25.0
        assert c.available                    # a refusal is an answer
        c.set_setpoint(10.0)
        assert model.state().setpoint_c == 10.0
        model.raise_alarm()
        with pytest.raises(ChamberRefused):   # Modbus: exception 3; SCPI: readback says OFF
            c.run()                           # the controller keeps an alarmed chamber off
        assert c.stats.refusals == 2
        c.close()
    finally:
        server.stop()


def test_a_connection_dropped_mid_run_is_reopened_and_the_request_repeated(rig: Rig) -> None:
    c = rig.open()
    c.set_setpoint(40.0)
    c.run()
    rig.faults.drop_next()                    # the chamber hangs up on the next request
    c.set_setpoint(45.0)                      # ... which still gets there
    assert rig.model.state().setpoint_c == 45.0
    assert rig.availability == [True, False, True]
    assert (c.stats.connects, c.stats.disconnects) == (2, 1)
    rig.server.drop_connections()             # dropped between requests
    rig.clock.advance(120.0)
    assert c.status().air_c == pytest.approx(rig.model.air_c(), abs=RESOLUTION[rig.protocol])
    assert rig.availability == [True, False, True, False, True]
    assert c.stats.connects == 3 and c.available
    c.close()


def test_a_chamber_that_stays_away_pauses_and_reconnect_is_bounded(rig: Rig) -> None:
    c = rig.open(replace(FAST, reconnect_attempts=3))
    c.set_setpoint(50.0)
    rig.faults.set(refuse=True)               # the controller reboots: no service
    rig.server.drop_connections()
    with pytest.raises(ChamberLinkError):
        c.status()
    assert not c.available and c.last_error
    refused = rig.faults.counters.refused
    assert c.reconnect(timeout_s=5.0) is False  # three attempts, then it gives up for now
    assert rig.faults.counters.refused - refused == 3
    assert not c.available
    rig.faults.set(refuse=False)              # it is back
    assert c.reconnect(timeout_s=5.0) is True
    assert c.available and rig.availability[-2:] == [False, True]
    c.set_setpoint(55.0)                      # and the plan goes on
    assert rig.model.state().setpoint_c == 55.0
    c.close()


@pytest.mark.parametrize("kind", ["bytes", "values"])
def test_garbage_is_a_typed_error_and_the_driver_recovers(rig: Rig, kind: str) -> None:
    c = rig.open(FAST)
    c.set_setpoint(30.0)
    before = rig.model.state()
    for _ in range(3):
        rig.faults.garbage_next(1, kind)      # the next answer is garbage
        with pytest.raises(ChamberError) as info:
            c.status()
        assert isinstance(info.value, ChamberProtocolError | ChamberTimeout), info.value
        assert not c.available
        st = c.status()                       # a clean answer: available again
        assert c.available and st.target_c == 30.0
    if kind == "values":                      # well-formed, so always recognised as nonsense
        assert c.stats.protocol_errors == 3
    assert rig.model.state() == before
    c.close()


def test_a_chamber_that_never_answers_times_out_within_the_timeout(rig: Rig) -> None:
    c = rig.open(FAST)
    rig.faults.set(silent=True)
    with pytest.raises(ChamberTimeout) as info:  # a hang would be caught by the suite's timeout
        c.status(timeout_s=0.3)
    assert info.value.timeout_s == 0.3
    assert not c.available and c.stats.timeouts == 1 and c.stats.exchanges == 0
    c.close()
    with pytest.raises(ChamberTimeout):       # and it cannot even be opened
        open_chamber(rig.url, settings=FAST, timeout_s=0.3)


def test_nothing_listening_is_a_link_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for url in (f"modbus-tcp://127.0.0.1:{port}", f"scpi-tcp://127.0.0.1:{port}"):
        with pytest.raises(ChamberLinkError, match="cannot connect"):
            open_chamber(url, settings=FAST)
        c = open_chamber(url, settings=FAST, do_not_open=True)
        assert not c.available and c.reconnect(timeout_s=2.0) is False


def test_chamber_link_errors_are_also_the_standard_library_s(rig: Rig) -> None:
    """Code that knows only the standard library (a script around the station, a retry
    helper) catches a chamber that is away as ConnectionError and silence as TimeoutError."""
    c = rig.open(FAST)
    rig.faults.set(silent=True)
    with pytest.raises(TimeoutError) as late:
        c.status(timeout_s=0.3)
    assert isinstance(late.value, ChamberTimeout) and isinstance(late.value, ConnectionError)
    assert late.value.timeout_s == 0.3 and not c.available
    c.close()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConnectionError, match="cannot connect") as away:
        open_chamber(f"{rig.url.split('://')[0]}://127.0.0.1:{port}", settings=FAST)
    assert isinstance(away.value, ChamberLinkError) and not isinstance(away.value, TimeoutError)


def test_one_exchange_at_a_time_from_several_threads(rig: Rig) -> None:
    c = rig.open()
    errors: list[BaseException] = []

    def worker(k: int) -> None:
        try:
            for _ in range(5):
                c.set_setpoint(20.0 + k)
                assert c.status().air_c is not None
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors
    assert c.stats.disconnects == 0 and c.stats.protocol_errors == 0
    c.close()


def test_a_driver_bug_is_a_typed_error_not_a_crash(rig: Rig,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    c = rig.open()

    def broken(deadline: object) -> float:
        raise KeyError("bug")

    monkeypatch.setattr(c, "_read_air", broken)
    with pytest.raises(ChamberProtocolError, match="unexpected KeyError"):
        c.air_temperature()
    assert not c.available
    monkeypatch.undo()
    assert c.air_temperature() is not None and c.available
    c.close()


# -- protocol specifics ----------------------------------------------------------------------


def test_scpi_ramp_rate_is_set_and_survives_a_reconnect(rig: Rig) -> None:
    if rig.protocol != "scpi":
        c = rig.open()
        assert not c.capabilities.ramp_rate     # the default F4T map uses no ramp register
        with pytest.raises(ChamberUnsupported):
            c.set_ramp_rate(2.0)
        c.close()
        return
    c = rig.open()
    assert rig.model.state().ramp_rate_c_per_min is None   # RACTION OFF on connecting
    c.set_ramp_rate(2.0)
    assert rig.model.state().ramp_rate_c_per_min == 2.0
    c.set_setpoint(45.0)                                   # ramping: 10 min to get there
    rig.clock.advance(300.0)
    st = c.status()
    assert st.setpoint_c == pytest.approx(35.0, abs=0.01) and st.target_c == 45.0
    assert st.ramp_rate_c_per_min == 2.0
    rig.model.set_ramp_rate(None)                          # someone changes it meanwhile
    rig.server.drop_connections()
    c.status()                                             # reconnect puts it back
    assert rig.model.state().ramp_rate_c_per_min == 2.0
    c.close()


def test_modbus_ramp_register_and_int16_tenths_map() -> None:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, AirSpec(start_c=-5.0, max_rate_c_per_min=3.0))
    layout = ModbusLayout(value_type="int16", scale=10.0, setpoint=300, active_setpoint=-1,
                          process_value=100, run=200, ramp_rate=310, alarm=-1, units=-1)
    regs = RegisterMap(value_type="int16", scale=10.0, setpoint=300, active_setpoint=-1,
                       process_value=100, run=200, ramp_rate=310, alarm=-1, units=-1)
    server = start_server("modbus", model, FaultControl(), layout=layout)
    try:
        c = open_chamber(server.url, settings=replace(FAST, modbus=regs))
        assert c.capabilities.ramp_rate and not c.capabilities.alarms
        assert c.status().air_c == -5.0                    # signed tenths
        c.set_ramp_rate(1.5)
        assert model.state().ramp_rate_c_per_min == 1.5
        c.set_setpoint(-20.55)                             # rounded to the register's tenths
        assert model.state().setpoint_c == pytest.approx(-20.6)
        c.run()
        clock.advance(60.0)
        assert c.status().air_c == pytest.approx(round(model.air_c() * 10) / 10)
        c.close()
    finally:
        server.stop()


def test_the_units_must_be_celsius(rig: Rig) -> None:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, AirSpec(start_c=25.0))
    server = start_server(rig.protocol, model, FaultControl(), fahrenheit=True)
    try:
        if rig.protocol == "modbus":              # not ours to change: a clear refusal
            with pytest.raises(ChamberProtocolError, match="units"):
                open_chamber(server.url, settings=FAST)
        else:                                     # SCPI: this connection's units are set to C
            c = open_chamber(server.url, settings=FAST)
            assert c.status().air_c == pytest.approx(25.0)
            c.set_setpoint(30.0)
            assert model.state().setpoint_c == pytest.approx(30.0)
            c.close()
    finally:
        server.stop()


def test_the_driver_default_map_is_the_mock_f4t_layout() -> None:
    m = RegisterMap()
    for name in ("value_type", "word_order", "scale", "setpoint", "active_setpoint",
                 "process_value", "run", "ramp_rate", "alarm", "units"):
        assert getattr(m, name) == getattr(F4T_LAYOUT, name), name
