"""The board's protocol logic (mocks.firmware), driven directly: no pty, no bus, no threads.

Time is explicit: ``now`` (real seconds) for S3, lockout and reboot; ``sim_t``
for samples. So every timing rule is tested without sleeping.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol.messages import INVALID_RAW, Scales, Status
from firmware_protocol.nvm import ERASED, RECORD_SIZE, seal, select_boot_slot
from firmware_protocol.services import (
    LOCKOUT_S,
    S3_MS,
    CommitResult,
    Identity,
    NvmStatus,
    StreamResult,
    VerifyResult,
    compute_key,
)
from mocks.board import Board as MockBoard
from mocks.chamber import Profile
from mocks.faults import FaultConfig
from mocks.firmware import BROWNOUT_OFF_S, BoardIdentity, BoardSpec, python_board
from mocks.flash import Flash
from mocks.physics import BoardPhysics, BoardTruth, SampleBlock, draw_truth

SECRET = b"unit-test product secret 32bytes"
UID = bytes(range(1, 13))
OTHER_UID = bytes(range(101, 113))


class ConstantSource:
    """A still board at one temperature, offsets exactly the truth's: no noise at all."""

    def __init__(self, truth: BoardTruth, temp_c: float = 30.0, gyro_extra: float = 0.0) -> None:
        self.truth = truth
        self.temp_c = temp_c
        self.gyro_extra = gyro_extra

    def samples(self, t0_s: float, dt_s: float, n: int) -> SampleBlock:
        t = t0_s + dt_s * np.arange(n, dtype=np.float64)
        temp = np.full(n, self.temp_c)
        gyro = self.truth.gyro.offset(temp) + self.gyro_extra
        accel = np.asarray(self.truth.gravity) + self.truth.accel.offset(temp)
        return SampleBlock(t_s=t, temp_c=temp, gyro_dps=gyro, accel_g=accel)


@dataclass
class Board:
    fw: MockBoard
    truth: BoardTruth

    def send(self, req: bytes | str, now: float = 0.0) -> list[tuple[float, bytes]]:
        data = bytes.fromhex(req) if isinstance(req, str) else req
        return self.fw.handle_request(data, now)

    def req(self, req: bytes | str, now: float = 0.0) -> bytes:
        out = self.send(req, now)
        assert len(out) == 1, out
        assert out[0][0] == 0.0
        return out[0][1]

    def unlock(self, now: float = 0.0) -> None:
        assert self.req("1003", now)[:2] == b"\x50\x03"
        seed = self.req("2701", now)[2:]
        key = compute_key(SECRET, self.fw.uid, seed)
        assert self.req(b"\x27\x02" + key, now) == b"\x67\x02"

    def status(self, now: float = 0.0) -> NvmStatus:
        resp = self.req("22f1a0", now)
        assert resp[:3] == b"\x62\xf1\xa0"
        return NvmStatus.decode(resp[3:])

    def write(self, record: bytes, now: float = 0.0) -> CommitResult:
        """Stage and commit (already unlocked)."""
        assert self.req(b"\x2e\xf1\xb0" + record, now) == b"\x6e\xf1\xb0"
        resp = self.req("31010201", now)
        assert resp[:4] == b"\x71\x01\x02\x01", resp.hex()
        return CommitResult.decode(resp[4:])


def nrc(sid: int, code: int) -> bytes:
    return bytes([0x7F, sid, code])


@pytest.fixture
def truth() -> BoardTruth:
    return draw_truth(np.random.default_rng(7))


@pytest.fixture
def board(truth: BoardTruth) -> Board:
    ident = BoardIdentity(uid=UID, serial="IMU-S0001", node_id=0)
    fw = python_board(BoardSpec(ident, SECRET, ConstantSource(truth), rng=np.random.default_rng(1)))
    return Board(fw, truth)


# -- identity and simple reads ---------------------------------------------------------


def test_identity_read(board: Board) -> None:
    resp = board.req("22f180")
    assert resp[:3] == b"\x62\xf1\x80"
    ident = Identity.decode(resp[3:])
    assert ident.uid == UID
    assert ident.serial == "IMU-S0001"
    assert ident.protocol_version == 0x0101 and ident.nvm_layout_version == 1  # v1.1, layout 1
    assert ident.gyro_lsb == pytest.approx(1 / 131) and ident.temp_lsb == pytest.approx(0.01)
    assert board.req("22f18c")[3:].rstrip(b"\0") == b"IMU-S0001"


def test_fresh_board_has_no_calibration(board: Board) -> None:
    st_ = board.status()
    assert st_.active_slot is None and st_.slot_valid == (False, False)
    assert st_.write_count == 0 and not st_.staged
    assert board.req("22f1a3") == nrc(0x22, 0x22)
    assert board.req("22f1a1")[3:] == ERASED
    board.req("31010200")
    samples = board.fw.stream(0.5)
    assert samples and all(s.status & Status.NO_CAL for s in samples)
    assert not any(s.status & Status.COMPENSATED for s in samples)


def test_stream_rate_did_and_results(board: Board) -> None:
    assert board.req("22f1c0") == b"\x62\xf1\xc0" + struct.pack("<H", 100)
    assert board.req("2ef1c0" + struct.pack("<H", 50).hex()) == b"\x6e\xf1\xc0"
    assert board.req("31010200") == b"\x71\x01\x02\x00"
    samples = board.fw.stream(1.0)
    assert len(samples) == 51  # t = 0, 0.02, ..., 1.0
    assert [s.seq for s in samples] == list(range(51))
    assert [s.t_us for s in samples] == [20_000 * k for k in range(51)]
    res = StreamResult.decode(board.req("31030200")[4:])
    assert res == StreamResult(running=True, rate=50, sent=51)
    assert board.req("31020200") == b"\x71\x02\x02\x00"
    assert board.fw.stream(2.0) == []
    # restarting keeps counting seq, at the rate given in the request
    board.req("31010200" + struct.pack("<H", 10).hex())
    again = board.fw.stream(2.5)
    assert again[0].seq == 51 and len(again) == 6


# -- sessions ------------------------------------------------------------------------


def test_session_rules(board: Board) -> None:
    rec = b"\x2e\xf1\xb0" + bytes(RECORD_SIZE)
    assert board.req("2701") == nrc(0x27, 0x7F)
    assert board.req(rec) == nrc(0x2E, 0x7F)
    assert board.req("31010201") == nrc(0x31, 0x7F)
    assert board.req("1003") == bytes.fromhex("5003003201f4")
    assert board.req(rec) == nrc(0x2E, 0x33)  # extended but locked
    assert board.req("31010201") == nrc(0x31, 0x33)
    assert board.req("1001") == bytes.fromhex("5001003201f4")
    assert board.fw.session == 0x01


def test_s3_timeout_relocks_and_tester_present_keeps_alive(board: Board) -> None:
    s3 = S3_MS / 1000
    board.unlock(now=0.0)
    assert board.req("3e00", now=s3 - 0.5) == b"\x7e\x00"
    assert board.send("3e80", now=2 * s3 - 1.0) == []  # suppressed, still a keep-alive
    assert board.fw.unlocked
    assert board.req("2701", now=3 * s3 - 1.5)[:2] == b"\x67\x01"  # extended, unlocked
    assert board.req("2701", now=4 * s3)[:3] == nrc(0x27, 0x7F)  # > S3 of silence
    assert board.fw.session == 0x01 and not board.fw.unlocked


def test_session_change_discards_staged(board: Board, make_record) -> None:
    board.unlock()
    board.req(b"\x2e\xf1\xb0" + make_record(UID, 1, board.truth))
    assert board.status().staged
    board.req("1003")
    assert not board.status().staged


# -- security access -------------------------------------------------------------------


def test_wrong_keys_lock_out_then_right_key_unlocks(board: Board) -> None:
    board.req("1003")
    bad = b"\x27\x02" + bytes(16)
    for expected in (0x35, 0x35, 0x36):
        seed = board.req("2701", now=1.0)
        assert seed[:2] == b"\x67\x01" and any(seed[2:])
        assert board.req(bad, now=1.0) == nrc(0x27, expected)
    assert board.req("2701", now=2.0) == nrc(0x27, 0x37)
    # a session change does not reset the counter or the delay
    board.req("1001", now=3.0)
    board.req("1003", now=3.0)
    assert board.req("2701", now=3.5) == nrc(0x27, 0x37)
    board.req("3e00", now=7.0)  # keep the extended session (S3) alive
    assert board.req("2701", now=1.0 + LOCKOUT_S - 0.1) == nrc(0x27, 0x37)
    seed = board.req("2701", now=1.0 + LOCKOUT_S + 0.01)[2:]
    key = compute_key(SECRET, UID, seed)
    assert board.req(b"\x27\x02" + key, now=1.0 + LOCKOUT_S + 0.02) == b"\x67\x02"
    # unlocked: the seed is all zeros
    assert board.req("2701", now=12.0) == b"\x67\x01" + bytes(16)


def test_reset_during_lockout_restarts_the_delay(board: Board) -> None:
    board.req("1003")
    for _ in range(3):
        board.req("2701", now=0.0)
        board.req(b"\x27\x02" + bytes(16), now=0.0)
    assert board.req("1101", now=9.0) == b"\x51\x01"
    board.req("1003", now=9.5)
    assert board.req("2701", now=12.0) == nrc(0x27, 0x37)  # 10 s from the reset
    board.req("3e00", now=16.0)
    assert board.req("2701", now=18.9) == nrc(0x27, 0x37)
    assert board.req("2701", now=19.1)[:2] == b"\x67\x01"


def test_seed_is_single_use(board: Board) -> None:
    board.req("1003")
    seed = board.req("2701")[2:]
    assert board.req(b"\x27\x02" + bytes(16)) == nrc(0x27, 0x35)
    key = compute_key(SECRET, UID, seed)
    assert board.req(b"\x27\x02" + key) == nrc(0x27, 0x24)  # the seed was consumed


# -- NVM transaction ---------------------------------------------------------------------


def test_stage_commit_verify_reset_then_compensated(board: Board, make_record) -> None:
    board.req("31010200")
    raw = board.fw.stream(1.0)
    assert all(s.status & Status.NO_CAL for s in raw)
    raw_gyro = np.mean([s.gyro for s in raw], axis=0) / 131
    np.testing.assert_allclose(raw_gyro, board.truth.gyro.offset(30.0), atol=0.01)

    record = make_record(UID, 1, board.truth)
    board.unlock()
    result = board.write(record)
    assert result == CommitResult(slot=0, sequence=1)
    assert board.req("22f1a1")[3:] == record
    verify = VerifyResult.decode(board.req("3101020200")[4:])
    assert verify.valid and verify.sequence == 1
    assert verify.crc32 == struct.unpack("<I", record[-4:])[0]
    assert board.status().active_slot is None  # takes effect at the next boot
    assert board.req("1101", now=1.0) == b"\x51\x01"
    assert board.req("22f1a0", now=1.01) == nrc(0x22, 0x10)  # still booting
    status = board.status(now=1.2)
    assert status.active_slot == 0 and status.slot_seq == (1, 0) and status.write_count == 1
    assert board.req("22f1a3", now=1.2)[3:] == record
    assert board.fw.session == 0x01 and not board.fw.unlocked and not board.fw.streaming

    board.req("31010200", now=1.3)
    out = board.fw.stream(2.0)
    assert out[0].seq == 0  # a boot restarts seq
    assert all(s.status & Status.COMPENSATED for s in out)
    assert not any(s.status & (Status.NO_CAL | Status.OUT_OF_RANGE) for s in out)
    gyro = np.mean([s.gyro for s in out], axis=0) / 131
    accel = np.mean([s.accel for s in out], axis=0) / 16384
    np.testing.assert_allclose(gyro, 0.0, atol=2 / 131)
    np.testing.assert_allclose(accel, board.truth.gravity, atol=2 / 16384)


def test_second_write_goes_to_the_other_slot(board: Board, make_record) -> None:
    board.unlock()
    board.write(make_record(UID, 1, board.truth))
    board.req("1101", now=0.0)
    board.unlock(now=1.0)
    assert board.write(make_record(UID, 2, board.truth), now=1.0) == CommitResult(1, 2)
    board.req("1101", now=1.0)
    status = board.status(now=2.0)
    assert status.active_slot == 1 and status.slot_seq == (1, 2) and status.write_count == 2


def test_out_of_range_clamps(board: Board, make_record) -> None:
    board.unlock()
    board.write(make_record(UID, 1, board.truth, t_min=-20.0, t_max=20.0))  # board is at 30 °C
    board.req("1101")
    board.req("31010200", now=1.0)
    out = board.fw.stream(0.5)
    assert all(s.status & Status.OUT_OF_RANGE and s.status & Status.COMPENSATED for s in out)
    expected = board.truth.gyro.offset(30.0) - board.truth.gyro.offset(20.0)
    np.testing.assert_allclose(np.mean([s.gyro for s in out], axis=0) / 131, expected,
                               atol=2 / 131)


def test_brownout_leaves_old_calibration(board: Board, make_record) -> None:
    board.unlock()
    old = make_record(UID, 1, board.truth)
    board.write(old)
    board.req("1101")
    board.unlock(now=1.0)
    board.fw.faults = FaultConfig(brownout=1)
    board.req(b"\x2e\xf1\xb0" + make_record(UID, 2, board.truth), now=1.0)
    assert board.send("31010201", now=1.0) == []  # power lost: no answer
    assert board.fw.counters.brownouts == 1
    assert board.req("22f1a0", now=1.0 + BROWNOUT_OFF_S / 2) == nrc(0x22, 0x10)
    status = board.status(now=2.0)
    assert status.active_slot == 0 and status.slot_valid == (True, False)
    torn = board.fw.flash.read(1)
    assert torn != ERASED or board.fw.flash.write_count == 2
    assert select_boot_slot(board.fw.flash.read(0), torn, UID) == 0
    assert board.req("22f1a3", now=2.0)[3:] == old
    assert board.fw.session == 0x01 and not board.fw.unlocked
    board.req("31010200", now=2.0)
    assert all(s.status & Status.COMPENSATED for s in board.fw.stream(1.0))
    # the fault was consumed: the retry succeeds, with the same sequence
    board.unlock(now=2.1)
    assert board.write(make_record(UID, 2, board.truth), now=2.1) == CommitResult(1, 2)


def test_flashfail_answers_0x72_and_consumes_the_stage(board: Board, make_record) -> None:
    board.fw.faults = FaultConfig(flashfail=1)
    board.unlock()
    board.req(b"\x2e\xf1\xb0" + make_record(UID, 1, board.truth))
    assert board.req("31010201") == nrc(0x31, 0x72)
    status = board.status()
    assert not status.staged and status.slot_valid == (False, False)
    assert board.req("31010201") == nrc(0x31, 0x24)
    assert board.write(make_record(UID, 1, board.truth)).sequence == 1


def test_slow_sends_response_pending_first(board: Board) -> None:
    board.fw.faults = FaultConfig(slow=4500.0)
    out = board.send("22f180")
    assert [d for d, _ in out] == [0.0, 2.0, 4.0, 4.5]
    assert [r for _, r in out[:3]] == [nrc(0x22, 0x78)] * 3
    assert out[-1][1][:3] == b"\x62\xf1\x80"
    board.fw.faults = FaultConfig(slow=20.0)  # below P2: just late
    assert [d for d, _ in board.send("3e00")] == [0.02]


def test_persisted_flash_survives_a_new_board(tmp_path, truth: BoardTruth, make_record) -> None:
    path = tmp_path / "nvm.json"
    ident = BoardIdentity(uid=UID, serial="IMU-S0001")
    fw = python_board(BoardSpec(ident, SECRET, ConstantSource(truth), flash=Flash(path)))
    b = Board(fw, truth)
    b.unlock()
    record = make_record(UID, 1, truth)
    b.write(record)
    again = python_board(BoardSpec(ident, SECRET, ConstantSource(truth), flash=Flash(path)))
    assert again.active_slot == 0 and again.flash.read(0) == record
    assert again.flash.write_count == 1


def test_flash_program_tears_at_the_brownout_byte() -> None:
    flash = Flash()
    data = bytes(range(256)) * 3
    data = data[:RECORD_SIZE]
    res = flash.program(1, data, brownout_at=100)
    assert not res.complete and res.written == 100
    stored = flash.read(1)
    assert stored[:100] == data[:100] and stored[100:] == ERASED[100:]
    assert flash.program(0, data).complete and flash.read(0) == data
    assert flash.write_count == 2


# -- sample encoding -----------------------------------------------------------------------


def test_saturation_and_invalid_reads(truth: BoardTruth) -> None:
    ident = BoardIdentity(uid=UID, serial="IMU-S0001")
    fw = python_board(BoardSpec(ident, SECRET, ConstantSource(truth, gyro_extra=400.0)))
    fw.handle_request(bytes.fromhex("31010200"), 0.0)
    out = fw.stream(0.1)
    assert all(s.status & Status.SATURATED for s in out)
    assert all(abs(v) == 32767 for s in out for v in s.gyro)
    assert all(INVALID_RAW not in s.gyro for s in out)


def test_seq_and_t_us_wrap(truth: BoardTruth) -> None:
    ident = BoardIdentity(uid=UID, serial="IMU-S0001")
    fw = python_board(BoardSpec(ident, SECRET, ConstantSource(truth), max_backlog=100_000))
    fw.handle_request(bytes.fromhex("2ef1c0e803"), 0.0)  # 1000 Hz
    fw.handle_request(bytes.fromhex("31010200"), 0.0, sim_t=4290.0)
    seqs: list[int] = []
    t_us: list[int] = []
    t = 4290.0
    while len(seqs) < 70_000:
        t += 5.0
        for s in fw.stream(t):
            seqs.append(s.seq)
            t_us.append(s.t_us)
    assert seqs[:3] == [0, 1, 2]
    assert all((b - a) % 65536 == 1 for a, b in zip(seqs, seqs[1:], strict=False))
    assert 65535 in seqs and seqs.count(0) == 2
    backward = [i for i in range(1, len(t_us)) if t_us[i] < t_us[i - 1]]
    assert len(backward) == 1  # 2**32 µs = 4294.97 s after boot
    i = backward[0]
    assert (t_us[i] - t_us[i - 1]) % 2**32 == 1000


def test_backlog_overrun_drops_and_flags(truth: BoardTruth) -> None:
    ident = BoardIdentity(uid=UID, serial="IMU-S0001")
    fw = python_board(BoardSpec(ident, SECRET, ConstantSource(truth), max_backlog=50))
    fw.handle_request(bytes.fromhex("31010200"), 0.0)
    out = fw.stream(0.99)  # 100 due, 50 kept
    assert len(out) == 50 and out[0].seq == 50 and out[0].status & Status.OVERRUN
    assert not any(s.status & Status.OVERRUN for s in out[1:])
    assert fw.counters.samples_dropped == 50


def test_stall_silences_board_then_resumes(truth: BoardTruth) -> None:
    ident = BoardIdentity(uid=UID, serial="IMU-S0001")
    fw = python_board(BoardSpec(ident, SECRET, ConstantSource(truth), faults=FaultConfig(stall=1.0),
                       stall_window_s=(0.5, 0.5)))
    fw.handle_request(bytes.fromhex("31010200"), 0.0)
    got = []
    for k in range(1, 30):  # 0.1 s steps, real and simulated alike
        got.append((k, fw.stream(0.1 * k, now=0.1 * k)))
        if k == 10:
            assert fw.handle_request(bytes.fromhex("3e00"), 1.0) == []  # not answering
    silent = [k for k, s in got if not s]
    assert silent == [5, 6, 7, 8, 9, 10, 11, 12, 13, 14]
    first_after = got[14][1][0]
    assert first_after.status & Status.OVERRUN
    assert first_after.seq == 141  # samples 41 … 140 (due while stalled) were dropped
    assert fw.counters.stalls == 1
    assert fw.handle_request(bytes.fromhex("3e00"), 2.0) == [(0.0, b"\x7e\x00")]


def test_physics_source_streams_through(truth: BoardTruth) -> None:
    rng = np.random.default_rng(3)
    src = BoardPhysics(truth, Profile.default(), rng)
    fw = python_board(BoardSpec(BoardIdentity(uid=UID, serial="IMU-S0001", scales=Scales()), SECRET, src))
    fw.handle_request(bytes.fromhex("31010200"), 0.0)
    out = fw.stream(2.0)
    assert len(out) == 201
    temp = np.mean([s.temp for s in out]) * 0.01
    assert temp == pytest.approx(float(src.board_temperature(1.0)), abs=0.1)


# -- every refusal ---------------------------------------------------------------------------

def _bad_records(make_record, truth: BoardTruth) -> dict[str, bytes]:
    good = make_record(UID, 1, truth)
    body = bytearray(good)
    bad_magic = bytearray(good)
    bad_magic[0] ^= 0xFF
    bad_t = bytearray(good)
    struct.pack_into("<f", bad_t, 48, 90.0)  # t_min > t_max
    return {
        "good": good,
        "bad_crc": bytes(body[:-1]) + bytes([body[-1] ^ 1]),
        "bad_magic": seal(bytes(bad_magic)),
        "wrong_uid": make_record(OTHER_UID, 1, truth),
        "t_min_gt_t_max": seal(bytes(bad_t)),
        "erased": ERASED,
    }


MALFORMED: list[tuple[str, str, str, int]] = [
    # (name, state, request hex or record name, expected NRC)
    ("empty", "default", "", 0x13),
    ("unknown SID", "default", "85", 0x11),
    ("unknown SID with data", "default", "1901ff", 0x11),
    ("session no sub", "default", "10", 0x13),
    ("session unknown sub", "default", "1002", 0x12),
    ("session too long", "default", "100300", 0x13),
    ("reset no sub", "default", "11", 0x13),
    ("reset soft", "default", "1103", 0x12),
    ("reset too long", "default", "110100", 0x13),
    ("tester present no sub", "default", "3e", 0x13),
    ("tester present bad sub", "default", "3e01", 0x12),
    ("tester present too long", "default", "3e0000", 0x13),
    ("rdbi no did", "default", "22", 0x13),
    ("rdbi half did", "default", "22f1", 0x13),
    ("rdbi two dids", "default", "22f180f18c", 0x13),
    ("rdbi unknown did", "default", "221234", 0x31),
    ("rdbi write-only did", "default", "22f1b0", 0x31),
    ("rdbi active none", "default", "22f1a3", 0x22),
    ("wdbi no did", "default", "2e", 0x13),
    ("wdbi unknown did", "default", "2e123400", 0x31),
    ("wdbi read-only did", "default", "2ef18000", 0x31),
    ("wdbi rate short", "default", "2ef1c001", 0x13),
    ("wdbi rate zero", "default", "2ef1c00000", 0x31),
    ("wdbi rate too high", "default", "2ef1c0e903", 0x31),
    ("stage in default", "default", "2ef1b000", 0x7F),
    ("stage locked", "extended", "2ef1b000", 0x33),
    ("stage wrong length", "unlocked", "2ef1b0" + "00" * 10, 0x13),
    ("stage bad crc", "unlocked", "bad_crc", 0x31),
    ("stage bad magic", "unlocked", "bad_magic", 0x31),
    ("stage wrong uid", "unlocked", "wrong_uid", 0x31),
    ("stage t_min > t_max", "unlocked", "t_min_gt_t_max", 0x31),
    ("stage erased", "unlocked", "erased", 0x31),
    ("stage wrong seq", "calibrated", "good", 0x31),  # slot has seq 1; 1 is not 2
    ("security default session", "default", "2701", 0x7F),
    ("security default session, no sub", "default", "27", 0x7F),
    ("security no sub", "extended", "27", 0x13),
    ("security unknown level", "extended", "2703", 0x12),
    ("security seed too long", "extended", "270100", 0x13),
    ("sendKey without seed", "extended", "2702" + "00" * 16, 0x24),
    ("sendKey short key", "extended", "2702" + "00" * 15, 0x13),
    ("routine no type", "default", "31", 0x13),
    ("routine bad type", "default", "31040200", 0x12),
    ("routine short id", "default", "310102", 0x13),
    ("routine unknown id", "default", "31011234", 0x31),
    ("stream bad rate", "default", "310102000000", 0x31),
    ("stream rate too high", "default", "31010200e903", 0x31),
    ("stream odd length", "default", "3101020001", 0x13),
    ("stream stop too long", "default", "3102020000", 0x13),
    ("commit default session", "default", "31010201", 0x7F),
    ("commit locked", "extended", "31010201", 0x33),
    ("commit nothing staged", "unlocked", "31010201", 0x24),
    ("commit stop", "unlocked", "31020201", 0x12),
    ("commit too long", "unlocked", "3101020100", 0x13),
    ("verify no slot", "default", "31010202", 0x13),
    ("verify bad slot", "default", "3101020202", 0x31),
    ("verify results", "default", "3103020200", 0x12),
]


@pytest.mark.parametrize(("name", "state", "request_", "code"), MALFORMED,
                         ids=[m[0] for m in MALFORMED])
def test_every_refusal(board: Board, make_record, name: str, state: str, request_: str,
                       code: int) -> None:
    records = _bad_records(make_record, board.truth)
    if state == "calibrated":
        board.unlock()
        board.write(records["good"])
        board.req("1101")
        board.unlock(now=1.0)
    elif state == "unlocked":
        board.unlock()
    elif state == "extended":
        board.req("1003")
    if request_ in records:
        req = b"\x2e\xf1\xb0" + records[request_]
    else:
        req = bytes.fromhex(request_)
    before = board.fw.counters.nrc_sent[code]
    resp = board.req(req, now=1.0)
    sid = req[0] if req else 0
    assert resp == nrc(sid, code), f"{name}: {resp.hex()}"
    assert board.fw.counters.nrc_sent[code] == before + 1


def test_internal_error_is_general_reject(board: Board, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*_: object) -> None:
        raise RuntimeError("flash controller on fire")

    monkeypatch.setattr(board.fw.core.nvm, "status", boom)
    assert board.req("22f1a0") == nrc(0x22, 0x10)
    assert board.fw.counters.internal_errors == 1
    assert board.req("22f180")[:1] == b"\x62"  # and the board carries on


# -- fuzz --------------------------------------------------------------------------------------

_KNOWN_SIDS = [0x10, 0x11, 0x22, 0x27, 0x2E, 0x31, 0x3E]


def _check_answer(req: bytes, out: list[tuple[float, bytes]]) -> None:
    sid = req[0] if req else 0
    if not out:
        # only a suppressed TesterPresent (or a brownout, not configured here) is silent
        assert req == b"\x3e\x80"
        return
    *pending, (_, final) = out
    for _, p in pending:
        assert p == nrc(sid, 0x78)
    if final[0] == 0x7F:
        assert len(final) == 3 and final[1] == sid and final[2] != 0x78
    else:
        assert final[0] == sid + 0x40


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(
    st.binary(max_size=40),
    st.tuples(st.sampled_from(_KNOWN_SIDS), st.binary(max_size=12)).map(
        lambda t: bytes([t[0]]) + t[1]),
    st.binary(min_size=RECORD_SIZE, max_size=RECORD_SIZE).map(lambda b: b"\x2e\xf1\xb0" + b),
), max_size=12), st.booleans())
def test_fuzz_never_raises(requests: list[bytes], unlocked: bool) -> None:
    truth = draw_truth(np.random.default_rng(0))
    fw = python_board(BoardSpec(BoardIdentity(uid=UID, serial="IMU-S0001"), SECRET,
                       ConstantSource(truth), rng=np.random.default_rng(0)))
    b = Board(fw, truth)
    if unlocked:
        b.unlock()
    now = 0.0
    for req in requests:
        now += 0.3  # past any reboot delay
        out = fw.handle_request(req, now, sim_t=now)
        _check_answer(req, out)
        fw.stream(now)
    assert fw.counters.internal_errors == 0
