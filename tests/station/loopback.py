"""A board and a station client in one thread: the client's bytes go through framing and the
mocks' link faults straight into a board (:func:`~mocks.firmware.python_board`), and its answers
come back the same way, before ``send`` returns. No pty, no bus, no thread: every test of the
client's transfer logic is deterministic for a seed, and nothing depends on timing except
the wait for an answer that the faults destroyed (which the client must sit out).

Two links: :class:`SerialLoop` runs the real UART framing (COBS, CRC-16, the station's
frame counters) with :class:`mocks.faults.LinkFaults` in both directions; :class:`CanLoop`
models what ``mocks.can_link`` does to ISO-TP: each board frame is damaged with probability
1-(1-p)^8, a hit on the PCI byte loses the message (an ISO-TP error), a hit elsewhere
changes one data byte and is delivered (the mocks' CAN faults pass damaged data on).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from firmware_protocol.framing import Frame, FrameDecoder, encode_frame
from firmware_protocol.messages import UdsPayload, decode_payload, uds_payload
from firmware_protocol.transfer import isotp_frames
from mocks.board import Board
from mocks.faults import FaultConfig, LinkFaults
from station.model import Transport
from station.transport.base import KIND_DEFAULTS, LinkStats
from station.transport.base import QueueConnection as _QueueConnection

Tamper = Callable[[bytes], bytes | None]


class _Conn(_QueueConnection):
    """The station's own queue connection, with what it sent kept for the tests."""

    def __init__(self, link: _Loop) -> None:
        super().__init__(link.url, link.request)
        self.board_link = link  # type: ignore[assignment]
        self.sent: list[bytes] = []

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        self.sent.append(bytes(payload))
        super().specific_send(payload, timeout)


class _Loop:
    transport = ""
    url = "loop://board"

    def __init__(self, fw: Board, faults: FaultConfig, seed: int = 0) -> None:
        self.fw = fw
        self.faults = faults
        self.rng = np.random.default_rng(seed)
        self.stats = LinkStats()
        self.conn = _Conn(self)
        #: optional hooks: change (or drop, None) a request the board is about to handle,
        #: or an answer it is about to send
        self.tamper_request: Tamper | None = None
        self.tamper_response: Tamper | None = None

    def connection(self) -> _Conn:
        return self.conn

    def _board(self, req: bytes) -> None:
        if self.tamper_request is not None:
            changed = self.tamper_request(req)
            if changed is None:
                return
            req = changed
        for _delay, resp in self.fw.handle_request(req, time.monotonic()):
            if self.tamper_response is not None:
                changed = self.tamper_response(resp)
                if changed is None:
                    continue
                resp = changed
            self.answer(resp)

    def request(self, payload: bytes) -> None:
        raise NotImplementedError

    def answer(self, resp: bytes) -> None:
        raise NotImplementedError


class SerialLoop(_Loop):
    """The UART path: frames, CRC-16, the mocks' per-byte faults both ways."""

    transport = "serial"
    baudrate = 115_200
    capabilities = KIND_DEFAULTS[Transport.SERIAL]  # observable damage, 115,200 baud, 25 ms allowance

    def __init__(self, fw: Board, faults: FaultConfig | None = None, seed: int = 0,
                 naks: bool = True) -> None:
        super().__init__(fw, faults if faults is not None else FaultConfig(), seed)
        self.naks = naks
        self.link_faults = LinkFaults(self.faults, self.rng)
        self.board_rx = FrameDecoder()
        self.host_rx = FrameDecoder()

    def request(self, payload: bytes) -> None:
        data = self.link_faults.incoming(encode_frame(uds_payload(payload)) + b"\x00")
        for event in self.board_rx.feed(data):
            if not isinstance(event, Frame):
                self._nak(event.kind)
                continue
            try:
                msg = decode_payload(event.payload)
            except Exception:  # noqa: BLE001 - the board counts and drops it
                self._nak("payload")
                continue
            if isinstance(msg, UdsPayload):
                self._board(msg.data)

    def _nak(self, kind: str) -> None:
        nak = self.fw.link_nak(kind) if self.naks else None
        if nak is not None:
            self._deliver_bytes(nak)

    def answer(self, resp: bytes) -> None:
        self._deliver_bytes(self.fw.uds_frame(resp))

    def _deliver_bytes(self, frame: bytes) -> None:
        data = self.link_faults.outgoing(frame)
        self.stats.bytes_in += len(data)
        payloads = self.host_rx.feed_payloads(data)
        d = self.host_rx.stats
        self.stats.frames, self.stats.crc, self.stats.frame_errors = d.frames, d.crc, d.errors
        for p in payloads:
            if p[:1] == b"\x01" and len(p) > 1:
                self.stats.uds += 1
                self.conn.put(bytes(p[1:]))
            elif p[:1] == b"\x04" and len(p) == 2:
                self.stats.naks += 1


class CanLoop(_Loop):
    """ISO-TP as the mocks' CAN link damages it (frame-level; board → host only)."""

    transport = "can"
    bus_kwargs: dict[str, Any] = {"bitrate": 500_000}
    capabilities = KIND_DEFAULTS[Transport.CAN]  # silent losses, 500 kbit/s, 30 ms allowance

    def request(self, payload: bytes) -> None:
        self._board(payload)

    damaged_delivered = 0
    """Answers handed to the host with a data byte changed (not lost)."""

    def answer(self, resp: bytes) -> None:
        p = self.faults.corrupt
        buf = bytearray(resp)
        single = len(resp) <= 7
        frames = 1 if single else isotp_frames(len(resp)) - 1  # the board's own frames
        for f in range(frames):
            if p <= 0 or self.rng.random() >= 1.0 - (1.0 - p) ** 8:
                continue
            at = int(self.rng.integers(0, 8))
            pci = 1 if (single or f > 0) else 2  # SF / CF: 1 PCI byte; FF: 2
            if at < pci:  # the stack drops the message
                self.stats.isotp_errors += 1
                return
            index = at - pci if f == 0 else 6 + 7 * (f - 1) + at - 1
            if index < len(buf):
                buf[index] ^= int(self.rng.integers(1, 256))
        if bytes(buf) != resp:
            self.damaged_delivered += 1
        self.conn.put(bytes(buf))
