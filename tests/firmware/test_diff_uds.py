"""The C board's UDS server against the Python core (mocks.firmware.python_board), byte for byte.

Both boards get the same identity, secret, flash image, seed source and
clock; each step sends one request (structured: every service, DID and
routine of SPEC v1.1, right and wrong keys, valid and broken records, staged
whole or in WriteMemoryByAddress segments and STAGE, ReadMemoryByAddress and
CHECK_MEMORY on every region, in and out of range; or fuzz) to both
and compares every response, the stream samples the two produce (compensated
by whatever record they booted), and at the end the flash and its write
counter. Time advances in steps of 1/64 s, exact in both a float (the mock)
and integer microseconds (C), with steps that land on and just past S3, the
lockout and the boot window.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol import memory
from firmware_protocol.compensation import quantise
from firmware_protocol.estimator import EstimatorConfig, SensorEstimator
from firmware_protocol.field import FLAG_FIELD, FieldFlags, FieldPolicy, FieldState
from firmware_protocol.messages import Scales, encode_sample
from firmware_protocol.nvm import NvmRecord, decode_record, encode_record, next_sequence, seal
from firmware_protocol.services import compute_key
from mocks.board import Board
from mocks.cfirmware import READING_DTYPE, CBoard, CLibrary
from mocks.firmware import MAX_BACKLOG, BoardIdentity, BoardSpec, python_board
from mocks.flash import Flash
from mocks.physics import SampleBlock

SECRET = b"differential test secret 32bytes"
UID = bytes.fromhex("1f003a000551343833383120")
TICK_US = 15625  # 1/64 s
STREAM_RATES = [1, 10, 100, 125, 200, 250, 500, 1000]


class SharedRng:
    """The seed source both boards draw from (two instances, one seed)."""

    def __init__(self, seed: int) -> None:
        self._r = random.Random(seed)

    def bytes(self, n: int) -> bytes:
        return self._r.randbytes(n)


#: The still board's temperature steps by STEP_C every STEP_S board seconds, at
#: times 0.3 ms off every sample time either board can take (multiples of 1/8 ms),
#: so that the float clock of the mock and the microsecond clock of C read the
#: same temperature; field updates (SPEC §8.7) then see new points.
STEP_S = 30.0
STEP_OFFSET_S = 0.0003


@dataclass
class Still:
    """A still board: offsets constant, temperature constant or in steps, physical units."""

    temp_c: float
    gyro: tuple[float, float, float]
    accel: tuple[float, float, float]
    step_c: float = 0.0

    def temps(self, t: np.ndarray) -> np.ndarray:
        return self.temp_c + self.step_c * np.floor((t - STEP_OFFSET_S) / STEP_S)

    def samples(self, t0_s: float, dt_s: float, n: int) -> SampleBlock:
        t = t0_s + dt_s * np.arange(n, dtype=np.float64)
        return SampleBlock(t_s=t, temp_c=self.temps(t),
                           gyro_dps=np.tile(self.gyro, (n, 1)),
                           accel_g=np.tile(self.accel, (n, 1)))

    def readings(self, scales: Scales, t_s: np.ndarray) -> np.ndarray:
        n = t_s.shape[0]
        r = np.zeros(n, dtype=READING_DTYPE)
        temp, ts = quantise(self.temps(t_s), scales.temp_lsb)
        g, gs = quantise(np.tile(self.gyro, (n, 1)), scales.gyro_lsb)
        a, as_ = quantise(np.tile(self.accel, (n, 1)), scales.accel_lsb)
        r["temp"] = temp
        r["gyro"] = g
        r["accel"] = a
        r["flags"] = (ts | gs.any(axis=1) | as_.any(axis=1)).astype(np.uint8)
        return r


def make_record(sequence: int, *, uid: bytes = UID, model: int = 0, t_min: float = 10.0,
                t_max: float = 40.0, decay: float = 0.9, seed: int = 0, flags: int = 1) -> bytes:
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(2):
        est = SensorEstimator(EstimatorConfig())
        for t in np.linspace(-10.0, 60.0, 36):
            est.add(float(t), (0.01 * t + rng.normal(0, 0.01, 3)).tolist())
        states.append(tuple(float(v) for v in est.state))
    return encode_record(NvmRecord(
        sequence=sequence % (1 << 32), uid=uid, model=model, flags=flags, breakpoint=25.0,
        t_ref=25.0, min_dt=1.0, n_cap=3000.0, decay=decay, t_min=t_min, t_max=t_max,
        min_spread=2.0, cal_time=1767225600, station_id="ST-DIFF",
        gyro_state=states[0], accel_state=states[1]))


@dataclass
class Pair:
    mock: Board
    c: CBoard
    source: Still
    identity: BoardIdentity
    tick: int = 0
    fields_seen: int = 0
    seed: bytes | None = None
    log: list[str] = field(default_factory=list)

    @property
    def now_s(self) -> float:
        return self.tick / 64.0

    @property
    def now_us(self) -> int:
        return self.tick * TICK_US

    def ask(self, req: bytes) -> list[bytes]:
        want = [r for _, r in self.mock.handle_request(req, self.now_s, sim_t=self.now_s)]
        got = self.c.request(req, self.now_us, self.now_us)
        self.log.append(f"t={self.tick}/64 {req.hex()} -> {[r.hex() for r in want]}")
        assert got == want, "\n".join(self.log[-12:]) + f"\nC answered {[r.hex() for r in got]}"
        for r in want:
            if r[:2] == b"\x67\x01" and any(r[2:]):
                self.seed = r[2:]
        return want

    def poll(self) -> None:
        want = [encode_sample(s) for s in self.mock.stream(self.now_s, self.now_s)]
        sc = self.identity.scales
        # idle: the field updates' own samples (SPEC §8.7), fed in queue-sized runs
        while True:
            n, first_us, rate = self.c.field_due(self.now_us, self.now_us)
            if n == 0:
                break
            n = min(n, 8192)
            t = first_us / 1e6 + np.arange(n) / rate
            self.c.push_readings(self.source.readings(sc, t))
            assert self.c.field_run(self.now_us, self.now_us, n) == n
        n, _, rate = self.c.due(self.now_us)
        keep = min(n, MAX_BACKLOG)
        if keep:
            k0 = self.c.run_k + (n - keep)
            t = np.array([self.c.sample_time(k0 + j) for j in range(keep)]) / 1e6
            self.c.push_readings(self.source.readings(sc, t))
        self.c.poll(self.now_us, self.now_us)
        _, got = self.c.take_raw()
        assert len(got) == len(want), "\n".join(self.log[-12:])
        assert got == want, "\n".join(self.log[-12:])
        self.fields_seen = max(self.fields_seen, self.mock.core.field.windows)


#: Field updates at a pace a plan of a few minutes reaches: 2 Hz field samples, a write
#: after every accepted point (the windows and the tests are SPEC's).
FIELD_POLICY = FieldPolicy(write_points=1, min_interval_h=0.0)
FIELD_HZ = 2.0


def new_pair(lib: CLibrary, *, slots: tuple[bytes | None, bytes | None], rng_seed: int,
             source: Still, max_rate: int, write_count: int = 0) -> Pair:
    identity = BoardIdentity(uid=UID, serial="SN-DIFF-01", max_rate=max_rate)
    flash = Flash()
    for i, s in enumerate(slots):
        if s is not None:
            flash.program(i, s)
    flash.write_count = write_count
    mock = python_board(BoardSpec(identity, SECRET, source, rng=SharedRng(rng_seed),  # type: ignore[arg-type]
                         flash=flash, now=0.0, sim_t=0.0, field_policy=FIELD_POLICY,
                         field_sample_hz=FIELD_HZ))
    c = CBoard(identity, SECRET, lib=lib, slots=slots, write_count=write_count,
               random=SharedRng(rng_seed).bytes, now_us=0, sample_us=0, link="raw",
               field_policy=FIELD_POLICY, field_sample_hz=FIELD_HZ)
    return Pair(mock, c, source, identity)


# -- the steps ------------------------------------------------------------------

def u16(v: int) -> bytes:
    return v.to_bytes(2, "little")


FIXED = [bytes.fromhex(h) for h in (
    "1001 1003 1081 1002 10 100300 1101 1102 110100 3e00 3e80 3e01 3e 3e0000 2701 270100 2703 "
    "22f180 22f18c 22f1a0 22f1a1 22f1a2 22f1a3 22f1b0 22f1c0 22f199 22f1 22f180f18c "
    "2ef180 2ef1c0 2ef1c00100 31010200 31020200 31030200 3102020000 31010201 31020201 "
    "3101020200 3101020201 3101020202 310102 3104 31011234 3101020100 "
    "310102020000 31 99 00 7f").split()] + [b""] + [bytes.fromhex(h.replace(" ", "")) for h in (
    # v1.1: ACTIVE_SESSION, FIELD_STATE, the memory services, STAGE, CHECK_MEMORY
    "22f186", "22f1a4", "2ef186", "2ef1a4", "2ef1a401",
    "23", "2322", "2311", "23 11 1000 0040", "23 22 1000", "23 22 1000 00", "23 22 1000 0040",
    "23 22 1000 0040 00", "23 22 1000 0288", "23 22 2000 0288", "23 22 3000 0288",
    "23 22 3000 0010", "23 22 4000 0288", "23 22 5000 024c", "23 22 5000 0000",
    "23 22 5000 024d", "23 22 524b 0001", "23 22 1287 0001", "23 22 1288 0001",
    "23 22 6000 0001", "23 22 0000 0001", "23 22 f000 0001", "23 22 1000 0289",
    "23 22 1000 0000", "23 22 ffff ffff",
    "3d", "3d22", "3d11", "3d 22 4000", "3d 22 4000 00", "3d 22 4000 0001",
    "3d 22 4000 0001 00", "3d 22 4000 0001 0001", "3d 22 1000 0001 00", "3d 22 5000 0001 00",
    "3d 22 4000 0002 00", "3d 22 4287 0001 00", "3d 22 4288 0001 00", "3d 22 4000 0000",
    "31010203", "31010203 00", "31020203", "31030203", "31010204",
    "31010204 22 1000 0288 0040", "31010204 22 1000 0288 0001", "31010204 22 1000 0288 0000",
    "31010204 22 1000 0288 000a", "31010204 22 1000 0288 000b", "31010204 11 1000 0288 0040",
    "31010204 22 3000 0288 0040", "31010204 22 4000 0288 0288", "31010204 22 5000 024c 0010",
    "31010204 22 6000 0010 0010", "31010204 22 1000 0288 0040 00", "31030204", "31010205")]
SIDS = [0x10, 0x11, 0x22, 0x23, 0x27, 0x2E, 0x31, 0x3D, 0x3E]

# What a station's transaction is made of, drawn often so that sequences reach
# commits, resets, lockouts and compensated streams; the rest is drawn rarely.
CORE = [("req", bytes.fromhex(h)) for h in (
    "1003 1003 1001 2701 2701 31010201 31010201 1101 1101 3101020200 3101020201 22f1a0 "
    "22f1a3 31010200 3101020064 310102001027 31030200 3e00").split()] + [
    ("right_key", b""), ("unlock", b""), ("unlock", b""), ("stage", "ok"), ("stage", "ok"),
    ("poll", b""), ("poll", b""), ("req", b"\x27\x02" + bytes(16)), ("wrong_key", b""),
    ("wrong_key", b""),
    # the v1.1 transaction: segmented staging, segmented reads, their CRC check
    ("segstage", "ok"), ("segstage", "ok"), ("segread", "slot_a"), ("segread", "slot_b"),
    ("segread", "active"), ("segread", "field"), ("req", bytes.fromhex("22f186")),
    ("idle", "6"), ("stage", "field")]

REGION_BASES = [0x1000, 0x2000, 0x3000, 0x4000, 0x5000, 0x0000, 0x6000, 0xF000]
memory_reads = st.tuples(st.sampled_from(REGION_BASES), st.integers(0, 700),
                         st.integers(0, 700)).map(
    lambda t: ("req", memory.read_memory_request((t[0] + t[1]) & 0xFFFF, t[2])))
memory_checks = st.tuples(st.sampled_from(REGION_BASES), st.integers(0, 700),
                          st.integers(0, 700), st.integers(0, 700)).map(
    lambda t: ("req", memory.check_memory_request((t[0] + t[1]) & 0xFFFF, t[2], t[3])))
memory_writes = st.tuples(st.integers(0, 700), st.binary(max_size=80),
                          st.sampled_from([0x4000, 0x4000, 0x4000, 0x1000, 0x5000])).map(
    lambda t: ("req", memory.write_memory_request((t[2] + t[0]) & 0xFFFF, t[1])))

steps = st.one_of(
    st.sampled_from(CORE),
    st.sampled_from(CORE),
    st.sampled_from(CORE),
    st.sampled_from(FIXED).map(lambda r: ("req", r)),
    st.sampled_from(STREAM_RATES + [0, 1001, 65535]).map(
        lambda r: ("req", bytes.fromhex("31010200") + u16(r))),
    st.sampled_from(STREAM_RATES + [0, 1001]).map(
        lambda r: ("req", bytes.fromhex("2ef1c0") + u16(r))),
    st.just(("right_key", b"")),
    st.binary(min_size=16, max_size=16).map(lambda k: ("req", b"\x27\x02" + k)),
    st.sampled_from(["ok", "ok", "seq+1", "seq-1", "uid", "crc", "short", "model9",
                     "decay0", "hinge", "ols", "narrow", "field"]).map(lambda k: ("stage", k)),
    st.sampled_from(["ok", "ok", "partial", "seq+1", "crc", "uid", "model9", "field"]).map(
        lambda k: ("segstage", k)),
    st.sampled_from(["slot_a", "slot_b", "active", "staging", "field"]).map(
        lambda k: ("segread", k)),
    memory_reads,
    memory_checks,
    memory_writes,
    st.just(("unlock", b"")),
    st.just(("poll", b"")),
    st.sampled_from(["3", "6", "12"]).map(lambda n: ("idle", n)),
    st.tuples(st.sampled_from(SIDS), st.binary(max_size=12)).map(
        lambda t: ("req", bytes([t[0]]) + t[1])),
    st.binary(max_size=8).map(lambda r: ("req", r)),
)
advances = st.sampled_from([0, 0, 0, 1, 2, 3, 4, 16, 64, 319, 320, 321, 640, 641])


def stage_request(pair: Pair, kind: str) -> bytes:
    return b"\x2e\xf1\xb0" + stage_record(pair, kind)


def stage_record(pair: Pair, kind: str) -> bytes:
    slots = pair.mock.flash.slots
    seq = next_sequence(slots[0], slots[1], UID)
    kw: dict[str, object] = {}
    if kind == "seq+1":
        seq += 1
    elif kind == "seq-1":
        seq -= 1
    elif kind == "uid":
        kw["uid"] = bytes(12)
    elif kind == "model9":
        kw["model"] = 9
    elif kind == "hinge":
        kw["model"] = 2
    elif kind == "ols":
        kw["model"] = 1
    elif kind == "decay0":
        kw["decay"] = 0.0
    elif kind == "narrow":
        kw["t_min"], kw["t_max"] = 29.0, 31.0
    elif kind == "field":
        kw["flags"] = 1 | FLAG_FIELD
    if kind == "model9":
        raw = bytearray(make_record(seq))
        raw[24] = 9
        rec = seal(bytes(raw))
    else:
        rec = make_record(seq, **kw)  # type: ignore[arg-type]
    if kind == "crc":
        rec = rec[:-1] + bytes([rec[-1] ^ 1])
    if kind == "short":
        rec = rec[:-1]
    return rec


SEGMENT = 64  # SPEC §5.11's UART segment
REGIONS = {"slot_a": memory.MemoryRegion.SLOT_A, "slot_b": memory.MemoryRegion.SLOT_B,
           "active": memory.MemoryRegion.ACTIVE, "staging": memory.MemoryRegion.STAGING,
           "field": memory.MemoryRegion.FIELD_STATE}


def segmented_stage(pair: Pair, kind: str) -> None:
    """The v1.1 write path (SPEC §5.10): the record in 64-byte WriteMemoryByAddress
    segments into the staging buffer, then STAGE; ``partial`` leaves every third out."""
    rec = stage_record(pair, "ok" if kind == "partial" else kind)
    base = memory.MemoryRegion.STAGING
    for i, (off, n) in enumerate(memory.segments(len(rec), SEGMENT)):
        if kind == "partial" and i % 3 == 1:
            continue
        pair.ask(memory.write_memory_request(base + off, rec[off:off + n]))
    pair.ask(memory.stage_request())


def segmented_read(pair: Pair, name: str) -> None:
    """The v1.1 read path: a region in 64-byte ReadMemoryByAddress segments, then
    CHECK_MEMORY over it (what the station proves a read with)."""
    region = REGIONS[name]
    length = memory.region_info(region).length
    for off, n in memory.segments(length, SEGMENT):
        pair.ask(memory.read_memory_request(region + off, n))
    pair.ask(memory.check_memory_request(region, length, SEGMENT))


def run(pair: Pair, plan: list[tuple[int, tuple[str, bytes | str]]]) -> None:
    for adv, (kind, arg) in plan:
        pair.tick += adv
        if kind == "req":
            assert isinstance(arg, bytes)
            pair.ask(arg)
        elif kind == "right_key":
            key = compute_key(SECRET, UID, pair.seed) if pair.seed else bytes(16)
            pair.ask(b"\x27\x02" + key)
        elif kind == "wrong_key":
            if pair.ask(b"\x27\x01") == [bytes.fromhex("7f277f")]:
                pair.ask(b"\x10\x03")
                pair.ask(b"\x27\x01")
            pair.ask(b"\x27\x02" + bytes(16))
        elif kind == "unlock":
            pair.ask(b"\x10\x03")
            pair.ask(b"\x27\x01")
            if pair.seed:
                pair.ask(b"\x27\x02" + compute_key(SECRET, UID, pair.seed))
        elif kind == "stage":
            assert isinstance(arg, str)
            pair.ask(stage_request(pair, arg))
        elif kind == "segstage":
            assert isinstance(arg, str)
            segmented_stage(pair, arg)
        elif kind == "segread":
            assert isinstance(arg, str)
            segmented_read(pair, arg)
        elif kind == "idle":  # no host for a while: the board's field loop runs (§8.7)
            assert isinstance(arg, str)
            for _ in range(int(arg)):
                pair.tick += 640
                pair.poll()
        elif kind == "poll":
            pair.poll()
    pair.tick += 1
    pair.ask(b"\x22\xf1\xa0")
    assert pair.c.slots == pair.mock.flash.slots
    assert pair.c.write_count == pair.mock.flash.write_count


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=st.lists(st.tuples(advances, steps), min_size=5, max_size=60),
       start=st.sampled_from(["blank", "slot_a", "slot_b", "both", "torn_b", "field_a",
                              "field_b"]),
       rng_seed=st.integers(0, 2**32 - 1),
       temp=st.sampled_from([30.0, 5.0, 55.0, 25.0]),
       max_rate=st.sampled_from([1000, 200]))
def test_uds_responses_are_byte_identical(host_lib: CLibrary,
                                          plan: list[tuple[int, tuple[str, bytes | str]]],
                                          start: str, rng_seed: int, temp: float,
                                          max_rate: int) -> None:
    a = make_record(7, seed=1)
    b = make_record(8, seed=2)
    fa = make_record(7, seed=1, flags=1 | FLAG_FIELD)
    slots: tuple[bytes | None, bytes | None] = {
        "blank": (None, None), "slot_a": (a, None), "slot_b": (None, b), "both": (a, b),
        "torn_b": (a, b[:300] + b"\xff" * 348), "field_a": (fa, None), "field_b": (a, fa[:8] + (
            8).to_bytes(4, "little") + fa[12:]),
    }[start]
    if start == "field_b":  # the FIELD record in B, newer than A: reseal after the sequence
        slots = (a, seal(slots[1]))  # type: ignore[arg-type]
    source = Still(temp, (0.4, -0.3, 0.25), (0.01, -0.02, 1.0), step_c=1.5)
    pair = new_pair(host_lib, slots=slots, rng_seed=rng_seed, source=source,
                    max_rate=max_rate, write_count=3 if start != "blank" else 0)
    run(pair, plan)


def test_a_full_calibration_transaction(host_lib: CLibrary) -> None:
    """The station's transaction, every response compared, then the compensated stream."""
    source = Still(33.0, (0.4, -0.3, 0.25), (0.01, -0.02, 1.0))
    pair = new_pair(host_lib, slots=(make_record(7, seed=1), None), rng_seed=3, source=source,
                    max_rate=1000)
    plan: list[tuple[int, tuple[str, bytes | str]]] = [
        (1, ("req", bytes.fromhex("22f180"))),
        (1, ("req", bytes.fromhex("22f1a0"))),
        (1, ("unlock", b"")),
        (1, ("stage", "ok")),
        (1, ("req", bytes.fromhex("31010201"))),
        (1, ("req", bytes.fromhex("3101020201"))),
        (1, ("req", bytes.fromhex("22f1a2"))),
        (1, ("req", bytes.fromhex("1101"))),
        (1, ("req", bytes.fromhex("22f1a0"))),  # still booting: 7F 22 10 from both
        (4, ("req", bytes.fromhex("22f1a0"))),
        (1, ("req", bytes.fromhex("22f1a3"))),
        (1, ("req", bytes.fromhex("31010200c800"))),  # stream at 200 Hz
        (16, ("poll", b"")),
        (64, ("poll", b"")),
        (1, ("req", bytes.fromhex("31030200"))),
        (1, ("req", bytes.fromhex("31020200"))),
    ]
    run(pair, plan)
    st_ = pair.c.status()
    assert st_.active_slot == 1 and st_.calibrated and st_.samples > 0


def test_lockout_s3_and_boot_window(host_lib: CLibrary) -> None:
    """Fixed plans for the timers, which random plans reach too rarely."""
    pair = new_pair(host_lib, slots=(None, None), rng_seed=11, source=Still(30.0, (0, 0, 0),
                    (0, 0, 1)), max_rate=1000)
    plan: list[tuple[int, tuple[str, bytes | str]]] = [
        (0, ("wrong_key", b"")), (1, ("wrong_key", b"")), (1, ("wrong_key", b"")),  # 35 35 36
        (1, ("req", b"\x27\x01")),            # 37: locked out
        (1, ("req", b"\x11\x01")),            # reset: the lockout restarts, attempts kept
        (1, ("req", b"\x10\x03")),            # 10: still booting
        (3, ("req", b"\x10\x03")),
        (1, ("req", b"\x27\x01")),            # 37
        (639, ("req", b"\x27\x01")),          # 1/64 s short of 10 s after the reset: 37
        (1, ("req", b"\x27\x01")),            # lockout over: a seed
        (1, ("right_key", b"")),
        (320, ("req", b"\x3e\x00")),          # exactly S3: still extended and unlocked
        (321, ("req", b"\x27\x01")),          # past S3: default session, 7F
        (1, ("unlock", b"")),
        (1, ("stage", "ok")),
        (321, ("req", b"\x31\x01\x02\x01")),  # S3 dropped the session and the staged record
    ]
    run(pair, plan)
    answers = "\n".join(pair.log)
    for nrc in ("7f2735", "7f2736", "7f2737", "7f1010", "7f317f"):
        assert nrc in answers, nrc


def test_field_updates_write_back_and_survive_a_reset(host_lib: CLibrary) -> None:
    """SPEC §8.7 on both boards: windows, points, write-backs into the other slot, the
    FIELD_STATE record, a host's visit suspending them, and a reset; every answer, every
    sample and the flash compared."""
    source = Still(5.0, (0.4, -0.3, 0.25), (0.01, -0.02, 1.0), step_c=3.0)  # 5 -> 65 °C
    pair = new_pair(host_lib, slots=(make_record(7, seed=1, flags=1 | FLAG_FIELD), None),
                    rng_seed=5, source=source, max_rate=1000)
    plan: list[tuple[int, tuple[str, bytes | str]]] = []
    for _ in range(40):  # 400 s idle: steps every 30 s give new points
        plan.append((640, ("poll", b"")))
    plan += [(1, ("req", bytes.fromhex("22f1a4"))), (1, ("req", bytes.fromhex("22f1a0"))),
             (64, ("poll", b"")),  # a host was here: no samples of its visit
             (1, ("segread", "field")), (1, ("req", bytes.fromhex("1101"))),
             (640, ("poll", b"")), (640, ("poll", b"")), (1, ("req", bytes.fromhex("22f1a4")))]
    for _ in range(20):
        plan.append((640, ("poll", b"")))
    plan += [(1, ("req", bytes.fromhex("22f1a4"))), (1, ("segread", "active"))]
    run(pair, plan)
    fs = FieldState.decode(pair.mock.handle_request(bytes.fromhex("22f1a4"), pair.now_s)[0][1][3:])
    assert fs.flags & FieldFlags.ENABLED and fs.writes > 0 and fs.points >= fs.writes
    assert pair.mock.counters.field_writes >= 10 and pair.c.status().field_writes == (
        pair.mock.counters.field_writes)
    assert pair.mock.active_slot == pair.c.status().active_slot
    rec = decode_record(pair.c.read_slot(pair.mock.active_slot or 0), UID)
    assert rec.t_min < 10.0 and rec.t_max > 40.0  # the range grew to the field points
