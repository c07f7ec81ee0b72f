"""The C CAN link (ISO-TP server, SPEC §4) against can-isotp and the Python board, frame for frame.

Two boards with the same identity, secret, flash and seed source: the C board behind
its own ISO-TP server and sample splitter (``CBoard(link="can")``), and
``mocks.firmware.python_board`` behind can-isotp's ``TransportLayerLogic`` with the
fleet's board parameters (``mocks.can_link.ISOTP_PARAMS``), the Python board of the
CAN fleet. A host-side can-isotp stack per board sends the same UDS plan to each:
single- and multi-frame requests (a 651-byte record), single- and multi-frame answers
(identity, a 648-byte memory read), with the host's flow control at BS 0 / STmin 0
and at BS 3 / STmin 1 ms. Every frame each server sends must be the same bytes on
the same identifier, and so must the host's (its flow control answers what it got).
The sample frames are compared with ``encode_can_sample`` of the Python board's
samples.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import isotp
import pytest

from firmware_protocol.messages import can_ids, decode_sample, encode_can_sample
from firmware_protocol.services import compute_key
from mocks.board import Board
from mocks.can_link import ISOTP_PARAMS
from mocks.cfirmware import CBoard, CLibrary
from mocks.firmware import BoardIdentity, BoardSpec, python_board
from mocks.flash import Flash

from .test_diff_uds import FIELD_HZ, FIELD_POLICY, SECRET, UID, SharedRng, Still, make_record

NODE = 7
IDS = can_ids(NODE)
Frames = list[tuple[int, bytes]]


class _Wire:
    """Frames queued for one can-isotp stack (its rxfn) and the frames it sent (txfn)."""

    def __init__(self) -> None:
        self.inbox: deque[isotp.CanMessage] = deque()
        self.sent: Frames = []

    def rx(self, _timeout: float) -> isotp.CanMessage | None:
        return self.inbox.popleft() if self.inbox else None

    def tx(self, msg: isotp.CanMessage) -> None:
        self.sent.append((msg.arbitration_id, bytes(msg.data)))

    def put(self, arb: int, data: bytes) -> None:
        self.inbox.append(isotp.CanMessage(arbitration_id=arb, dlc=len(data), data=data))


def _stack(wire: _Wire, rxid: int, txid: int, params: dict[str, Any]) -> isotp.TransportLayerLogic:
    address = isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=rxid, txid=txid)
    return isotp.TransportLayerLogic(rxfn=wire.rx, txfn=wire.tx, address=address, params=params)


class _Side:
    """One board with a host stack in front of it; ``exchange`` runs one request."""

    def __init__(self, host_params: dict[str, Any], board: CBoard | Board) -> None:
        self.host_wire = _Wire()
        self.host = _stack(self.host_wire, IDS.response, IDS.request, host_params)
        self.board = board
        self.board_frames: Frames = []
        self.host_frames: Frames = []
        self.now_us = 1_000_000
        if isinstance(board, Board):
            self.py_wire = _Wire()
            self.py = _stack(self.py_wire, IDS.request, IDS.response, dict(ISOTP_PARAMS))

    def _board_take(self, frames: Frames) -> Frames:
        if isinstance(self.board, CBoard):
            for arb, data in frames:
                self.board.can_rx(arb, data, self.now_us)
            self.board.can_poll(self.now_us)
            return self.board.take_can()
        for arb, data in frames:
            self.py_wire.put(arb, data)
        self.py.process()
        while self.py.available():
            req = self.py.recv(block=False)
            assert req is not None
            for _, resp in self.board.handle_request(bytes(req), self.now_us / 1e6,
                                                     sim_t=self.now_us / 1e6):
                self.py.send(resp)
        self.py.process()
        out, self.py_wire.sent = self.py_wire.sent, []
        return out

    def exchange(self, req: bytes) -> list[bytes]:
        self.host.send(req)
        answers: list[bytes] = []
        for _ in range(2000):
            self.host.process()
            to_board, self.host_wire.sent = self.host_wire.sent, []
            self.host_frames += to_board
            from_board = self._board_take(to_board)
            self.board_frames += from_board
            for arb, data in from_board:
                self.host_wire.put(arb, data)
            self.host.process()
            while self.host.available():
                got = self.host.recv(block=False)
                assert got is not None
                answers.append(bytes(got))
            self.now_us += 1000
            if answers and answers[-1][2:3] != b"\x78" and not self.host.transmitting() \
                    and not self.host.is_rx_active() and not to_board and not from_board:
                return answers
            time.sleep(0.0002 if self.host.params.stmin or ISOTP_PARAMS["stmin"] else 0)
        raise AssertionError(f"no answer to {req.hex()}: {answers}")


def _boards(lib: CLibrary) -> tuple[CBoard, Board]:
    identity = BoardIdentity(uid=UID, serial="SN-DIFF-CAN", node_id=NODE, max_rate=1000)
    slot_a = make_record(7)
    flash = Flash()
    flash.program(0, slot_a)
    flash.write_count = 0  # as the C board's counter starts
    source = Still(30.0, (0.1, -0.2, 0.05), (0.0, 0.0, 1.0))
    mock = python_board(BoardSpec(identity, SECRET, source, rng=SharedRng(3),  # type: ignore[arg-type]
                         flash=flash, now=0.0, sim_t=0.0, field_policy=FIELD_POLICY,
                         field_sample_hz=FIELD_HZ))
    c = CBoard(identity, SECRET, lib=lib, slots=(slot_a, None), random=SharedRng(3).bytes,
               now_us=0, sample_us=0, link="can", field_policy=FIELD_POLICY,
               field_sample_hz=FIELD_HZ)
    return c, mock


HOST_PARAMS = [
    {"stmin": 0, "blocksize": 0, "tx_padding": 0xCC, "tx_data_length": 8},
    {"stmin": 1, "blocksize": 3, "tx_padding": 0xCC, "tx_data_length": 8},
]


@pytest.mark.parametrize("host_params", HOST_PARAMS, ids=["bs0-st0", "bs3-st1ms"])
def test_isotp_frames_are_identical(host_lib: CLibrary, host_params: dict[str, Any]) -> None:
    c, mock = _boards(host_lib)
    sides = [_Side(host_params, c), _Side(host_params, mock)]
    record = make_record(8)
    plan = [bytes.fromhex("1003"), bytes.fromhex("2701"), b"KEY", bytes.fromhex("22f180"),
            bytes.fromhex("2ef1b0") + record, bytes.fromhex("22f1a0"),
            bytes.fromhex("23221000 0288".replace(" ", "")), bytes.fromhex("31010201"),
            bytes.fromhex("3101020201"), bytes.fromhex("2e f1 c0 01".replace(" ", ""))]
    side_seed: list[bytes] = []
    for req in plan:
        got = []
        for side in sides:
            if req == b"KEY":
                seed = side_seed[sides.index(side)]
                req_k = b"\x27\x02" + compute_key(SECRET, UID, seed)
                got.append(side.exchange(req_k))
            else:
                got.append(side.exchange(req))
        if req == bytes.fromhex("2701"):
            side_seed = [a[-1][2:] for a in got]
            assert side_seed[0] == side_seed[1]
        assert got[0] == got[1], (req.hex(), got)
        assert sides[0].board_frames == sides[1].board_frames, req.hex()
        assert sides[0].host_frames == sides[1].host_frames, req.hex()
    n_board = len(sides[0].board_frames)
    assert n_board > 110  # identity, the seed, the FF/FC of the record, the 648-byte read
    assert all(len(d) == 8 for _, d in sides[0].board_frames)


def test_sample_frames_equal_the_python_splitter(host_lib: CLibrary) -> None:
    c, _ = _boards(host_lib)
    raw = CBoard(c.identity, SECRET, lib=host_lib, slots=(make_record(7), None), link="raw")
    for req in (bytes.fromhex("1003"), bytes.fromhex("310102006400")):  # START_STREAM 100 Hz
        c.can_rx(IDS.request, (bytes([len(req)]) + req).ljust(8, b"\xcc"), 0, 0)
        raw.request(req, 0, 0)
    assert c.status().streaming
    c.take_can()
    c.poll(200_000, 200_000)
    raw.poll(200_000, 200_000)
    frames = c.take_can()
    _, samples = raw.take_raw()
    assert len(samples) == 21 and len(frames) == 3 * len(samples)
    want: Frames = []
    for s in samples:
        want += encode_can_sample(decode_sample(s), NODE)
    assert frames == want
