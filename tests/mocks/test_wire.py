"""What a link carries (mocks/wire.py) and the vectorised framing the fleet sends it with.

The fleet frames a tick's samples of all boards at once; these tests hold those
bytes to the protocol package's own one-sample encoders, and python-can's own
udp_multicast packing, byte for byte.
"""

from __future__ import annotations

import math
import time

import can
import numpy as np
import pytest
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.framing import encode_frame
from firmware_protocol.messages import SAMPLE_DTYPE, encode_can_sample, sample_payload
from mocks.can_link import can_sample_frames, pack_datagram
from mocks.firmware import raw_samples
from mocks.serial_link import frame_sample_rows
from mocks.wire import (
    CAN_SAMPLE_BITS,
    Wire,
    can_frame_bits,
    can_max_rate,
    uart_max_rate,
    uart_samples_per_s,
)


def test_can_frame_bits_follow_spec_section_4() -> None:
    assert can_frame_bits(8) == 47 + 64 + 24 == 135  # SPEC §4's number
    assert can_frame_bits(0) == 55
    # worst case: one stuff bit per 4 of the 34 + 8n stuffed bits after the first
    assert [can_frame_bits(n) for n in range(9)] == [
        47 + 8 * n + (34 + 8 * n - 1) // 4 for n in range(9)]
    assert [can_frame_bits(n) for n in range(9)] == [55, 65, 75, 85, 95, 105, 115, 125, 135]
    assert CAN_SAMPLE_BITS == 405
    with pytest.raises(ValueError):
        can_frame_bits(9)


@pytest.mark.parametrize(("baud", "speed", "rate"), [
    (921_600, 120.0, 29),  # 3,545 samples/s / 120
    (115_200, 120.0, 3),  # SPEC §1's default: 443 / 120
    (115_200, 1.0, 443),
    (921_600, 1.0, 1000),  # capped at SPEC §3's 1000 Hz
    (921_600, 150.0, 23),
    (115_200, 444.0, 0),  # not even 1 Hz
])
def test_uart_max_rate(baud: int, speed: float, rate: int) -> None:
    assert uart_max_rate(baud, speed) == rate
    assert uart_samples_per_s(baud) == baud / 10 / 26


@pytest.mark.parametrize(("bitrate", "speed", "boards", "rate"), [
    (500_000, 120.0, 1, 10),  # 1,234.6 samples/s / 120
    (500_000, 120.0, 32, 0),  # the chamber on one bus: 0.32 Hz each
    (1_000_000, 120.0, 4, 5),
    (500_000, 150.0, 2, 4),
    (1_000_000, 150.0, 2, 8),
    (500_000, 1.0, 1, 1000),
])
def test_can_max_rate_is_an_equal_share(bitrate: int, speed: float, boards: int,
                                        rate: int) -> None:
    assert can_max_rate(bitrate, speed, boards) == rate
    if rate:
        assert boards * rate * speed * CAN_SAMPLE_BITS <= bitrate


def test_wire_never_carries_more_than_its_rate_and_banks_no_idle_time() -> None:
    w = Wire(1000.0)  # units per second
    assert w.available(5.0) == 0  # nothing ready yet
    w.ready(10.0)
    assert w.available(10.0) == 0 and w.available(10.0105) == 10
    w.carry(10)
    assert w.free_at == pytest.approx(10.01) and w.carried == 10
    assert w.available(10.5) == 490
    # idle from 10.01 to 20: a new burst starts at 20, it does not get 10 s of credit
    w.ready(20.0)
    assert w.available(20.002) == 2
    w.carry(2)
    assert w.carried <= w.rate * (w.free_at - (w.started or 0)) + 1e-9
    w.stall(30.0)  # the far end was full: no credit for the wait
    assert w.available(30.0) == 0
    w.occupy(5, 30.0)  # someone else's 5 units seen now; they pushed the wire on
    assert w.free_at == pytest.approx(30.005) and w.carried == 17


_row = st.tuples(st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1), st.integers(-32768, 32767),
                 st.lists(st.integers(-32768, 32767), min_size=6, max_size=6),
                 st.integers(0, 255))


def _rows(items: list[tuple[int, int, int, list[int], int]]) -> np.ndarray:
    rows = np.zeros(len(items), dtype=SAMPLE_DTYPE)
    for i, (seq, t_us, temp, axes, status) in enumerate(items):
        rows[i] = (seq, t_us, temp, axes[:3], axes[3:], status)
    return rows


@settings(max_examples=60, deadline=None)
@given(st.lists(_row, min_size=1, max_size=40))
def test_uart_frames_of_many_samples_are_each_samples_own_frame(items: list) -> None:
    rows = _rows(items)
    frames = frame_sample_rows(rows)
    assert frames.shape == (len(items), 26)
    for sample, frame in zip(raw_samples(rows), frames, strict=True):
        assert frame.tobytes() == encode_frame(sample_payload(sample))


def test_uart_frames_with_zeros_everywhere() -> None:
    """COBS in closed form: rows full of zeros, none, and every single zero position."""
    rng = np.random.default_rng(7)
    raw = rng.integers(1, 256, (23, 21), dtype=np.uint8)
    for i in range(21):
        raw[i, i] = 0
    raw[21] = 0
    rows = raw.view(SAMPLE_DTYPE).reshape(-1)
    for sample, frame in zip(raw_samples(rows), frame_sample_rows(rows), strict=True):
        assert frame.tobytes() == encode_frame(sample_payload(sample))


@settings(max_examples=40, deadline=None)
@given(st.lists(_row, min_size=1, max_size=20), st.integers(1, 63))
def test_can_frames_of_many_samples_are_each_samples_own_frames(items: list, node: int) -> None:
    rows = _rows(items)
    frames = can_sample_frames(rows)
    for sample, three in zip(raw_samples(rows), frames, strict=True):
        assert [bytes(f) for f in three] == [d for _, d in encode_can_sample(sample, node)]


@pytest.mark.parametrize(("arb", "data"), [
    (0x101, bytes(range(8))), (0x7FF, b""), (0x680 + 63, b"\x01\x02\x03"), (0x13F, bytes(8)),
])
def test_datagrams_are_python_cans_own(arb: int, data: bytes) -> None:
    ts = time.time()
    msg = can.Message(timestamp=ts, arbitration_id=arb, data=data, is_extended_id=False,
                      is_fd=False, channel=None)
    packed = pack_datagram(arb, data, ts)
    assert packed == pack_message(msg)
    back = unpack_message(packed)
    assert back.arbitration_id == arb and bytes(back.data) == data
    assert math.isclose(back.timestamp, ts)
