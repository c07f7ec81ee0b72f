"""The links keep to their physical rate: UART bytes at baud / 10, CAN bits at the bitrate.

Every test here runs the fleet on a clock of its own (``Fleet.start(thread=False)``
and ``Fleet.step(now)`` with a made-up ``now``; the simulated clock follows the same
made-up time), so what is asserted is the fleet's own accounting of the wire against
that time, byte and bit counts, never how fast this machine is.
"""

from __future__ import annotations

import os
import tty
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from firmware_protocol.framing import FrameDecoder, encode_frame
from firmware_protocol.messages import (
    CanSampleAssembler,
    RawSample,
    Status,
    UdsPayload,
    decode_payload,
    uds_payload,
)
from firmware_protocol.nvm import RECORD_SIZE
from mocks.can_link import ERROR_FRAME_BITS, CanBoardLink
from mocks.chamber import SimClock
from mocks.errors import ConfigError
from mocks.fleet import Fleet, FleetConfig
from mocks.serial_link import SerialBoardLink
from mocks.wire import CAN_SAMPLE_BITS, can_frame_bits

from .conftest import pty_delivered

START_STREAM = b"\x31\x01\x02\x00"


class FakeTime:
    """The wall clock of a test: the fleet's links and its simulated clock read it."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Host:
    """The station's end of one pty: raw, non-blocking, everything it read kept."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.decoder = FrameDecoder()
        self.bytes_read = 0
        self.samples: list[RawSample] = []
        self.responses: list[tuple[float, bytes]] = []

    def read(self, now: float) -> None:
        while True:
            try:
                data = os.read(self.fd, 65536)
            except BlockingIOError:
                return
            if not data:
                return
            self.bytes_read += len(data)
            for payload in self.decoder.feed_payloads(data):
                msg = decode_payload(payload)
                if isinstance(msg, UdsPayload):
                    self.responses.append((now, msg.data))
                else:
                    self.samples.append(msg)

    def send(self, request: bytes) -> int:
        frame = encode_frame(uds_payload(request))
        os.write(self.fd, frame)
        return len(frame)

    def close(self) -> None:
        os.close(self.fd)


def _serial_fleet(tmp_path: Path, fake: FakeTime, speed: float, baud: int) -> Fleet:
    clock = SimClock(speed, real_clock=fake)
    return Fleet(FleetConfig(n_serial=1, seed=5, clock=clock, baud=baud,
                             rundir=tmp_path)).start(thread=False)


def _run(fleet: Fleet, fake: FakeTime, seconds: float, step: float,
         hosts: list[Host] | None = None, check: object = None) -> None:
    end = fake.t + seconds
    while fake.t < end - 1e-9:
        fake.t += step
        fleet.step(fake.t)
        for h in hosts or []:
            h.read(fake.t)
        if callable(check):
            check()


@pytest.fixture
def fake() -> FakeTime:
    return FakeTime()


@pytest.fixture
def uart(tmp_path: Path, fake: FakeTime) -> Iterator[tuple[Fleet, Host]]:
    fleet = _serial_fleet(tmp_path, fake, speed=10.0, baud=115_200)
    host = Host(fleet.boards[0].url)
    try:
        yield fleet, host
    finally:
        host.close()
        fleet.stop()


def _gaps(samples: list[RawSample]) -> list[tuple[int, RawSample]]:
    return [(b.seq - a.seq - 1, b) for a, b in zip(samples, samples[1:], strict=False)
            if b.seq - a.seq != 1]


def test_uart_carries_at_most_baud_over_10_and_at_max_rate_loses_nothing(
        uart: tuple[Fleet, Host], fake: FakeTime) -> None:
    fleet, host = uart
    link = fleet.link(0)
    assert isinstance(link, SerialBoardLink)
    rate = fleet.boards[0].max_rate
    assert rate == fleet.firmware(0).identity.max_rate == 44  # 443 samples/s at x10
    pty_delivered(link, host.send(START_STREAM + rate.to_bytes(2, "little")))
    bytes_per_s = 115_200 / 10

    def bounded() -> None:
        wire = link.tx_wire
        assert host.bytes_read == wire.carried  # what reached the pty is what the wire carried
        if wire.started is not None:
            assert wire.carried <= bytes_per_s * (fake.t - wire.started) + 1e-6

    _run(fleet, fake, 3.0, 0.005, [host], bounded)
    wire = link.tx_wire
    assert wire.started is not None
    # the stream (44 Hz x 10 = 440 samples/s, 99 % of the wire) keeps the wire busy...
    assert wire.carried >= bytes_per_s * (fake.t - wire.started) * 0.97
    # ...and nothing is lost: every sample arrives, in order, without OVERRUN
    assert len(host.samples) >= 440 * 3 * 0.97
    assert _gaps(host.samples) == []
    assert not any(s.status & Status.OVERRUN for s in host.samples)
    assert link.stats.samples_dropped == 0 and fleet.loop_errors == 0


def test_host_bytes_reach_the_board_at_the_wire_rate(uart: tuple[Fleet, Host],
                                                     fake: FakeTime) -> None:
    """A 648-byte record (refused: default session) is handled only once its last byte
    would have arrived at 115,200 baud, and the answer to a slot read takes its wire time."""
    fleet, host = uart
    fw = fleet.firmware(0)
    link = fleet.link(0)
    assert isinstance(link, SerialBoardLink)
    t0 = fake.t
    n = host.send(b"\x2e\xf1\xb0" + bytes(RECORD_SIZE))
    assert n > 650
    pty_delivered(link, n)
    arrives = t0 + n * 10 / 115_200  # 57 ms
    handled_at = None
    while fake.t < t0 + 0.2:
        fake.t += 0.001
        fleet.step(fake.t)
        host.read(fake.t)
        if handled_at is None and fw.counters.requests:
            handled_at = fake.t
    # the fleet reads the bytes at its first step after the write (1 ms here)
    assert handled_at is not None and arrives <= handled_at <= arrives + 0.003
    assert [r for _, r in host.responses] == [b"\x7f\x2e\x7f"]
    # the host's burst: five such frames at once; the board gets them one wire time apart
    burst = sum(host.send(b"\x2e\xf1\xb0" + bytes(RECORD_SIZE)) for _ in range(5))
    pty_delivered(link, burst)
    t1 = fake.t
    _run(fleet, fake, 0.15, 0.001, [host])
    assert fw.counters.requests == 1 + int(0.15 * 115_200 / 10 / n)  # 2 more in 150 ms
    assert link.rx_wire.carried <= 115_200 / 10 * (fake.t - t1) + n + 1
    # a slot read: 651 bytes of answer take their time on the wire back
    _run(fleet, fake, 0.5, 0.001, [host])
    host.responses.clear()
    t2 = fake.t
    pty_delivered(link, host.send(b"\x22\xf1\xa1"))
    _run(fleet, fake, 0.2, 0.001, [host])
    (got_at, resp), = host.responses
    assert resp[:3] == b"\x62\xf1\xa1" and len(resp) == 3 + RECORD_SIZE
    assert got_at >= t2 + len(encode_frame(uds_payload(resp))) * 10 / 115_200


def test_overloaded_uart_drops_whole_samples_with_overrun(uart: tuple[Fleet, Host],
                                                          fake: FakeTime) -> None:
    fleet, host = uart
    link = fleet.link(0)
    assert isinstance(link, SerialBoardLink)
    pty_delivered(link, host.send(START_STREAM + (44).to_bytes(2, "little")))
    _run(fleet, fake, 0.5, 0.005, [host])
    fleet.clock.set_speed(30.0)  # the board now offers 3x what its port carries
    _run(fleet, fake, 2.0, 0.005, [host])
    fleet.clock.set_speed(5.0)  # half the load: the full buffer drains
    _run(fleet, fake, 2.0, 0.005, [host])
    samples = host.samples
    gaps = _gaps(samples)
    assert gaps and all(after.status & Status.OVERRUN for _, after in gaps)
    assert sum(1 for s in samples if s.status & Status.OVERRUN) == len(gaps)
    assert sum(n for n, _ in gaps) == link.stats.samples_dropped > 1000
    assert fleet.firmware(0).counters.samples_dropped == 0  # the port dropped, not the board
    assert host.bytes_read - host.decoder.buffered == 26 * len(samples) + sum(
        len(encode_frame(uds_payload(r))) + 1 for _, r in host.responses)  # whole frames only
    # (+1: a v1.1 board follows each UDS frame with a second delimiter, SPEC §1)
    assert host.bytes_read <= 115_200 / 10 * (fake.t - (link.tx_wire.started or 0)) + 1e-6
    # the port is honest again once the board offers less than it carries: a clean tail
    tail = samples[-150:]
    assert _gaps(tail) == [] and not any(s.status & Status.OVERRUN for s in tail[1:])


# -- CAN -----------------------------------------------------------------------------------


class CanHost:
    """The station's side of a virtual bus: every frame it sees, samples per node."""

    def __init__(self, channel: str, nodes: int) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.asm = {n: CanSampleAssembler(n) for n in range(1, nodes + 1)}
        self.samples: dict[int, list[RawSample]] = {n: [] for n in self.asm}
        self.frames = 0
        self.other: list[can.Message] = []

    def read(self) -> None:
        while (msg := self.bus.recv(timeout=0)) is not None:
            self.frames += 1
            node = msg.arbitration_id & 0x3F
            asm = self.asm.get(node)
            if asm is not None and msg.arbitration_id < 0x600:
                s = asm.feed(msg.arbitration_id, bytes(msg.data))
                if s is not None:
                    self.samples[node].append(s)
            else:
                self.other.append(msg)

    def send(self, arb: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def close(self) -> None:
        self.bus.shutdown()


@pytest.fixture
def can_fleet(tmp_path: Path, fake: FakeTime) -> Iterator[tuple[Fleet, CanHost]]:
    channel = f"imucal-rates-{uuid.uuid4().hex[:10]}"
    clock = SimClock(20.0, real_clock=fake)
    fleet = Fleet(FleetConfig(n_serial=0, n_can=4, seed=8, clock=clock, can_interface="virtual",
                              can_channel=channel, can_bitrate=125_000,
                              rundir=tmp_path)).start(thread=False)
    host = CanHost(channel, 4)
    try:
        yield fleet, host
    finally:
        host.close()
        fleet.stop()


def _start_can_streams(fleet: Fleet, host: CanHost, fake: FakeTime, rate: int) -> None:
    for node in range(1, 5):  # one ISO-TP single frame each: 31 01 02 00 <rate u16>
        host.send(0x600 + node, bytes([6]) + START_STREAM + rate.to_bytes(2, "little") + b"\xcc")
    _run(fleet, fake, 0.05, 0.005)
    host.read()
    assert [bytes(m.data[:5]) for m in host.other] == [b"\x04\x71\x01\x02\x00"] * 4


def test_can_boards_share_one_bus_and_every_frame_takes_its_bits(
        can_fleet: tuple[Fleet, CanHost], fake: FakeTime) -> None:
    fleet, host = can_fleet
    rate = fleet.boards[0].max_rate
    assert rate == 3  # 125 kbit/s / 405 bits / 4 boards / x20 = 3.86 Hz each
    _start_can_streams(fleet, host, fake, rate)
    bus = fleet.bus(0)
    start = fake.t

    def bounded() -> None:
        w = bus.wire
        assert w.carried == bus.stats.board_bits + bus.stats.host_bits
        assert w.carried <= 125_000 * (fake.t - (w.started or fake.t)) + can_frame_bits(8)

    _run(fleet, fake, 4.0, 0.005, [], lambda: (host.read(), bounded()))
    host.read()
    st = bus.stats
    assert st.host_frames == 4 and st.host_bits == 4 * can_frame_bits(8)
    assert st.board_bits == can_frame_bits(8) * st.board_frames  # padded ISO-TP frames too
    assert host.frames == st.board_frames  # everything the bus carried arrived
    counts = [len(host.samples[n]) for n in range(1, 5)]
    expected = rate * 20 * 4.0
    assert all(abs(c - expected) <= 6 for c in counts), counts  # each its equal share
    load = (st.board_bits + st.host_bits) / (125_000 * (fake.t - start))
    assert 0.70 < load < 0.80  # 4 x 3 Hz x 20 x 405 bits = 77.8 % of the bus
    assert all(not _gaps(host.samples[n]) for n in range(1, 5))


def test_bit_errors_on_can_cost_bus_time_and_never_reach_anyone(tmp_path: Path,
                                                                fake: FakeTime) -> None:
    """`corrupt` on CAN is what bit errors do on a real bus: the frame is destroyed by an
    error frame and retransmitted by its controller. Every sample arrives whole and in order;
    the bus pays the destroyed tries and their error frames."""
    channel = f"imucal-retx-{uuid.uuid4().hex[:10]}"
    fleet = Fleet(FleetConfig(n_serial=0, n_can=4, seed=8, clock=SimClock(20.0, real_clock=fake),
                              can_interface="virtual", can_channel=channel, can_bitrate=125_000,
                              faults="corrupt=0.02", rundir=tmp_path)).start(thread=False)
    host = CanHost(channel, 4)
    try:
        rate = fleet.boards[0].max_rate
        _start_can_streams(fleet, host, fake, rate)
        bus = fleet.bus(0)
        _run(fleet, fake, 4.0, 0.005, [], host.read)
        host.read()
        st = bus.stats
        retx = sum(fleet.link(k).stats.frames_retransmitted for k in range(4))
        assert retx > 0.05 * st.board_frames  # 1-(0.98)^8 = 15 % of tries are hit
        assert host.frames == st.board_frames and not [m for m in host.other if m.data[0] != 0x04]
        clean = can_frame_bits(8) * (st.board_frames + st.host_frames)
        assert bus.wire.carried == st.board_bits + st.host_bits
        assert bus.wire.carried == clean + retx * (can_frame_bits(8) + ERROR_FRAME_BITS)
        for n in range(1, 5):
            seqs = [x.seq for x in host.samples[n]]
            assert len(seqs) > 100 and all(b == (a + 1) % 256 for a, b in zip(seqs, seqs[1:], strict=False))
    finally:
        host.close()
        fleet.stop()


def test_an_overloaded_bus_serves_the_lowest_identifiers_first(
        can_fleet: tuple[Fleet, CanHost], fake: FakeTime) -> None:
    fleet, host = can_fleet
    _start_can_streams(fleet, host, fake, 3)
    fleet.clock.set_speed(30.0)  # every board now offers 1.5x its share: 117 % of the bus
    bus = fleet.bus(0)
    t0, bits0 = fake.t, bus.wire.carried
    _run(fleet, fake, 3.0, 0.005, [], host.read)
    assert bus.wire.carried - bits0 >= 125_000 * (fake.t - t0) * 0.97  # the bus is full
    assert bus.wire.carried <= 125_000 * (fake.t - (bus.wire.started or 0)) + 135
    fleet.clock.set_speed(10.0)  # half its capacity: node 4's queue drains
    _run(fleet, fake, 4.0, 0.005, [], host.read)
    host.read()
    first, last = host.samples[1], host.samples[4]
    # arbitration: the lower identifiers win every time; node 4 (0x104 ...) gets what
    # is left, about 43 % of what it offers, and drops the rest with OVERRUN
    for node in (1, 2, 3):
        got = host.samples[node]
        assert not _gaps(got) and not any(s.status & Status.OVERRUN for s in got), node
    link4 = fleet.link(3)
    assert isinstance(link4, CanBoardLink) and link4.stats.samples_dropped > 0
    gaps = _gaps(last)
    assert gaps and all(after.status & Status.OVERRUN for _, after in gaps)
    dropped = link4.stats.samples_dropped
    assert sum(n for n, _ in gaps) == dropped > 0.1 * len(first)
    assert abs(len(last) + dropped - len(first)) <= 1  # the rest arrived, late but whole


# -- max_rate ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("speed", "baud", "bitrate", "buses", "serial_rate", "can_rates"), [
    (1.0, 921_600, 500_000, 1, 1000, [617, 617]),
    (30.0, 115_200, 500_000, 1, 14, [20, 20]),
    (120.0, 921_600, 500_000, 1, 29, [5, 5]),
    (120.0, 921_600, 500_000, 2, 29, [10, 10]),
    (400.0, 921_600, 1_000_000, 2, 8, [6, 6]),
])
def test_max_rate_is_what_the_link_carries_at_this_speed(
        tmp_path: Path, speed: float, baud: int, bitrate: int, buses: int, serial_rate: int,
        can_rates: list[int]) -> None:
    cfg = FleetConfig(n_serial=1, n_can=2, seed=2, clock=SimClock(speed, manual=True),
                      baud=baud, can_bitrate=bitrate, can_buses=buses,
                      can_interface="virtual", can_channel=f"mr-{uuid.uuid4().hex[:8]}",
                      rundir=tmp_path)
    fleet = Fleet(cfg).start(thread=False)
    try:
        assert [b.max_rate for b in fleet.boards] == [serial_rate, *can_rates]
        for i, b in enumerate(fleet.boards):
            fw = fleet.firmware(i)
            assert fw.identity.record().max_rate == b.max_rate == fw.max_rate
            top = b.max_rate or 0
            too_fast = fw.handle_request(START_STREAM + (top + 1).to_bytes(2, "little"), 0.0)
            assert [r for _, r in too_fast] == [b"\x7f\x31\x31"]  # NRC requestOutOfRange
            ok = fw.handle_request(START_STREAM + top.to_bytes(2, "little"), 0.0)
            assert [r for _, r in ok] == [b"\x71\x01\x02\x00"]
            # the default rate (no rate in the request) is one the link carries too
            assert fw.handle_request(b"\x22\xf1\xc0", 0.0)[0][1][3:] == \
                min(100, top).to_bytes(2, "little")
        lowered = [n for n in fleet.notes if "max_rate lowered" in n]
        assert len(lowered) == (serial_rate < 1000) + buses * (can_rates[0] < 1000)
    finally:
        fleet.stop()


def test_a_speed_no_link_can_carry_is_refused_with_what_would_work() -> None:
    with pytest.raises(ConfigError, match=r"x500 is too fast for 115,200-baud.*--speed 443"):
        FleetConfig(n_serial=1, baud=115_200, speed=500.0)
    with pytest.raises(ConfigError, match=r"32 CAN boards on one 500,000 bit/s bus at x120.*"
                                          r"0\.32 Hz.*--can-buses 4"):
        FleetConfig(n_serial=0, n_can=32, speed=120.0)
    cfg = FleetConfig(n_serial=0, n_can=32, speed=120.0, can_buses=4)
    assert [cfg.can_max_rate(b) for b in range(4)] == [1, 1, 1, 1]
    assert CAN_SAMPLE_BITS * 8 * 1 * 120 <= 500_000
