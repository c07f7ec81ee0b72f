"""Serial boards on real ptys, driven by an independent client: pyserial + udsoncan.

The client side here shares nothing with the board but the protocol package's
framing: a small udsoncan connection over pyserial and ``FrameDecoder``. The
fleet runs on a manual SimClock, so sample counts depend on how far the test
moves simulated time, never on how fast the machine is.
"""

from __future__ import annotations

import os
import struct
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial
from udsoncan.client import Client
from udsoncan.connections import BaseConnection
from udsoncan.exceptions import NegativeResponseException, TimeoutException
from udsoncan.typing import ClientConfig

from firmware_protocol.errors import MessageError
from firmware_protocol.framing import FrameDecoder, encode_frame
from firmware_protocol.messages import RawSample, Status, UdsPayload, decode_payload, uds_payload
from firmware_protocol.nvm import ERASED, select_boot_slot
from firmware_protocol.services import CommitResult, Identity, NvmStatus, VerifyResult
from mocks.chamber import SimClock
from mocks.faults import FaultConfig
from mocks.fleet import Fleet, FleetConfig


class SerialUdsConnection(BaseConnection):
    """udsoncan over a UART with SPEC §1 framing; samples are kept aside for the test."""

    def __init__(self, path: str, name: str = "pty") -> None:
        super().__init__(name)
        self.path = path
        self.port: serial.Serial | None = None
        self.decoder = FrameDecoder()
        self.uds: deque[bytes] = deque()
        self.samples: list[RawSample] = []
        self.bad_payloads = 0

    def open(self) -> SerialUdsConnection:
        self.port = serial.Serial(self.path, baudrate=115200, timeout=0.02, write_timeout=1.0)
        return self

    def close(self) -> None:
        if self.port is not None:
            self.port.close()
        self.port = None

    def is_open(self) -> bool:
        return self.port is not None and self.port.is_open

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        assert self.port is not None
        self.port.write(encode_frame(uds_payload(payload)))
        self.port.flush()

    def pump(self) -> None:
        """Read what is there (at most one read timeout of waiting) and decode it."""
        assert self.port is not None
        data = self.port.read(max(1, self.port.in_waiting))
        for payload in self.decoder.feed_payloads(data):
            try:
                msg = decode_payload(payload)
            except MessageError:
                self.bad_payloads += 1
                continue
            if isinstance(msg, UdsPayload):
                self.uds.append(msg.data)
            else:
                self.samples.append(msg)

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        deadline = time.monotonic() + (2.0 if timeout is None else timeout)
        while not self.uds:
            if time.monotonic() > deadline:
                raise TimeoutException(f"no UDS response within {timeout} s")
            self.pump()
        return self.uds.popleft()

    def empty_rxqueue(self) -> None:
        self.uds.clear()

    def collect(self, n: int, timeout: float = 5.0) -> list[RawSample]:
        deadline = time.monotonic() + timeout
        while len(self.samples) < n and time.monotonic() < deadline:
            self.pump()
        return self.samples


@pytest.fixture
def fleet(tmp_path: Path) -> Iterator[Fleet]:
    cfg = FleetConfig(n_serial=2, seed=11, clock=SimClock(manual=True), rundir=tmp_path,
                      stall_window_s=(0.2, 0.2))
    with Fleet(cfg) as f:
        yield f


@pytest.fixture
def connect(fleet: Fleet, secret: bytes,
            client_config: Callable[..., ClientConfig]) -> Iterator[Callable[[int], Client]]:
    clients: list[Client] = []

    def make(index: int) -> Client:
        info = fleet.boards[index]
        conn = SerialUdsConnection(info.url)
        client = Client(conn, config=client_config(secret, info.uid))
        client.open()
        clients.append(client)
        return client

    yield make
    for c in clients:
        c.close()


def _conn(client: Client) -> SerialUdsConnection:
    conn = client.conn
    assert isinstance(conn, SerialUdsConnection)
    return conn


def _routine(client: Client, routine: int, data: bytes | None = None) -> bytes:
    """Start a routine; its status record (the bytes after ``71 01 <id>``)."""
    resp = client.start_routine(routine, data=data)
    assert resp is not None and resp.service_data is not None
    record = resp.service_data.routine_status_record
    assert isinstance(record, bytes)
    return record


def _read(client: Client, did: int) -> bytes:
    value = client.read_data_by_identifier_first(did)
    assert isinstance(value, bytes)
    return value


def _status(client: Client) -> NvmStatus:
    return NvmStatus.decode(_read(client, 0xF1A0))


def _reset(client: Client) -> None:
    client.ecu_reset(1)
    time.sleep(0.15)  # SPEC §5.4: the board answers again within 100 ms


def _transaction(client: Client, record: bytes) -> CommitResult:
    client.change_session(3)
    client.unlock_security_access(1)
    client.write_data_by_identifier(0xF1B0, record)
    return CommitResult.decode(_routine(client, 0x0201))


def _start_stream(client: Client, rate: int = 100) -> None:
    client.start_routine(0x0200, data=struct.pack("<H", rate))


def _advance(fleet: Fleet, seconds: float, step: float = 0.1) -> None:
    """Move simulated time in steps, letting the I/O thread tick in between."""
    t = 0.0
    while t < seconds - 1e-9:
        fleet.clock.advance(step)
        t += step
        time.sleep(0.01)


def _drain(conn: SerialUdsConnection, quiet_s: float = 0.3) -> int:
    """Read until nothing has come for ``quiet_s``; the number of samples held."""
    last_change = time.monotonic()
    n = len(conn.samples)
    while time.monotonic() - last_change < quiet_s:
        conn.pump()
        if len(conn.samples) != n:
            n = len(conn.samples)
            last_change = time.monotonic()
    return n


def test_identity_over_the_stable_path(fleet: Fleet, connect: Callable[[int], Client]) -> None:
    info = fleet.boards[0]
    assert Path(info.url).is_symlink()
    assert os.path.realpath(info.url) == info.pty and info.pty.startswith("/dev/pts/")
    client = connect(0)
    ident = Identity.decode(_read(client, 0xF180))
    assert ident.uid == info.uid and ident.serial == info.serial == "IMU-S0001"
    assert ident.protocol_version == 0x0101 and ident.node_id == 0
    assert _read(client, 0xF18C).rstrip(b"\0") == b"IMU-S0001"
    other = Identity.decode(_read(connect(1), 0xF180))
    assert other.uid != ident.uid and other.serial == "IMU-S0002"


def test_wrong_key_refused_then_lockout(fleet: Fleet, connect: Callable[[int], Client]) -> None:
    client = connect(0)
    client.change_session(3)
    for expected in (0x35, 0x35, 0x36):
        client.request_seed(1)
        with pytest.raises(NegativeResponseException) as exc:
            client.send_key(2, bytes(16))
        assert exc.value.response.code == expected
    with pytest.raises(NegativeResponseException) as exc:
        client.request_seed(1)
    assert exc.value.response.code == 0x37
    with pytest.raises(NegativeResponseException) as exc:
        client.write_data_by_identifier(0xF1B0, bytes(len(ERASED)))
    assert exc.value.response.code == 0x33
    assert fleet.firmware(0).counters.nrc_sent[0x35] == 2


def test_nvm_write_commit_readback_reset(fleet: Fleet, connect: Callable[[int], Client],
                                         make_record: Callable[..., bytes]) -> None:
    info = fleet.boards[1]
    assert info.truth is not None
    client = connect(1)
    assert _status(client).slot_valid == (False, False)
    record = make_record(info.uid, 1, info.truth)
    assert _transaction(client, record) == CommitResult(slot=0, sequence=1)
    assert _read(client, 0xF1A1) == record  # byte-for-byte readback
    verify = VerifyResult.decode(_routine(client, 0x0202, b"\x00"))
    assert verify.valid and verify.sequence == 1
    assert verify.crc32 == struct.unpack("<I", record[-4:])[0]
    _reset(client)
    status = _status(client)
    assert status.active_slot == 0 and status.slot_seq == (1, 0) and status.write_count == 1
    assert _read(client, 0xF1A3) == record
    _start_stream(client)
    _advance(fleet, 0.5)
    samples = _conn(client).collect(40)
    assert samples and all(s.status & Status.COMPENSATED for s in samples)


def test_torn_write_keeps_old_calibration(fleet: Fleet, connect: Callable[[int], Client],
                                          make_record: Callable[..., bytes]) -> None:
    info = fleet.boards[1]
    assert info.truth is not None
    client = connect(1)
    old = make_record(info.uid, 1, info.truth)
    _transaction(client, old)
    _reset(client)
    fleet.set_faults(1, FaultConfig(brownout=1))
    client.change_session(3)
    client.unlock_security_access(1)
    client.write_data_by_identifier(0xF1B0, make_record(info.uid, 2, info.truth))
    client.set_config("p2_timeout", 0.3)
    with pytest.raises(TimeoutException):
        client.start_routine(0x0201)  # power lost mid-write: no answer
    client.set_config("p2_timeout", 1.0)
    time.sleep(0.1)  # the board is dark for 0.2 s after the brownout, then boots
    status = _status(client)
    assert status.active_slot == 0 and status.slot_valid == (True, False)
    assert status.slot_seq == (1, 0)
    slot_b = _read(client, 0xF1A2)
    assert select_boot_slot(_read(client, 0xF1A1), slot_b, info.uid) == 0
    assert _read(client, 0xF1A3) == old
    _reset(client)
    assert _status(client).active_slot == 0
    assert fleet.firmware(1).counters.brownouts == 1


def test_sample_stream_has_increasing_seq(fleet: Fleet,
                                          connect: Callable[[int], Client]) -> None:
    client = connect(0)
    _start_stream(client, rate=100)
    _advance(fleet, 1.0)
    samples = _conn(client).collect(101)
    seqs = [s.seq for s in samples]
    assert len(seqs) >= 101
    assert seqs[:101] == list(range(101))
    t_us = [s.t_us for s in samples[:101]]
    assert all(b - a == 10_000 for a, b in zip(t_us, t_us[1:], strict=False))
    assert all(s.status & Status.NO_CAL for s in samples)


def test_corrupt_link_counts_errors_and_recovers(fleet: Fleet,
                                                 connect: Callable[[int], Client]) -> None:
    client = connect(0)
    conn = _conn(client)
    _start_stream(client, rate=100)
    fleet.set_faults(0, FaultConfig(corrupt=0.05))
    _advance(fleet, 2.0)
    conn.collect(10**9, timeout=0.5)
    damaged = conn.decoder.stats.errors
    good_during = len(conn.samples)
    assert damaged > 0 and good_during > 0
    fleet.set_faults(0, FaultConfig())
    _advance(fleet, 1.0)
    before = len(conn.samples)
    conn.collect(before + 90, timeout=3.0)
    tail = conn.samples[before:]
    assert len(tail) >= 90
    assert all(b.seq > a.seq for a, b in zip(tail, tail[1:], strict=False))
    assert conn.decoder.stats.crc > 0
    # the link still serves requests once the line is clean
    assert Identity.decode(_read(client, 0xF180)).uid == fleet.boards[0].uid


def test_stall_then_frames_again(fleet: Fleet, connect: Callable[[int], Client]) -> None:
    client = connect(0)
    conn = _conn(client)
    _start_stream(client, rate=100)
    fleet.set_faults(0, FaultConfig(stall=0.5))  # starts 0.2 s after it is set
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and fleet.firmware(0).counters.stalls == 0:
        fleet.clock.advance(0.05)
        time.sleep(0.02)
        conn.pump()
    for _ in range(40):  # ~1 s real, 2 s simulated
        fleet.clock.advance(0.05)
        time.sleep(0.02)
        conn.pump()
    _drain(conn, 0.1)
    seqs = [s.seq for s in conn.samples]
    jumps = [(a, b) for a, b in zip(conn.samples, conn.samples[1:], strict=False)
             if b.seq - a.seq > 1]
    assert fleet.firmware(0).counters.stalls == 1
    assert len(jumps) == 1 and jumps[0][1].status & Status.OVERRUN
    assert seqs == sorted(seqs)
    assert Identity.decode(_read(client, 0xF180)).uid == fleet.boards[0].uid


def test_unplug_replug_keeps_the_stable_name(fleet: Fleet, secret: bytes,
                                             client_config: Callable[..., ClientConfig]) -> None:
    info = fleet.boards[0]
    port = serial.Serial(info.url, timeout=0.1)
    fleet.unplug(0, 0.4)
    assert not Path(info.url).exists()
    with pytest.raises(serial.SerialException):
        for _ in range(20):
            port.read(1)
    port.close()
    deadline = time.monotonic() + 3.0
    while not Path(info.url).exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert Path(info.url).exists() and fleet.pty_path(0) == os.path.realpath(info.url)
    conn = SerialUdsConnection(info.url)
    with Client(conn, config=client_config(secret, info.uid)) as client:
        assert Identity.decode(_read(client, 0xF180)).uid == info.uid
    assert fleet.link(0).stats.unplugs == 1


def test_host_that_does_not_read_gets_overrun(fleet: Fleet,
                                              connect: Callable[[int], Client]) -> None:
    client = connect(0)
    conn = _conn(client)
    _start_stream(client, rate=1000)
    _advance(fleet, 8.0, step=0.5)  # 8000 samples ≈ 208 KB, far more than pty + buffer
    n_before = _drain(conn)
    assert 0 < n_before < 8000
    # the first sample the board gets out after its buffer emptied carries OVERRUN
    _advance(fleet, 0.1)
    _drain(conn)
    samples = conn.samples
    assert len(samples) > n_before
    seqs = [s.seq for s in samples]
    assert seqs == sorted(seqs)
    gaps = [(b.seq - a.seq - 1, b) for a, b in zip(samples, samples[1:], strict=False)
            if b.seq - a.seq != 1]
    assert gaps and all(after.status & Status.OVERRUN for _, after in gaps)
    assert sum(1 for s in samples if s.status & Status.OVERRUN) == len(gaps)
    dropped = fleet.link(0).stats.samples_dropped  # type: ignore[union-attr]
    assert dropped > 0
    assert sum(n for n, _ in gaps) == dropped + fleet.firmware(0).counters.samples_dropped
    # the client still works afterwards
    assert Identity.decode(_read(client, 0xF180)).uid == fleet.boards[0].uid


def test_nvm_survives_a_fleet_restart(tmp_path: Path, secret: bytes,
                                      client_config: Callable[..., ClientConfig],
                                      make_record: Callable[..., bytes]) -> None:
    cfg = FleetConfig(n_serial=1, seed=23, clock=SimClock(manual=True), rundir=tmp_path)
    with Fleet(cfg) as first:
        info = first.boards[0]
        assert info.truth is not None
        record = make_record(info.uid, 1, info.truth)
        with Client(SerialUdsConnection(info.url), config=client_config(secret, info.uid)) as c:
            _transaction(c, record)
    with Fleet(cfg) as second:
        again = second.boards[0]
        assert again.uid == info.uid and again.url == info.url
        line = again.describe()
        assert line.startswith(f"serial0  {again.url} ({again.pty})  uid={info.uid.hex()}")
        assert line.endswith("serial=IMU-S0001")
        with Client(SerialUdsConnection(again.url), config=client_config(secret, again.uid)) as c:
            status = _status(c)
            assert status.active_slot == 0 and status.slot_seq == (1, 0)
            assert status.write_count == 1
            assert _read(c, 0xF1A3) == record
