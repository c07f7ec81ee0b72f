"""The C board's UART side against the v1.1 reference, byte for byte on the wire.

The reference is what ``mocks.serial_link`` does with the host's bytes: the
SPEC §1 receiver (``FrameDecoder``), a LINK_NAK for every frame it drops by
rules 2 to 5 (``Board.link_nak``), the UDS request to
``Board.handle_request`` and each answer framed with the second
delimiter (``Board.uds_frame``). The C board in UART mode gets the
same bytes in the same chunks; what it writes must be the same bytes, and its
receiver counters the decoder's.
"""

from __future__ import annotations

import json
import random
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.errors import MessageError
from firmware_protocol.framing import Frame, FrameDecoder, encode_frame
from firmware_protocol.messages import UdsPayload, decode_payload, uds_payload
from mocks.board import Board
from mocks.cfirmware import CBoard, CLibrary
from mocks.firmware import BoardIdentity, BoardSpec, python_board
from mocks.flash import Flash

SECRET = b"differential test secret 32bytes"
UID = bytes.fromhex("1f003a000551343833383120")


class _Rng:
    def __init__(self, seed: int) -> None:
        self._r = random.Random(seed)

    def bytes(self, n: int) -> bytes:
        return self._r.randbytes(n)


class _Silent:
    """No samples are due in these tests (the stream is never started)."""


def reference_output(fw: Board, dec: FrameDecoder, data: bytes, now: float) -> bytes:
    out = b""
    for ev in dec.feed(data):
        if not isinstance(ev, Frame):
            nak = fw.link_nak(ev.kind)
            out += nak or b""
            continue
        try:
            msg = decode_payload(ev.payload)
        except MessageError:
            out += fw.link_nak("payload") or b""
            continue
        if isinstance(msg, UdsPayload):
            for _, resp in fw.handle_request(msg.data, now, sim_t=now):
                out += fw.uds_frame(resp)
    return out


requests = st.sampled_from([bytes.fromhex(h) for h in (
    "22f180 22f186 1003 1001 3e00 3e80 2701 22f1a0 232210000010 3101020422100002880040 "
    "31010203 11 99").split()])
pieces = st.one_of(
    requests.map(lambda r: encode_frame(uds_payload(r))),
    requests.map(lambda r: encode_frame(uds_payload(r)) + b"\x00"),
    st.tuples(requests, st.integers(0, 40), st.integers(1, 255)).map(
        lambda t: _corrupt(encode_frame(uds_payload(t[0])), t[1], t[2])),
    st.tuples(requests, st.integers(1, 5)).map(lambda t: encode_frame(uds_payload(t[0]))[:-t[1]]),
    st.sampled_from([b"\x00", b"\x01\x00", b"\x02\x01\x00", b"\x55" * 1040,
                     encode_frame(b"\x01"), encode_frame(b"\x02" * 5), encode_frame(b"\x04\x01"),
                     encode_frame(b"\x04"), encode_frame(b"\x07\x07"),
                     encode_frame(b"\x02" + bytes(21))]),
    st.binary(max_size=24),
)


def _corrupt(frame: bytes, i: int, b: int) -> bytes:
    i %= len(frame)
    return frame[:i] + bytes([frame[i] ^ b]) + frame[i + 1:]


@settings(max_examples=200, deadline=None)
@given(parts=st.lists(pieces, min_size=1, max_size=16), seed=st.integers(0, 2**32 - 1))
def test_the_wire_is_byte_identical(host_lib: CLibrary, parts: list[bytes], seed: int) -> None:
    identity = BoardIdentity(uid=UID, serial="SN-DIFF-01")
    fw = python_board(BoardSpec(identity, SECRET, _Silent(), rng=_Rng(seed), flash=Flash(),  # type: ignore[arg-type]
                       now=0.0, sim_t=0.0))
    c = CBoard(identity, SECRET, lib=host_lib, random=_Rng(seed).bytes, link="uart")
    dec = FrameDecoder()
    for k, part in enumerate(parts):
        now = k / 64.0
        want = reference_output(fw, dec, part, now)
        c.rx(part, round(now * 1e6))
        assert c.take_output() == want, part.hex()
    st_ = c.status()
    s = dec.stats
    assert (st_.rx_frames, st_.rx_oversize, st_.rx_cobs, st_.rx_short, st_.rx_crc) == (
        s.frames, s.oversize, s.cobs, s.short, s.crc)
    assert c.status().naks == fw.counters.naks


def test_every_nak_reason_and_the_second_delimiter(host_lib: CLibrary) -> None:
    """SPEC §10.9's LINK_NAK frames, as the C board sends them."""
    vec = json.loads((Path(__file__).resolve().parents[2] / "firmware_protocol" / "vectors"
                      / "link_nak.json").read_text())
    wire = {v["name"]: bytes.fromhex(v["wire"]) for v in vec["vectors"] if "wire" in v}
    c = CBoard(BoardIdentity(uid=UID, serial="SN"), SECRET, lib=host_lib, link="uart")
    good = encode_frame(uds_payload(b"\x3e\x00"))
    cases = {
        "nak_crc": good[:-2] + bytes([good[-2] ^ 0x40]) + b"\x00",
        "nak_cobs": b"\x05\x01\x00",
        "nak_short": b"\x02\x01\x00",
        "nak_oversize": b"\x55" * 1040 + b"\x00",
        "nak_payload": encode_frame(b"\x07\x07"),
    }
    for name, stream in cases.items():
        c.rx(stream, 0)
        assert c.take_output() == wire[name], name
    c.rx(good, 0)
    assert c.take_output() == wire["tester_present_answer"]
    assert c.status().naks == 5
