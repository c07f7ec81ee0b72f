"""Property-based fuzzing of every decoder on the station's side of the link.

Hostile or random input must never crash or hang anything: each bad frame, bad
length, bad CRC, unknown type, reply nobody asked for, wrong DID or absurd value
ends up in a counter or a typed `StationError`, and the good input next to it
still gets through. The cases (>= 10,000 in all; `test_zz_case_count` checks the
total when the whole file ran):

- the serial reader path exactly as `SerialLink._reader` runs it (FrameDecoder ->
  split_payloads -> sample backlog and UDS queue), then `WindowBuilder`, over a
  fake port that delivers the bytes in random chunks, with exact counter checks
  for structured hostile streams and invariants for random damage;
- the CAN path exactly as the bus notifier drives it (`_Dispatcher` ->
  `CanLink._on_frame` -> `CanSampleAssembler` -> `drain`), with foreign, extended,
  error, remote, short and long frames;
- `WindowBuilder` with hostile LSB sizes from a lying identity record (NaN, inf,
  0, negative, huge): no non-finite number may reach the estimator;
- `station.transport.client.BoardClient` over a fake connection whose "board" answers with
  random bytes, wrong SIDs, wrong DIDs, wrong lengths, any NRC, endless
  responsePending, silence, and stale replies to requests never sent: every call
  returns a well-formed value or raises a `StationError` subclass, nothing else,
  with a bounded number of requests;
- the fixed-layout records (Identity, NvmStatus, Verify/Commit/Stream results,
  serial, stream rate, the NVM record) decoded from random bytes: a value or
  `MessageError` / `NvmError` only.

The board side (`Board.handle_request` fed random requests) is fuzzed in
tests/mocks/test_firmware.py::test_fuzz_never_raises and not repeated here.
bench/fuzz_long.py runs these same properties with many more examples
(README.md ("What happens when things go wrong") says how).
"""

from __future__ import annotations

import binascii
import dataclasses
import errno
import itertools
import logging
import os
import random
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import can
import numpy as np
import pytest
from cobs import cobs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from udsoncan.connections import BaseConnection
from udsoncan.exceptions import TimeoutException

from firmware_protocol import nvm
from firmware_protocol.errors import MessageError, NvmError
from firmware_protocol.framing import MAX_FRAME, encode_frame
from firmware_protocol.messages import (
    INVALID_RAW,
    SAMPLE_DTYPE,
    RawSample,
    Scales,
    can_ids,
    encode_can_sample,
    sample_payload,
    uds_payload,
)
from firmware_protocol.services import (
    DID,
    CommitResult,
    Identity,
    NvmStatus,
    StreamResult,
    VerifyResult,
    decode_serial,
    decode_stream_rate,
)
from station.config import load_config
from station.errors import StationError
from station.run.windows import WindowBuilder
from station.transport.base import _UDS_QUEUE_MAX
from station.transport.can import CanBusHub, CanLink, _BusEntry, _Dispatcher
from station.transport.client import BoardClient
from station.transport.serial import SerialLink

CASES: Counter[str] = Counter()
"""Examples actually run, per property (hypothesis may stop early on a small space)."""

SCALE = float(os.environ.get("IMUCAL_FUZZ_SCALE", "1"))
"""bench/fuzz_long.py raises this to run the same properties with many more examples."""


def fuzz(examples: int) -> settings:
    return settings(max_examples=max(1, int(examples * SCALE)), deadline=None, database=None,
                    suppress_health_check=list(HealthCheck))


CONFIG = load_config(None)
UID = bytes(range(1, 13))
SECRET = b"fuzz secret, at least 16 bytes long"

# ---------------------------------------------------------------------------------------
# the serial reader path
# ---------------------------------------------------------------------------------------


class FakeSerial:
    """What `SerialLink._reader` needs of a pyserial port: chunks, then EIO (unplugged)."""

    def __init__(self, chunks: list[bytes]) -> None:
        self.chunks = list(chunks)
        self.written: list[bytes] = []

    @property
    def in_waiting(self) -> int:
        return len(self.chunks[0]) if self.chunks else 0

    def read(self, size: int = 1) -> bytes:
        if not self.chunks:
            raise OSError(errno.EIO, "Input/output error")
        return self.chunks.pop(0)

    def write(self, data: bytes) -> int:
        self.written.append(bytes(data))
        return len(data)

    def close(self) -> None:
        pass


def run_reader(chunks: list[bytes]) -> SerialLink:
    """Drive the real reader loop of a SerialLink over the chunks, synchronously."""
    link = SerialLink("fuzz://serial")
    link._ser = FakeSerial(chunks)
    link._conn.open()
    link._reader()  # returns when the fake port reports EIO
    assert link.lost.is_set() and link.stats.disconnects == 1
    return link


_I16 = st.one_of(
    st.integers(-32768, 32767), st.sampled_from([INVALID_RAW, -32767, 32767, 0, 1, -1])
)
_AXES = st.tuples(_I16, _I16, _I16)
raw_samples = st.builds(
    RawSample,
    seq=st.integers(0, 0xFFFF),
    t_us=st.integers(0, 0xFFFF_FFFF),
    temp=_I16,
    gyro=_AXES,
    accel=_AXES,
    status=st.integers(0, 255),
)


def _bad_crc_frame(payload: bytes, flip: int) -> bytes:
    crc = binascii.crc_hqx(payload, 0xFFFF) ^ flip
    return cobs.encode(payload + crc.to_bytes(2, "big")) + b"\x00"


# Each item: (kind, wire bytes, payload or None). Kinds are exact expectations.
serial_items = st.one_of(
    raw_samples.map(lambda s: ("sample", encode_frame(sample_payload(s)), sample_payload(s))),
    st.binary(min_size=1, max_size=700).map(
        lambda d: ("uds", encode_frame(uds_payload(d)), d)),
    st.binary(max_size=60).filter(lambda b: len(b) != 21).map(
        lambda b: ("bad_length", encode_frame(b"\x02" + b), None)),
    st.just(("bad_length", encode_frame(b"\x01"), None)),
    st.tuples(st.integers(0, 255).filter(lambda t: t not in (1, 2, 4)), st.binary(max_size=60)).map(
        lambda t: ("unknown_type", encode_frame(bytes([t[0]]) + t[1]), None)),
    st.integers(0, 255).map(lambda r: ("nak", encode_frame(bytes([4, r])), None)),  # v1.1 LINK_NAK
    st.binary(min_size=2, max_size=8).map(lambda b: ("bad_length", encode_frame(b"\x04" + b), None)),
    st.tuples(st.binary(min_size=1, max_size=60), st.integers(1, 0xFFFF)).map(
        lambda t: ("crc", _bad_crc_frame(t[0], t[1]), None)),
    st.tuples(st.integers(MAX_FRAME, 3 * MAX_FRAME), st.integers(1, 255)).map(
        lambda t: ("oversize", bytes([t[1]]) * t[0] + b"\x00", None)),
    st.integers(1, 4).map(lambda n: ("empty", b"\x00" * n, None)),
)


def _chunks(data: bytes, cuts: list[int], blanks: int) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    out = [data[a:b] for a, b in zip(points, points[1:], strict=False)]
    for k in range(blanks):  # reads that time out with nothing
        out.insert((k * 7) % (len(out) + 1), b"")
    return out


@fuzz(1500)
@given(st.lists(serial_items, max_size=30), st.lists(st.integers(0, 1 << 20), max_size=12),
       st.integers(0, 3))
def test_serial_reader_counts_every_hostile_frame_exactly(
    items: list[tuple[str, bytes, bytes | None]], cuts: list[int], blanks: int
) -> None:
    CASES["serial exact"] += 1
    stream = b"".join(wire for _, wire, _ in items)
    link = run_reader(_chunks(stream, cuts, blanks))
    kinds = Counter(kind for kind, _, _ in items)
    s = link.stats
    assert s.bytes_in == len(stream)
    assert s.samples == kinds["sample"]
    assert s.uds == kinds["uds"]
    assert s.naks == kinds["nak"]
    assert s.unsolicited == max(0, kinds["uds"] - _UDS_QUEUE_MAX)
    assert s.bad_length == kinds["bad_length"]
    assert s.unknown_type == kinds["unknown_type"]
    assert s.crc == kinds["crc"]
    assert s.frame_errors == kinds["crc"] + kinds["oversize"]
    assert s.frames == (kinds["sample"] + kinds["uds"] + kinds["nak"] + kinds["bad_length"]
                        + kinds["unknown_type"])
    # the good samples arrive intact and in order, the UDS queue holds the first replies
    block = link.drain()
    want = [p[1:] for kind, _, p in items if kind == "sample" and p is not None]
    assert block.dtype == SAMPLE_DTYPE and block.tobytes() == b"".join(want)
    queued = []
    while not link._conn.rx.empty():
        queued.append(link._conn.rx.get_nowait())
    assert queued == [p for kind, _, p in items if kind == "uds"][:_UDS_QUEUE_MAX]
    check_windows(block, Scales())


@fuzz(1000)
@given(st.lists(serial_items, max_size=20), st.binary(max_size=3000),
       st.lists(st.tuples(st.integers(0, 1 << 16), st.integers(0, 255)), max_size=20),
       st.lists(st.integers(0, 1 << 20), max_size=12))
def test_serial_reader_survives_random_bytes_and_damage(
    items: list[tuple[str, bytes, bytes | None]], junk: bytes,
    flips: list[tuple[int, int]], cuts: list[int],
) -> None:
    CASES["serial chaos"] += 1
    stream = bytearray(b"".join(wire for _, wire, _ in items))
    stream[len(stream) // 2 : len(stream) // 2] = junk
    for pos, value in flips:  # bit errors, lost delimiters, spurious delimiters
        if stream:
            stream[pos % len(stream)] = value
    link = run_reader(_chunks(bytes(stream), cuts, 1))
    s = link.stats
    assert s.bytes_in == len(stream)
    # no frame is counted twice, and nothing good is invented out of thin air
    assert s.samples + s.uds + s.naks + s.bad_length + s.unknown_type == s.frames
    assert s.frame_errors >= s.crc >= 0
    block = link.drain()
    assert block.dtype == SAMPLE_DTYPE and block.size == s.samples
    assert link._conn.rx.qsize() <= _UDS_QUEUE_MAX
    check_windows(block, Scales())


# ---------------------------------------------------------------------------------------
# windows: plausible streams with hostile values and lying scales
# ---------------------------------------------------------------------------------------

_HOSTILE_LSB = [float("nan"), float("inf"), float("-inf"), 0.0, -1 / 131, 1e-45, 3.4e38,
                1e30, 1 / 131, 1 / 16384, 0.01]
scales = st.builds(
    Scales,
    gyro_lsb=st.one_of(st.sampled_from(_HOSTILE_LSB), st.floats(allow_nan=True)),
    accel_lsb=st.one_of(st.sampled_from(_HOSTILE_LSB), st.floats(allow_nan=True)),
    temp_lsb=st.one_of(st.sampled_from(_HOSTILE_LSB), st.floats(allow_nan=True)),
)


def plausible_block(seed: int, n: int, dt_us: int, hostile: float) -> np.ndarray:
    """A still board's stream (seq/t_us with gaps, wraps and restarts) with hostile values."""
    rng = np.random.default_rng(seed)
    b = np.zeros(n, dtype=SAMPLE_DTYPE)
    steps = np.where(rng.random(n) < 0.05, rng.integers(0, 400, n), 1)
    b["seq"] = (int(rng.integers(0, 1 << 16)) + np.cumsum(steps)) % (1 << 16)
    jitter = rng.integers(-dt_us // 10 - 1, dt_us // 10 + 1, n)
    t = int(rng.integers(0, 1 << 32)) + np.cumsum(dt_us * steps + jitter)
    b["t_us"] = t % (1 << 32)
    b["temp"] = np.clip(2500 + rng.normal(0, 3, n), -32767, 32767).astype(np.int16)
    b["gyro"] = np.clip(rng.normal(60, 6, (n, 3)), -32767, 32767).astype(np.int16)
    acc = np.clip(rng.normal(0, 30, (n, 3)), -32767, 32767)
    acc[:, 2] += 16384
    b["accel"] = acc.astype(np.int16)
    b["status"] = rng.integers(0, 256, n)
    bad = rng.random((n, 7)) < hostile  # failed reads, full scale, wild values
    wild = rng.choice(np.array([INVALID_RAW, 32767, -32767, 0], dtype=np.int16), (n, 7))
    raw = b.view(np.uint8).reshape(n, 21)[:, 6:20].copy().view(np.int16)
    raw[bad] = wild[bad]
    b.view(np.uint8).reshape(n, 21)[:, 6:20] = raw.view(np.uint8)
    return b


def check_windows(block: np.ndarray, sc: Scales, cfg: Any = CONFIG) -> list[Any]:
    wb = WindowBuilder(cfg, sc)
    half = block.size // 2
    out = wb.feed(block[:half]) + wb.feed(block[half:])
    s = wb.stats
    assert s.samples == block.size
    assert s.windows >= len(out) and s.still + s.rejected == len(out)
    for w in out:
        assert w.n >= cfg.window.min_samples
        values = (w.temperature, w.temp_rate_c_per_s, *w.gyro_mean, *w.gyro_std,
                  *w.accel_mean, *w.accel_std)
        if w.still:
            # what reaches the estimator bank is always finite
            assert all(np.isfinite(values)), w
    return out


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # overflow of absurd LSBs, by design
@fuzz(1200)
@given(st.integers(0, 2**32 - 1), st.integers(0, 400),
       st.sampled_from([1, 1000, 10_000, 200_000, 1_000_000, 1 << 31]),
       st.sampled_from([0.0, 0.001, 0.05, 0.5]), scales)
def test_windows_never_pass_a_non_finite_value(
    seed: int, n: int, dt_us: int, hostile: float, sc: Scales
) -> None:
    CASES["windows"] += 1
    block = plausible_block(seed, n, dt_us, hostile)
    wins = check_windows(block, sc)
    if hostile == 0.0 and sc == Scales() and dt_us == 200_000 and n >= 100:
        assert any(w.still for w in wins)  # the clean case still produces points


# ---------------------------------------------------------------------------------------
# the CAN path
# ---------------------------------------------------------------------------------------

NODE = 5


def can_link() -> tuple[CanLink, _Dispatcher]:
    link = CanLink(CanBusHub(), "virtual", "fuzz", NODE)
    entry = _BusEntry(bus=None, notifier=None, nodes={NODE: link})
    return link, _Dispatcher(entry)


def _msg(arb: int, data: bytes, ext: bool = False, err: bool = False, rtr: bool = False) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=ext, is_error_frame=err,
                       is_remote_frame=rtr, check=False)


_IDS = can_ids(NODE)
_OTHER = can_ids(NODE + 1)


_ORDERS = list(itertools.permutations(range(3)))
_WILD = (INVALID_RAW, -32767, 32767, 0)


def _quick_sample(seed: int) -> RawSample:
    """A sample with hostile fields, from one drawn integer (cheaper than ten draws)."""
    r = random.Random(seed)

    def i16() -> int:
        return r.choice(_WILD) if r.random() < 0.2 else r.randint(-32768, 32767)

    return RawSample(r.randint(0, 0xFFFF), r.randint(0, 0xFFFF_FFFF), i16(),
                     (i16(), i16(), i16()), (i16(), i16(), i16()), r.randint(0, 255))


@st.composite
def can_items(draw: Callable[..., Any]) -> list[tuple[str, list[can.Message]]]:
    """Samples of this node (whole, partial, out of order) between hostile frames."""
    items: list[tuple[str, list[can.Message]]] = []
    seq8 = draw(st.integers(0, 255))
    for _ in range(draw(st.integers(0, 25))):
        kind = draw(st.sampled_from(["whole", "whole", "partial", "bad_length", "foreign",
                                     "extended", "error", "remote", "response"]))
        if kind in ("whole", "partial"):
            seq8 = (seq8 + draw(st.integers(1, 255))) % 256
            s = dataclasses.replace(_quick_sample(draw(st.integers(0, 2**64 - 1))), seq=seq8)
            frames = [_msg(a, d) for a, d in encode_can_sample(s, NODE)]
            order = [frames[i] for i in _ORDERS[draw(st.integers(0, 5))]]
            if kind == "partial":
                order = order[: draw(st.integers(1, 2))]
            items.append((kind, list(order)))
        elif kind == "bad_length":
            arb = draw(st.sampled_from([_IDS.sample_a, _IDS.sample_g, _IDS.sample_x]))
            data = draw(st.binary(max_size=64).filter(lambda b: len(b) != 8))
            items.append((kind, [_msg(arb, data)]))
        elif kind == "foreign":
            arb = draw(st.sampled_from([_OTHER.sample_a, _OTHER.sample_g, _OTHER.sample_x,
                                        _OTHER.response, 0x000, 0x7FF, 0x123]))
            items.append((kind, [_msg(arb, draw(st.binary(max_size=8)))]))
        elif kind == "extended":
            arb = draw(st.sampled_from([_IDS.sample_a, _IDS.sample_g, 0x1FFFFFFF]))
            items.append((kind, [_msg(arb, draw(st.binary(min_size=8, max_size=8)), ext=True)]))
        elif kind == "error":
            items.append((kind, [_msg(_IDS.sample_a, draw(st.binary(max_size=8)), err=True)]))
        elif kind == "remote":
            items.append((kind, [_msg(_IDS.sample_g, b"", rtr=True)]))
        else:  # an ISO-TP reply arriving at the sample assembler: not a sample
            items.append((kind, [_msg(_IDS.response, draw(st.binary(max_size=8)))]))
    return items


@fuzz(1200)
@given(can_items())
def test_can_path_counts_every_frame_exactly(items: list[tuple[str, list[can.Message]]]) -> None:
    CASES["can exact"] += 1
    link, dispatch = can_link()
    for _, frames in items:
        for m in frames:
            dispatch.on_message_received(m)
    kinds = [k for k, _ in items]
    sample_items = [k for k in kinds if k in ("whole", "partial")]
    # a partial sample is counted when the next sample of another seq starts
    incomplete = sum(1 for k in sample_items[:-1] if k == "partial")
    s = link.stats
    assert s.bad_length == kinds.count("bad_length")
    assert s.incomplete == incomplete
    sample_frames = sum(len(f) for k, f in items if k in ("whole", "partial", "bad_length"))
    assert s.frames == sample_frames
    block = link.drain()
    assert block.dtype == SAMPLE_DTYPE and block.size == kinds.count("whole")
    # seq steps survive the 8-bit CAN counter, so lost samples are still seen as lost
    check_windows(block, Scales())


@fuzz(1000)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=64), st.booleans(),
                          st.booleans()), max_size=60))
def test_can_path_survives_random_frames(frames: list[tuple[int, bytes, bool, bool]]) -> None:
    CASES["can chaos"] += 1
    link, dispatch = can_link()
    for arb, data, ext, err in frames:
        dispatch.on_message_received(_msg(arb | (0x1000_0000 if ext else 0), data, ext, err))
    block = link.drain()
    assert block.size == link._assembler.stats.samples
    assert link.stats.frames <= len(frames)
    link.reset_stream()
    check_windows(block, Scales())


# ---------------------------------------------------------------------------------------
# the service client against a hostile board
# ---------------------------------------------------------------------------------------


class ScriptedConnection(BaseConnection):
    """A "board" that answers from a script: bytes, or None for silence (timeout).

    `empty_rxqueue` keeps the script, so a scripted reply may be a stale one: the
    answer to a request that was never sent, or to an earlier one.
    """

    def __init__(self, script: list[bytes | None]) -> None:
        super().__init__("fuzz")
        self.script = list(script)
        self.sent: list[bytes] = []
        self._open = False

    def open(self) -> ScriptedConnection:
        self._open = True
        return self

    def close(self) -> None:
        self._open = False

    def is_open(self) -> bool:
        return self._open

    def empty_rxqueue(self) -> None:
        pass

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        self.sent.append(bytes(payload))

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        if not self.script:
            raise TimeoutException("script exhausted")
        item = self.script.pop(0)
        if item is None:
            raise TimeoutException("silence")
        return item


def _good_identity() -> bytes:
    return Identity(UID, "IMU-FUZZ", 0x0100, (1, 2, 3), 0x0100, 1, 0, 1 / 131, 1 / 16384, 0.01,
                    1000, 1, "IMU-SIM-6").encode()


_GOOD_DATA = {
    DID.IDENTITY: _good_identity(),
    DID.NVM_STATUS: NvmStatus(0, (True, False), False, (1, 0), 3).encode(),
    DID.NVM_SLOT_A: nvm.ERASED,
    DID.NVM_SLOT_B: nvm.ERASED,
    DID.NVM_ACTIVE: nvm.ERASED,
    DID.SERIAL: b"IMU-FUZZ".ljust(16, b"\x00"),
}

# (call name, request SID, the well-formed positive answers a board could give)
CALLS: dict[str, tuple[int, list[bytes]]] = {
    "identity": (0x22, [b"\x62\xf1\x80" + _GOOD_DATA[DID.IDENTITY]]),
    "nvm_status": (0x22, [b"\x62\xf1\xa0" + _GOOD_DATA[DID.NVM_STATUS]]),
    "read_slot_a": (0x22, [b"\x62\xf1\xa1" + nvm.ERASED]),
    "read_slot_b": (0x22, [b"\x62\xf1\xa2" + nvm.ERASED]),
    "read_serial": (0x22, [b"\x62\xf1\x8c" + _GOOD_DATA[DID.SERIAL]]),
    "session": (0x10, [b"\x50\x03\x00\x32\x01\xf4"]),
    "tester_present": (0x3E, [b"\x7e\x00"]),
    "unlock": (0x27, [b"\x50\x03\x00\x32\x01\xf4", b"\x67\x01" + bytes(range(16)), b"\x67\x02",
                      b"\x67\x01" + bytes(16)]),
    "stage": (0x2E, [b"\x6e\xf1\xb0"]),
    "commit": (0x31, [b"\x71\x01\x02\x01" + CommitResult(1, 7).encode()]),
    "verify": (0x31, [b"\x71\x01\x02\x02" + VerifyResult(0, True, 7, 0xDEADBEEF).encode()]),
    "reset": (0x11, [b"\x51\x01"]),
    "start_stream": (0x31, [b"\x71\x01\x02\x00"]),
    "stop_stream": (0x31, [b"\x71\x02\x02\x00"]),
    "stream_status": (0x31, [b"\x71\x03\x02\x00" + StreamResult(True, 5, 9).encode()]),
}


def invoke(client: BoardClient, name: str) -> Any:
    if name == "identity":
        v = client.identity()
        assert isinstance(v, Identity) and len(v.uid) == 12
    elif name == "nvm_status":
        v = client.nvm_status()
        assert isinstance(v, NvmStatus) and v.active_slot in (None, 0, 1)
    elif name in ("read_slot_a", "read_slot_b"):
        v = client.read_slot(0 if name.endswith("a") else 1)
        assert isinstance(v, bytes) and len(v) == nvm.RECORD_SIZE
    elif name == "read_serial":
        v = client.read(DID.SERIAL)
        assert isinstance(v, bytes) and len(v) == 16
    elif name == "session":
        from firmware_protocol.services import Session

        v = client.session(Session.EXTENDED)
    elif name == "tester_present":
        v = client.tester_present()
    elif name == "unlock":
        v = client.unlock(SECRET, UID)
    elif name == "stage":
        v = client.stage(bytes(nvm.RECORD_SIZE))
    elif name == "commit":
        v = client.commit()
        assert isinstance(v, CommitResult) and v.slot in (0, 1)
    elif name == "verify":
        v = client.verify(0)
        assert isinstance(v, VerifyResult) and v.slot in (0, 1)
    elif name == "reset":
        v = client.reset()
    elif name == "start_stream":
        v = client.start_stream(5)
    elif name == "stop_stream":
        v = client.stop_stream()
    elif name == "stream_status":
        v = client.stream_status()
        assert isinstance(v, StreamResult)
    else:  # pragma: no cover
        raise AssertionError(name)
    return v


_SIDS = [0x10, 0x11, 0x22, 0x27, 0x2E, 0x31, 0x3E, 0x19, 0x7F, 0x00, 0xFF]


@st.composite
def hostile_reply(draw: Callable[..., Any], name: str) -> bytes | None:
    sid, good = CALLS[name]
    kind = draw(st.sampled_from(["good", "good", "truncated", "extended", "wrong_did", "nrc",
                                 "pending", "random", "empty", "other_sid", "silence", "flip"]))
    base = draw(st.sampled_from(good))
    if kind == "good":
        return base
    if kind == "truncated":
        return base[: draw(st.integers(0, max(0, len(base) - 1)))]
    if kind == "extended":
        return base + draw(st.binary(min_size=1, max_size=40))
    if kind == "wrong_did":
        return bytes([sid + 0x40]) + draw(st.binary(min_size=2, max_size=2)) + base[3:]
    if kind == "nrc":
        return bytes([0x7F, draw(st.sampled_from([sid] + _SIDS)), draw(st.integers(0, 255))])
    if kind == "pending":
        return bytes([0x7F, sid, 0x78])
    if kind == "random":
        return draw(st.binary(min_size=1, max_size=700))
    if kind == "empty":
        return b""
    if kind == "other_sid":
        return bytes([(draw(st.sampled_from(_SIDS)) + 0x40) & 0xFF]) + base[1:]
    if kind == "silence":
        return None
    pos = draw(st.integers(0, len(base) - 1))
    return base[:pos] + bytes([base[pos] ^ draw(st.integers(1, 255))]) + base[pos + 1 :]


@st.composite
def client_cases(draw: Callable[..., Any]) -> tuple[str, list[bytes | None]]:
    name = draw(st.sampled_from(sorted(CALLS)))
    script = draw(st.lists(hostile_reply(name), max_size=8))
    return name, script


@fuzz(2000)
@given(client_cases(), st.integers(1, 3))
def test_client_returns_well_formed_values_or_station_errors(
    case: tuple[str, list[bytes | None]], retries: int
) -> None:
    CASES["client"] += 1
    name, script = case
    conn = ScriptedConnection(script)
    client = BoardClient(conn, request_timeout=0.01, retries=retries, p2_star=0.02)
    try:
        invoke(client, name)  # a hang would be caught by the suite's timeout
    except StationError:
        pass  # a clear, typed refusal: what the engine handles
    finally:
        client.close()
    # bounded effort: at most `retries` requests per service in the call
    assert len(conn.sent) <= retries * 4


# ---------------------------------------------------------------------------------------
# fixed-layout records from random bytes
# ---------------------------------------------------------------------------------------

DECODERS: dict[str, tuple[Callable[[bytes], Any], int]] = {
    "identity": (Identity.decode, 72),
    "nvm_status": (NvmStatus.decode, 16),
    "verify": (VerifyResult.decode, 10),
    "commit": (CommitResult.decode, 5),
    "stream": (StreamResult.decode, 7),
    "serial": (decode_serial, 16),
    "stream_rate": (decode_stream_rate, 2),
}

_VALID_RECORD = nvm.encode_record(nvm.NvmRecord(
    sequence=3, uid=UID, model=0, flags=1, breakpoint=25.0, t_ref=25.0, min_dt=1.0,
    n_cap=3000.0, decay=0.9, t_min=-20.0, t_max=85.0, min_spread=2.0, cal_time=1,
    station_id="FUZZ", gyro_state=tuple([0.0] * 34 + [float("nan")]),
    accel_state=tuple([0.0] * 35),
))


@fuzz(2500)
@given(st.sampled_from(sorted(DECODERS)), st.data())
def test_records_decode_or_raise_message_error(name: str, data: st.DataObject) -> None:
    CASES["records"] += 1
    fn, size = DECODERS[name]
    raw = data.draw(st.one_of(st.binary(min_size=size, max_size=size), st.binary(max_size=100)))
    try:
        fn(raw)
    except MessageError:
        pass


@fuzz(1500)
@given(st.lists(st.tuples(st.integers(0, nvm.RECORD_SIZE - 1), st.integers(0, 255)), max_size=6),
       st.booleans(), st.binary(max_size=700))
def test_nvm_record_decode_or_raise_nvm_error(edits: list[tuple[int, int]], reseal: bool,
                                              junk: bytes) -> None:
    CASES["nvm"] += 1
    rec = bytearray(_VALID_RECORD)
    for pos, value in edits:
        rec[pos] = value
    data = nvm.seal(bytes(rec)) if reseal else bytes(rec)
    for candidate in (data, junk):
        try:
            nvm.decode_record(candidate, UID)
        except NvmError:
            pass
        check = nvm.check_slot(candidate, UID)  # never raises
        assert check.valid == (check.sequence is not None)
    assert nvm.select_boot_slot(data, junk, UID) in (None, 0, 1)
    assert 0 <= nvm.next_sequence(data, junk, UID) < 2**32


@pytest.fixture(autouse=True, scope="module")
def _quiet_udsoncan() -> Iterator[None]:
    """udsoncan logs every refused or malformed answer at ERROR: thousands here, by design."""
    loggers = [logging.getLogger(n) for n in ("UdsClient", "Connection[fuzz]")]
    for lg in loggers:
        lg.disabled = True
    yield
    for lg in loggers:
        lg.disabled = False


def test_zz_case_count() -> None:
    """The regular suite runs at least 10,000 fuzz cases (when the whole file ran)."""
    expected = {"serial exact", "serial chaos", "windows", "can exact", "can chaos", "client",
                "records", "nvm"}
    if set(CASES) != expected:
        return  # a subset was selected (-k): nothing to count
    total = sum(CASES.values())
    print(f"fuzz cases run: {total} {dict(CASES)}")
    assert total >= 10_000 * min(1.0, SCALE), dict(CASES)
