"""Field updates on the simulated board (SPEC §8.7): its own still windows, the write-back
policy, the rules that keep a host from ever seeing the state change under it, and the
state read back through FIELD_STATE, before and after a reset and a torn write.

The board is driven directly (no pty): ``fw.stream(sim_t, now)`` is its idle loop, so a
test decides exactly how much board time passes and when a host speaks.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from firmware_protocol.estimator import EstimatorConfig, SensorEstimator
from firmware_protocol.field import FLAG_FIELD, FieldFlags, FieldPolicy, FieldState
from firmware_protocol.nvm import NvmRecord, check_slot, decode_record, encode_record
from firmware_protocol.services import NvmStatus
from mocks.board import Board
from mocks.firmware import BoardIdentity, BoardSpec, python_board
from mocks.flash import Flash
from mocks.physics import BoardTruth, SampleBlock, draw_truth

SECRET = b"unit-test product secret 32bytes"
UID = bytes(range(40, 52))
RATE_C_PER_S = 0.02  # 1 °C every 50 s: slow enough to be still, fast enough to pass the gate
POLICY = FieldPolicy(window_s=10.0, write_points=3, min_interval_h=0.0, max_interval_h=24.0)


class RampSource:
    """A still board whose temperature climbs steadily; offsets exactly the truth's."""

    def __init__(self, truth: BoardTruth, t0_c: float = 20.0) -> None:
        self.truth = truth
        self.t0_c = t0_c

    def samples(self, t0_s: float, dt_s: float, n: int) -> SampleBlock:
        t = t0_s + dt_s * np.arange(n, dtype=np.float64)
        temp = self.t0_c + RATE_C_PER_S * t
        gyro = self.truth.gyro.offset(temp)
        accel = np.asarray(self.truth.gravity) + self.truth.accel.offset(temp)
        return SampleBlock(t_s=t, temp_c=temp, gyro_dps=gyro, accel_g=accel)


def record(truth: BoardTruth, flags: int, sequence: int = 1) -> bytes:
    cfg = EstimatorConfig()
    gyro, accel = SensorEstimator(cfg), SensorEstimator(cfg)
    for t in np.arange(-20.0, 15.0, 1.5):
        gyro.add(float(t), truth.gyro.offset(float(t)).tolist())
        accel.add(float(t), truth.accel.offset(float(t)).tolist())
    return encode_record(NvmRecord(
        sequence=sequence, uid=UID, model=0, flags=flags, breakpoint=25.0, t_ref=25.0,
        min_dt=1.0, n_cap=3000.0, decay=0.9, t_min=-20.0, t_max=15.0, min_spread=2.0,
        cal_time=1_700_000_000, station_id="FACTORY", gyro_state=tuple(gyro.state),
        accel_state=tuple(accel.state)))


def board(truth: BoardTruth, flags: int = NvmRecord.FLAG_CENTRED | FLAG_FIELD,
          protocol: str = "1.1", flash: Flash | None = None) -> Board:
    if flash is None:
        flash = Flash()
        flash.program(0, record(truth, flags))
    return python_board(BoardSpec(BoardIdentity(uid=UID, serial="IMU-F0001"), SECRET, RampSource(truth),
                         rng=np.random.default_rng(3), flash=flash, field_policy=POLICY,
                         field_sample_hz=2.0, protocol=protocol))  # type: ignore[arg-type]


def run(fw: Board, until_s: float, now: float = 0.0, step_s: float = 5.0) -> None:
    """The board's idle loop up to board time ``until_s`` (real time stands at ``now``)."""
    t = fw.sim_t
    while t < until_s:
        t = min(until_s, t + step_s)
        fw.stream(t, now)


def field_state(fw: Board, now: float) -> FieldState:
    resp = fw.handle_request(bytes.fromhex("22f1a4"), now)[0][1]
    assert resp[:3] == bytes.fromhex("62f1a4")
    return FieldState.decode(resp[3:])


def status(fw: Board, now: float) -> NvmStatus:
    return NvmStatus.decode(fw.handle_request(bytes.fromhex("22f1a0"), now)[0][1][3:])


@pytest.fixture
def truth() -> BoardTruth:
    return draw_truth(np.random.default_rng(11))


def test_points_are_formed_written_back_and_survive_a_reset(truth: BoardTruth) -> None:
    fw = board(truth)
    accel_before = decode_record(fw.flash.read(0), UID).accel_state
    run(fw, 400.0)  # 20 -> 28 °C: about 8 points through the 1 °C gate
    assert fw.counters.field_writes >= 2
    st = status(fw, now=100.0)
    newest = st.active_slot
    assert newest is not None and st.slot_valid == (True, True)
    rec = decode_record(fw.flash.read(newest), UID)
    assert rec.sequence == 1 + fw.counters.field_writes  # sequence + 1 per write
    assert rec.flags & FLAG_FIELD and rec.accel_state == accel_before  # gyro only
    assert rec.t_max >= 20.0  # the range grows to the field points
    fs = field_state(fw, now=100.0)
    assert fs.flags & FieldFlags.ENABLED and fs.flags & FieldFlags.SUSPENDED  # we just asked
    assert fs.writes == fw.counters.field_writes and fs.points >= 3 * fs.writes
    assert fs.base_sequence == rec.sequence and fs.source_slot == newest
    # the field state holds the factory points plus every point accepted since boot
    factory = decode_record(record(truth, NvmRecord.FLAG_CENTRED | FLAG_FIELD), UID)
    n_factory = factory.gyro_state[0] + factory.gyro_state[17]
    assert fs.gyro_state[0] + fs.gyro_state[17] == n_factory + fs.points
    assert rec.gyro_state[0] + rec.gyro_state[17] == n_factory + fs.points - fs.unsaved
    saved = rec.gyro_state
    fw.reset(now=200.0)
    after = field_state(fw, now=200.0)
    assert after.points == 0 and after.writes == 0 and after.unsaved == 0
    assert after.source_slot == newest and after.base_sequence == rec.sequence
    assert after.gyro_state == saved  # what was written is what the board runs after a reset
    assert fw.active_record is not None and fw.active_record.sequence == rec.sequence


def test_the_board_compensates_with_its_record_not_with_unsaved_points(truth: BoardTruth) -> None:
    fw = board(truth, protocol="1.1")
    fw.core.field.policy = dataclasses.replace(POLICY, write_points=1000)  # never write
    run(fw, 300.0)
    fs = FieldState.decode(fw.core.field.state(False).encode())
    assert fs.unsaved > 0 and fs.flags & FieldFlags.DIRTY
    assert fw.counters.field_writes == 0 and fw.active_slot == 0
    assert fw.active_record is not None
    assert fs.gyro_state != fw.active_record.gyro_state  # RAM moved on, compensation did not


def test_a_host_suspends_field_updates(truth: BoardTruth) -> None:
    fw = board(truth)
    fw.handle_request(bytes.fromhex("22f180"), now=10.0)  # any request: attached for S3
    run(fw, 200.0, now=12.0)
    assert fw.core.field.points == 0 and fw.counters.field_writes == 0
    run(fw, 400.0, now=16.0)  # 6 s after the request: back to the field
    assert fw.core.field.points > 0
    # a stream started since boot keeps it off until the next reset, whatever the time
    fw.handle_request(bytes.fromhex("31010200"), now=20.0)
    fw.handle_request(bytes.fromhex("31020200"), now=20.0)
    points = fw.core.field.points
    run(fw, 800.0, now=60.0)
    assert fw.core.field.points == points
    fw.reset(now=60.0)
    run(fw, 1200.0, now=70.0)
    assert fw.core.field.points > 0
    # the extended session suspends too
    fw.handle_request(bytes.fromhex("1003"), now=80.0)
    points = fw.core.field.points
    run(fw, 1400.0, now=84.0)
    assert fw.core.field.points == points


def test_power_lost_during_a_field_write_keeps_the_old_slot(truth: BoardTruth,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    fw = board(truth)
    program = Flash.program
    torn: list[int] = []

    def tear(self: Flash, slot: int, data: bytes, brownout_at: int | None = None):  # type: ignore[no-untyped-def]
        torn.append(slot)
        return program(self, slot, data, brownout_at=300)  # power gone at byte 300 of 648

    monkeypatch.setattr(Flash, "program", tear)
    run(fw, 400.0)
    assert torn, "no field write happened"
    monkeypatch.setattr(Flash, "program", program)
    assert not check_slot(fw.flash.read(1), UID).valid  # the slot being written is torn
    fw.reset(now=0.0)  # the board comes back from the power loss
    assert fw.active_slot == 0 and fw.active_record is not None
    assert fw.active_record.sequence == 1  # the factory record is in force


def test_no_field_updates_without_the_flag_or_on_a_v1_0_board(truth: BoardTruth) -> None:
    for fw in (board(truth, flags=NvmRecord.FLAG_CENTRED), board(truth, protocol="1.0")):
        run(fw, 400.0)
        assert fw.core.field.points == 0 and fw.counters.field_writes == 0
        assert fw.flash.write_count == 1  # the factory program only
    v10 = board(truth, protocol="1.0")
    assert v10.handle_request(bytes.fromhex("22f1a4"), 0.0)[0][1] == bytes.fromhex("7f2231")


def test_writes_are_spaced_by_the_minimum_interval(truth: BoardTruth) -> None:
    fw = board(truth)
    fw.core.field.policy = dataclasses.replace(POLICY, write_points=1, min_interval_h=0.05)  # 180 s
    run(fw, 900.0)
    assert 2 <= fw.counters.field_writes <= 900.0 / 180.0 + 1
