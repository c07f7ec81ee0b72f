"""The station's service client against a board in the same thread (tests/station/loopback.py).

What issue 11 asks of the v1.1 transfers, checked request by request: exact bytes both
ways on a clean link; the v1.0 transfers for a v1.0 board; every read and write survives
1 % corrupted bytes on the UART and silently damaged data on CAN (the mocks' CAN fault);
a spent budget is a LinkNoiseError that names the measured rate and leaves the board's
NVM as it was; COMMIT and ECUReset whose answers are lost are settled by asking the board,
so the board commits and resets exactly once.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from firmware_protocol import nvm
from firmware_protocol.demo import DEMO_SECRET
from firmware_protocol.services import DID, Session
from mocks.board import Board
from mocks.faults import FaultConfig
from mocks.firmware import BoardIdentity, BoardSpec, python_board
from mocks.physics import draw_truth
from station.errors import LinkNoiseError, ServiceError
from station.transport.client import BoardClient

from ..mocks.test_firmware import ConstantSource
from .loopback import CanLoop, SerialLoop

UID = bytes.fromhex("0a0b0c0d0e0f101112131415")


@pytest.fixture(autouse=True)
def _quiet_udsoncan() -> None:
    logging.getLogger("UdsClient").setLevel(logging.CRITICAL)


def firmware(protocol: str = "1.1") -> Board:
    truth = draw_truth(np.random.default_rng(5))
    return python_board(BoardSpec(BoardIdentity(uid=UID, serial="IMU-L0001"), DEMO_SECRET,
                         ConstantSource(truth), rng=np.random.default_rng(2),
                         protocol=protocol))  # type: ignore[arg-type]


def record(seq: int, tag: float = 1.0) -> bytes:
    st = [0.0] * 34 + [float("nan")]
    st[1] = tag
    return nvm.encode_record(nvm.NvmRecord(
        sequence=seq, uid=UID, model=0, flags=1, breakpoint=25.0, t_ref=25.0, min_dt=1.0,
        n_cap=3000.0, decay=0.9, t_min=-20.0, t_max=85.0, min_spread=2.0, cal_time=7,
        station_id="LOOP", gyro_state=tuple(st), accel_state=tuple(st)))


def transaction(c: BoardClient, fw: Board, seq: int, tag: float = 1.0) -> int:
    """Write, prove and boot one record as the engine does; return the slot."""
    rec = record(seq, tag)
    c.unlock(DEMO_SECRET, UID)
    c.stage(rec)
    res = c.commit()
    assert res.sequence == seq
    assert c.read_slot(res.slot) == rec
    v = c.verify(res.slot)
    assert v.valid and v.crc32 == nvm.record_crc(rec)
    c.reset()
    time.sleep(0.06)  # the board's boot time (real seconds)
    st = c.nvm_status()
    assert st.active_slot == res.slot and st.slot_seq[res.slot] == seq
    assert c.read(DID.NVM_ACTIVE) == rec
    assert fw.flash.read(res.slot) == rec
    return res.slot


def unlocked(stage: bool = True) -> tuple[Board, SerialLoop, BoardClient]:
    """A clean serial board, identified and unlocked, with record(1) staged if ``stage``."""
    fw = firmware()
    loop = SerialLoop(fw)
    c = BoardClient(loop.connection())
    c.identity()
    c.unlock(DEMO_SECRET, UID)
    if stage:
        c.stage(record(1))
    return fw, loop, c


class DropOnce:
    """A tamper hook that loses the first message equal to (or starting with) ``match``."""

    def __init__(self, match: bytes) -> None:
        self.match = match
        self.dropped = 0

    def __call__(self, msg: bytes) -> bytes | None:
        if msg.startswith(self.match) and not self.dropped:
            self.dropped = 1
            return None
        return msg


def requests(loop: SerialLoop | CanLoop, sid: int) -> int:
    return sum(1 for r in loop.conn.sent if r[0] == sid)


def test_clean_v1_1_uses_the_memory_services_and_reads_exact_bytes() -> None:
    fw = firmware()
    loop = SerialLoop(fw)
    c = BoardClient(loop.connection())
    assert c.identity().speaks_v1_1() and c.v11
    assert (c.read_slot(0), c.read_slot(1)) == fw.flash.slots
    # 648 bytes in 64-byte segments: 11 reads per slot, one CHECK_MEMORY each, no 0x22 for them
    assert requests(loop, 0x23) == 22 and requests(loop, 0x22) == 1
    assert transaction(c, fw, 1) == 0
    assert requests(loop, 0x3D) == 11 and requests(loop, 0x2E) == 0  # staged through the buffer
    assert fw.counters.commits == 1 and c.retried == 0


def test_a_v1_0_board_gets_the_v1_0_transfers() -> None:
    fw = firmware("1.0")
    loop = SerialLoop(fw)
    c = BoardClient(loop.connection())
    assert not c.identity().speaks_v1_1() and not c.v11
    assert c.read_slot(0) == fw.flash.read(0)
    assert transaction(c, fw, 1) == 0
    assert requests(loop, 0x23) == requests(loop, 0x3D) == 0
    assert requests(loop, 0x2E) == 1  # one WriteDataByIdentifier NVM_STAGE
    assert fw.counters.nrc_sent[0x11] == 0  # the host never asked for a v1.1 service


def test_one_percent_corrupt_bytes_on_the_uart() -> None:
    fw = firmware()
    loop = SerialLoop(fw, FaultConfig(corrupt=0.01, drop=0.002), seed=7)
    c = BoardClient(loop.connection())
    c.identity()
    for seq in (1, 2, 3):
        assert transaction(c, fw, seq, tag=float(seq)) == (seq - 1) % 2
    assert fw.counters.commits == 3  # every COMMIT exactly once
    assert loop.stats.frame_errors > 0 and fw.counters.naks > 0  # the link really was noisy
    assert c.retried > 0


def test_damaged_data_on_can_is_caught_by_the_segment_crcs() -> None:
    fw = firmware()
    loop = CanLoop(fw, FaultConfig(corrupt=0.005), seed=4)
    c = BoardClient(loop.connection())
    assert c.identity().uid == UID  # confirmed: two answers agreed
    delivered = loop.damaged_delivered
    assert c.read_slot(0) == fw.flash.read(0) and c.read_slot(1) == fw.flash.read(1)
    assert loop.damaged_delivered > delivered  # damaged answers did arrive; none got through


def test_a_hopeless_link_ends_in_a_diagnosis_and_nothing_written() -> None:
    fw = firmware()
    loop = SerialLoop(fw, seed=11)
    c = BoardClient(loop.connection())
    c.identity()
    before = fw.flash.slots
    c.unlock(DEMO_SECRET, UID)
    loop.link_faults = type(loop.link_faults)(FaultConfig(corrupt=0.06), loop.rng)
    with pytest.raises(LinkNoiseError) as err:
        c.stage(record(1))
    msg = str(err.value)
    assert msg.startswith("link too noisy: ") and "% of frames failed CRC" in msg
    rate = int(msg.split(": ")[1].split(" %")[0])
    assert 20 <= rate <= 100 and err.value.rate == pytest.approx(rate / 100, abs=0.01)
    assert fw.flash.slots == before and fw.counters.commits == 0


def test_a_lost_commit_answer_is_settled_by_asking_the_board() -> None:
    fw, loop, c = unlocked()
    loop.tamper_response = drop = DropOnce(bytes.fromhex("71010201"))
    res = c.commit()
    assert (res.slot, res.sequence) == (0, 1) and drop.dropped == 1
    assert fw.counters.commits == 1  # proven through NVM_STATUS and VERIFY, not repeated


def test_a_lost_commit_request_is_sent_again() -> None:
    fw, loop, c = unlocked()
    loop.tamper_request = drop = DropOnce(bytes.fromhex("31010201"))
    assert c.commit().slot == 0 and fw.counters.commits == 1 and drop.dropped == 1


def test_a_lost_reset_answer_means_one_reset() -> None:
    fw, loop, c = unlocked(stage=False)
    boots = fw.counters.boots
    loop.tamper_response = drop = DropOnce(b"\x51\x01")
    c.reset()  # the client is in the extended session, so the reboot shows
    assert fw.counters.boots == boots + 1 and drop.dropped == 1
    time.sleep(0.06)
    assert c.active_session() is Session.DEFAULT


def test_a_segment_damaged_past_the_crc_is_rewritten_before_it_is_staged() -> None:
    fw, loop, c = unlocked(stage=False)
    hit = [0]

    def damage_one_write(req: bytes) -> bytes:
        if req[0] == 0x3D and req[2:4] == b"\x40\x40" and not hit[0]:  # the second segment
            hit[0] = 1
            return req[:-1] + bytes([req[-1] ^ 0x01])  # wrong data, right length
        return req

    loop.tamper_request = damage_one_write
    rec = record(1)
    c.stage(rec)
    assert fw.staged == rec and hit[0] == 1
    assert fw.counters.nrc_sent[0x31] == 1  # STAGE refused the bad buffer once


def test_a_board_that_refuses_the_record_is_a_refusal_not_noise() -> None:
    fw, _loop, c = unlocked(stage=False)
    bad = nvm.encode_record(nvm.NvmRecord(**{**nvm.decode_record(record(1)).__dict__,
                                              "uid": bytes(12)}))
    with pytest.raises(ServiceError) as err:
        c.stage(bad)
    assert not isinstance(err.value, LinkNoiseError)
    assert err.value.nrc == 0x31 and fw.staged is None


def test_a_silent_board_is_not_called_noisy() -> None:
    fw = firmware()
    loop = SerialLoop(fw)
    c = BoardClient(loop.connection(), request_timeout=0.3, retries=2)
    c.identity()
    unheard: list[bytes] = []
    loop.tamper_request = lambda req: unheard.append(req)  # the board hears nothing any more
    with pytest.raises(ServiceError) as err:
        c.nvm_status()
    assert not isinstance(err.value, LinkNoiseError)
    assert "no valid response after 2 attempt(s)" in str(err.value)
    assert len(unheard) == 2  # bounded by retries, not by the noisy-link budget


def test_a_key_the_board_naked_unread_is_sent_again_and_never_risks_the_lockout() -> None:
    """The key is sent once, except when the board says (LINK_NAK) it dropped it unread: at
    1 % damaged bytes every unlock then succeeds (before: 5 of 300 failed after three keys
    whose requests were all NAKed) and no key ever counts towards the lockout."""
    failed, naked_keys = [], 0
    for seed in range(80):
        fw = firmware()
        loop = SerialLoop(fw, FaultConfig(corrupt=0.01), seed=seed)
        c = BoardClient(loop.connection())
        c.identity()
        keys_before = requests(loop, 0x27)
        try:
            c.unlock(DEMO_SECRET, UID)
        except ServiceError as exc:
            failed.append((seed, str(exc)))
        assert fw.core.security.attempts == 0 and fw.core.security.lockout_until is None, seed  # no wrong key, ever
        naked_keys += fw.counters.naks > 0 and requests(loop, 0x27) > keys_before + 2
    assert failed == []
    assert naked_keys > 0  # the line really made the board drop requests
