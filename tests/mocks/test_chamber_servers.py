"""The simulated chamber's servers, seen with plain clients: the registers and commands a real
F4T has, the model behind them, and every fault they can inject. Loopback only, ports
picked by the OS; the model runs on a manual clock."""

from __future__ import annotations

import json
import math
import socket
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymodbus.client import ModbusTcpClient
from pymodbus.pdu import ExceptionResponse

from mocks.chamber import AirSpec, ChamberModel, SimClock
from mocks.chamber_servers import (
    F4T_LAYOUT,
    FaultControl,
    ModbusChamberServer,
    ModbusLayout,
    ScpiChamberServer,
    split_address,
)
from mocks.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]


def f32(regs: list[int]) -> float:
    """Watlow F4T order: low word first."""
    return float(struct.unpack(">f", struct.pack(">HH", regs[1], regs[0]))[0])


def f32_regs(value: float) -> list[int]:
    hi, lo = struct.unpack(">HH", struct.pack(">f", value))
    return [lo, hi]


@pytest.fixture
def chamber() -> tuple[SimClock, ChamberModel]:
    clock = SimClock(manual=True)
    return clock, ChamberModel(clock, AirSpec(start_c=25.0, max_rate_c_per_min=3.0))


@pytest.fixture
def modbus(chamber: tuple[SimClock, ChamberModel]) -> Iterator[tuple[ModbusChamberServer,
                                                                     ModbusTcpClient]]:
    server = ModbusChamberServer(chamber[1], faults=FaultControl()).start()
    client = ModbusTcpClient("127.0.0.1", port=server.port, timeout=2, retries=0)
    assert client.connect()
    yield server, client
    client.close()
    server.stop()


class Line:
    """A raw SCPI client: one line out, one line (or nothing) back."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2)
        self.buf = b""

    def send(self, line: str) -> None:
        self.sock.sendall(line.encode() + b"\n")

    def ask(self, line: str, timeout: float = 2.0) -> bytes:
        self.send(line)
        self.sock.settimeout(timeout)
        while b"\n" not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        out, self.buf = self.buf.split(b"\n", 1)
        return out

    def sync(self) -> None:
        """Settings get no answer: a query's answer proves the lines before it were done."""
        assert self.ask("*IDN?").startswith(b"Watlow")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def scpi(chamber: tuple[SimClock, ChamberModel]) -> Iterator[tuple[ScpiChamberServer, Line]]:
    server = ScpiChamberServer(chamber[1], faults=FaultControl()).start()
    line = Line(server.port)
    yield server, line
    line.close()
    server.stop()


# -- Modbus -------------------------------------------------------------------------------


def test_modbus_serves_the_f4t_registers_from_the_model(
        chamber: tuple[SimClock, ChamberModel],
        modbus: tuple[ModbusChamberServer, ModbusTcpClient]) -> None:
    clock, model = chamber
    server, c = modbus
    assert c.read_holding_registers(6730, count=1, device_id=1).registers == [15]  # °C
    assert f32(c.read_holding_registers(2820, count=2, device_id=1).registers) == 25.0
    assert not c.write_registers(2782, f32_regs(85.0), device_id=1).isError()
    assert model.state().setpoint_c == 85.0
    assert c.read_holding_registers(16594, count=1, device_id=1).registers == [62]  # off
    assert not c.write_register(16594, 63, device_id=1).isError()                   # on
    assert model.state().running
    clock.advance(600.0)
    air = f32(c.read_holding_registers(2820, count=2, device_id=1).registers)
    assert air == pytest.approx(model.air_c(), abs=1e-4)
    assert air == pytest.approx(25.0 + 30.0, abs=1e-4)  # 10 min at 3 °C/min
    assert f32(c.read_holding_registers(2810, count=2, device_id=1).registers) == 85.0
    assert c.read_holding_registers(1356, count=1, device_id=1).registers == [61]  # no alarm
    model.raise_alarm(8, "alarm low")
    assert c.read_holding_registers(1356, count=1, device_id=1).registers == [8]
    assert c.read_holding_registers(16594, count=1, device_id=1).registers == [62]


def test_modbus_refuses_what_a_controller_refuses(
        chamber: tuple[SimClock, ChamberModel],
        modbus: tuple[ModbusChamberServer, ModbusTcpClient]) -> None:
    _, model = chamber
    _, c = modbus
    codes = {
        "write the process value": c.write_registers(2820, f32_regs(1.0), device_id=1),
        "setpoint out of range": c.write_registers(2782, f32_regs(500.0), device_id=1),
        "half a float": c.write_register(2782, 0, device_id=1),
        "run neither on nor off": c.write_register(16594, 1, device_id=1),
        "unmapped register": c.read_holding_registers(100, count=1, device_id=1),
    }
    got = {k: v.exception_code for k, v in codes.items() if isinstance(v, ExceptionResponse)}
    assert got == {"write the process value": 2, "setpoint out of range": 3,
                   "half a float": 2, "run neither on nor off": 3, "unmapped register": 2}
    assert model.state().setpoint_c == 25.0 and not model.state().running


def test_modbus_int16_tenths_layout(chamber: tuple[SimClock, ChamberModel]) -> None:
    clock, model = chamber
    layout = ModbusLayout(value_type="int16", scale=10.0, setpoint=300, active_setpoint=-1,
                          process_value=100, run=200, alarm=-1, units=-1)
    with ModbusChamberServer(model, layout=layout) as server:
        c = ModbusTcpClient("127.0.0.1", port=server.port, timeout=2, retries=0)
        assert c.connect()
        assert not c.write_register(300, (-205) & 0xFFFF, device_id=1).isError()
        assert model.state().setpoint_c == -20.5
        assert c.read_holding_registers(100, count=1, device_id=1).registers == [250]
        c.close()


def test_modbus_faults_drop_garbage_silence_and_refusal(
        chamber: tuple[SimClock, ChamberModel]) -> None:
    _, model = chamber
    faults = FaultControl(drop_after=3, seed=1)
    with ModbusChamberServer(model, faults=faults) as server:
        raw = socket.create_connection(("127.0.0.1", server.port), timeout=2)
        request = struct.pack(">HHHBBHH", 1, 0, 6, 1, 3, 2820, 2)
        for _ in range(2):
            raw.sendall(request)
            assert len(raw.recv(256)) == 13                   # MBAP + 03 04 + 4 bytes
        raw.sendall(request)                                   # the 3rd: dropped
        assert raw.recv(256) == b""
        raw.close()
        assert faults.counters.drops == 1

        faults.set(drop_after=0)
        faults.garbage_next(1, "values")
        c = ModbusTcpClient("127.0.0.1", port=server.port, timeout=1, retries=0)
        assert c.connect()
        assert math.isnan(f32(c.read_holding_registers(2820, count=2, device_id=1).registers))
        assert f32(c.read_holding_registers(2820, count=2, device_id=1).registers) == 25.0
        c.close()

        faults.set(silent=True)
        raw = socket.create_connection(("127.0.0.1", server.port), timeout=0.3)
        raw.sendall(request)
        with pytest.raises(TimeoutError):
            raw.recv(256)
        raw.close()
        faults.set(silent=False, refuse=True)
        raw = socket.create_connection(("127.0.0.1", server.port), timeout=2)
        try:
            assert raw.recv(256) == b""
        except ConnectionResetError:
            pass
        raw.close()
        assert faults.counters.refused == 1 and faults.counters.muted == 1


# -- SCPI ---------------------------------------------------------------------------------


def test_scpi_answers_the_f4t_commands_from_the_model(
        chamber: tuple[SimClock, ChamberModel],
        scpi: tuple[ScpiChamberServer, Line]) -> None:
    clock, model = chamber
    server, ln = scpi
    assert ln.ask("*IDN?").startswith(b"Watlow Electric,")
    assert ln.ask(":UNIT:TEMPERATURE?") == b"C"
    assert float(ln.ask(":SOURCE:CLOOP1:PVALUE?")) == 25.0
    ln.send(":SOURCE:CLOOP1:SPOINT 85.0")          # a setting: no answer ...
    assert float(ln.ask(":SOURCE:CLOOP1:SPOINT?")) == 85.0   # ... so the next line is this
    assert ln.ask(":OUTPUT1:STATE?") == b"OFF"
    ln.send(":OUTPUT1:STATE ON")
    assert ln.ask(":output1:state?") == b"ON"      # any case
    assert model.state().running
    clock.advance(600.0)
    assert float(ln.ask(":SOURCE:CLOOP1:PVALUE?")) == pytest.approx(model.air_c(), abs=0.01)
    assert ln.ask(":SOURCE:CLOOP1:ERROR?") == b"NONE"
    model.raise_alarm()
    assert ln.ask(":SOURCE:CLOOP1:ERROR?") == b"ERROR"
    assert ln.ask(":OUTPUT1:STATE?") == b"OFF"


def test_scpi_ramp_units_and_ignored_commands(chamber: tuple[SimClock, ChamberModel],
                                              scpi: tuple[ScpiChamberServer, Line]) -> None:
    clock, model = chamber
    server, ln = scpi
    ln.send(":SOURCE:CLOOP1:RSCALE MINUTES")
    ln.send(":SOURCE:CLOOP1:RRATE 2.0")
    ln.sync()
    assert model.state().ramp_rate_c_per_min is None      # RACTION is still OFF
    ln.send(":SOURCE:CLOOP1:RACTION SETPOINT")
    ln.sync()
    assert model.state().ramp_rate_c_per_min == 2.0
    ln.send(":SOURCE:CLOOP1:RSCALE HOURS")                 # 2 per hour now
    ln.sync()
    assert model.state().ramp_rate_c_per_min == pytest.approx(2.0 / 60.0)
    ln.send(":UNIT:TEMPERATURE F")
    assert float(ln.ask(":SOURCE:CLOOP1:PVALUE?")) == pytest.approx(77.0)   # 25 °C
    ln.send(":SOURCE:CLOOP1:SPOINT 212")
    ln.sync()
    assert model.state().setpoint_c == pytest.approx(100.0)
    ln.send(":UNIT:TEMPERATURE C")
    for bad in (":SOURCE:CLOOP1:SPOINT hot", ":SOURCE:CLOOP1:SPOINT 900", ":SYSTEM:BOGUS 1",
                ":SOURCE:CLOOP2:PVALUE?"):
        ln.send(bad)
    assert float(ln.ask(":SOURCE:CLOOP1:PVALUE?")) == 25.0    # nothing answered the junk
    assert model.state().setpoint_c == pytest.approx(100.0)
    assert len(server.ignored) == 4


def test_scpi_faults(chamber: tuple[SimClock, ChamberModel]) -> None:
    _, model = chamber
    faults = FaultControl(seed=5)
    with ScpiChamberServer(model, faults=faults) as server:
        ln = Line(server.port)
        faults.garbage_next(1, "bytes")
        junk = ln.ask("*IDN?")
        assert not junk.startswith(b"Watlow")
        faults.garbage_next(1, "values")
        assert ln.ask(":SOURCE:CLOOP1:PVALUE?") == b"nan"
        faults.drop_next()
        with pytest.raises(ConnectionError):
            ln.ask("*IDN?")
        ln.close()
        faults.set(silent=True)
        ln = Line(server.port)
        with pytest.raises(TimeoutError):
            ln.ask("*IDN?", timeout=0.3)
        ln.close()
        assert (faults.counters.garbage, faults.counters.drops, faults.counters.muted) == (2, 1, 1)


def test_split_address() -> None:
    assert split_address("127.0.0.1:0") == ("127.0.0.1", 0)
    assert split_address("[::1]:502") == ("::1", 502)
    for bad in ("localhost", ":5", "h:99999", "h:x"):
        with pytest.raises(ConfigError):
            split_address(bad)
    assert F4T_LAYOUT.process_value == 2820


def test_python_m_mocks_chamber_prints_its_urls_and_serves_them() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocks", "chamber", "--modbus", "127.0.0.1:0",
         "--text", "127.0.0.1:0", "--json", "--speed", "60", "--exit-on-stdin-eof"],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdin is not None
        info = json.loads(proc.stdout.readline())
        assert proc.stdout.readline().strip() == "ready"
        assert info["speed"] == 60.0
        assert info["modbus"].startswith("modbus-tcp://127.0.0.1:")
        assert info["text"].startswith("scpi-tcp://127.0.0.1:")
        port = int(info["text"].split(":")[2].split("?")[0])
        ln = Line(port)
        assert ln.ask("*IDN?").startswith(b"Watlow")
        ln.close()
        mport = int(info["modbus"].split(":")[2].split("?")[0])
        c = ModbusTcpClient("127.0.0.1", port=mport, timeout=2, retries=0)
        assert c.connect()
        assert f32(c.read_holding_registers(2820, count=2, device_id=1).registers) == 23.0
        c.close()
        proc.stdin.close()
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
