"""UART framing (SPEC §1): COBS(payload || CRC16_BE(payload)) || 0x00.

The decoder is a pure state machine in the h11 style: bytes go in with
:meth:`FrameDecoder.receive_data`, events come out of
:meth:`FrameDecoder.next_event`. It never raises on input, because a serial
line delivers noise, half frames after a reconnect and bytes from a board that
is rebooting; all of that is counted in :class:`DecoderStats` and the decoder
resynchronises at the next delimiter.

Speed matters here (one host serves many boards at up to 1 kHz each), so the
decoder never loops over bytes in Python: a chunk is split on ``0x00`` with
``bytes.split`` and each body is decoded by the C ``cobs`` extension and
checked with ``binascii.crc_hqx``. The per-frame Python cost is a few calls.

The unfinished tail of a frame is the only state that grows, and it is capped
at ``max_frame - 1`` bytes: a peer that never sends a delimiter costs the host
nothing but one ``oversize`` count (rule 2).
"""

from __future__ import annotations

import binascii
from collections import deque
from dataclasses import dataclass
from typing import Literal, TypeAlias

from cobs import cobs

from .errors import FramingError, MessageError

__all__ = [
    "BytesLike",
    "MAX_FRAME",
    "MAX_PAYLOAD",
    "DecoderStats",
    "Frame",
    "FrameDecoder",
    "FrameError",
    "FrameErrorKind",
    "decode_frame",
    "encode_frame",
    "max_encoded_len",
]

MAX_PAYLOAD = 1024
#: 1024 payload + 2 CRC + ceil(1026 / 254) COBS overhead + 1 delimiter.
MAX_FRAME = 1032

FrameErrorKind = Literal["oversize", "cobs", "short", "crc"]
#: What the link layer hands over; copied to ``bytes`` once per call.
BytesLike: TypeAlias = bytes | bytearray | memoryview

_DELIM = b"\x00"
_CRC_LEN = 2
_MIN_BODY = 1 + _CRC_LEN  # one type byte plus the CRC trailer (rule 4)


def max_encoded_len(payload_len: int) -> int:
    """Bytes on the wire for a payload of ``payload_len`` bytes, delimiter included.

    COBS adds one code byte per started run of 254 bytes (at least one); the
    ``cobs`` package does not add a code byte after a run that ends the data
    exactly, so this bound is tight for payloads without zero bytes.
    """
    n = payload_len + _CRC_LEN
    return n + max(1, -(-n // 254)) + 1


def _max_payload_for(max_frame: int) -> int:
    """Largest payload whose frame fits in ``max_frame`` bytes."""
    n = max_frame
    while n > 0 and max_encoded_len(n) > max_frame:
        n -= 1
    return n


def encode_frame(payload: BytesLike) -> bytes:
    """Frame one payload for the wire.

    Refuses (``MessageError``) what a conforming receiver would drop anyway:
    an empty payload carries no type byte, and a payload over ``MAX_PAYLOAD``
    would be counted as ``oversize`` by the board.
    """
    body = bytes(payload)
    if not 1 <= len(body) <= MAX_PAYLOAD:
        raise MessageError(f"payload length {len(body)} not in 1..{MAX_PAYLOAD}")
    crc = binascii.crc_hqx(body, 0xFFFF)
    return cobs.encode(body + crc.to_bytes(2, "big")) + _DELIM


def decode_frame(frame: BytesLike) -> bytes:
    """Decode exactly one frame (delimiter optional) and return its payload.

    For callers that already hold one whole frame (test vectors, a mock board
    answering one request). A stream must go through :class:`FrameDecoder`,
    which counts instead of raising.
    """
    body = bytes(frame)
    if body.endswith(_DELIM):
        body = body[:-1]
    if _DELIM in body:
        raise FramingError("delimiter inside frame body")
    if len(body) > MAX_FRAME - 1:
        raise FramingError(f"oversize: body of {len(body)} bytes")
    try:
        decoded = cobs.decode(body)
    except cobs.DecodeError as exc:
        raise FramingError(f"cobs: {exc}") from exc
    if len(decoded) < _MIN_BODY:
        raise FramingError(f"short: {len(decoded)} bytes after COBS")
    if binascii.crc_hqx(decoded, 0xFFFF) != 0:
        raise FramingError("crc mismatch")
    if len(decoded) - _CRC_LEN > MAX_PAYLOAD:
        raise FramingError(f"oversize: payload of {len(decoded) - _CRC_LEN} bytes")
    return decoded[:-_CRC_LEN]


@dataclass(frozen=True, slots=True)
class Frame:
    """A frame that passed COBS and CRC: its payload, trailer removed."""

    payload: bytes


@dataclass(frozen=True, slots=True)
class FrameError:
    """A dropped frame. Informational: it is already counted in the stats."""

    kind: FrameErrorKind


@dataclass(slots=True)
class DecoderStats:
    """Monotonic counters (SPEC §1 rule 6); one ``oversize`` per run, not per byte."""

    frames: int = 0
    oversize: int = 0
    cobs: int = 0
    short: int = 0
    crc: int = 0
    bytes_in: int = 0

    @property
    def errors(self) -> int:
        return self.oversize + self.cobs + self.short + self.crc


_OVERSIZE = FrameError("oversize")
_COBS = FrameError("cobs")
_SHORT = FrameError("short")
_CRC = FrameError("crc")


class FrameDecoder:
    """Receiver side of SPEC §1 for one byte stream.

    Two ways to drain it, sharing one state: :meth:`feed` / :meth:`next_event`
    report errors as events (for logs and tests), :meth:`feed_payloads` returns
    only good payloads (the ingest hot path; errors still go to :attr:`stats`).
    """

    def __init__(self, max_frame: int = MAX_FRAME) -> None:
        if max_frame < max_encoded_len(1):
            raise ValueError(f"max_frame {max_frame} cannot hold the smallest frame")
        self.max_frame = max_frame
        # The longest body (frame minus delimiter) accepted; one more byte
        # without a delimiter is an oversize run (rule 2).
        self._max_body = max_frame - 1
        # A body can decode to a payload longer than the frame size implies
        # only if the sender broke the length rule; such frames are counted
        # as oversize too (see decode_frame).
        self._max_payload = _max_payload_for(max_frame)
        self._tail = bytearray()
        self._skipping = False
        self._events: deque[Frame | FrameError] = deque()
        self.stats = DecoderStats()

    @property
    def buffered(self) -> int:
        """Bytes held of the unfinished frame (never more than ``max_frame - 1``)."""
        return len(self._tail)

    @property
    def resyncing(self) -> bool:
        """True while discarding the rest of an oversize run."""
        return self._skipping

    def reset(self) -> None:
        """Forget any partial frame (e.g. after the port was reopened); keep stats."""
        self._tail.clear()
        self._skipping = False
        self._events.clear()

    # -- input -------------------------------------------------------------

    def _bodies(self, data: bytes) -> tuple[bool, list[bytes], bool]:
        """Split new bytes into complete bodies and keep the unfinished tail.

        Returns (oversize run ended before the bodies, bodies, oversize run
        started after them) so event order matches byte order.

        Rule 2 (oversize, resynchronise) for runs that cross a chunk boundary
        is handled here; a complete body that is too long is left for the
        caller to count, so every oversize run is counted exactly once.
        """
        stats = self.stats
        stats.bytes_in += len(data)
        if self._skipping:
            i = data.find(_DELIM)
            if i < 0:
                return False, [], False
            self._skipping = False
            data = data[i + 1 :]
        parts = data.split(_DELIM)
        held = self._tail
        lead = False
        if held:
            if len(held) + len(parts[0]) > self._max_body:
                # The run that started in an earlier chunk is already too long:
                # count it once and never build the oversized bytes object.
                stats.oversize += 1
                held.clear()
                if len(parts) == 1:
                    self._skipping = True
                    return True, [], False
                lead = True
                parts[0] = b""
            elif len(parts) == 1:
                # Still no delimiter: extend in place (amortised O(1), so a
                # byte-at-a-time feed stays linear).
                held += parts[0]
                return False, [], False
            else:
                parts[0] = bytes(held) + parts[0]
                held.clear()
        tail = parts.pop()
        trail = False
        if len(tail) > self._max_body:
            stats.oversize += 1
            self._skipping = True
            trail = True
        elif tail:
            held += tail
        return lead, parts, trail

    def _decode(self, body: bytes) -> bytes | FrameError | None:
        """One body to a payload, an error, or None for an empty frame."""
        if not body:
            return None
        stats = self.stats
        if len(body) > self._max_body:
            stats.oversize += 1
            return _OVERSIZE
        try:
            decoded = cobs.decode(body)
        except cobs.DecodeError:
            stats.cobs += 1
            return _COBS
        if len(decoded) < _MIN_BODY:
            stats.short += 1
            return _SHORT
        # CRC over payload||CRC_BE is 0 for this CRC (no reflection, no xorout).
        if binascii.crc_hqx(decoded, 0xFFFF):
            stats.crc += 1
            return _CRC
        if len(decoded) - _CRC_LEN > self._max_payload:
            stats.oversize += 1
            return _OVERSIZE
        stats.frames += 1
        return decoded[:-_CRC_LEN]

    def receive_data(self, data: BytesLike) -> None:
        """Take bytes from the link; decoded events queue up for :meth:`next_event`."""
        chunk = data if type(data) is bytes else bytes(data)
        events = self._events
        lead, bodies, trail = self._bodies(chunk)
        if lead:
            events.append(_OVERSIZE)
        for body in bodies:
            result = self._decode(body)
            if result is None:
                continue
            events.append(result if isinstance(result, FrameError) else Frame(result))
        if trail:
            events.append(_OVERSIZE)

    def next_event(self) -> Frame | FrameError | None:
        """The oldest pending event, or None when more bytes are needed."""
        events = self._events
        return events.popleft() if events else None

    def feed(self, data: BytesLike) -> list[Frame | FrameError]:
        """``receive_data`` and drain: every event the bytes completed, in order."""
        self.receive_data(data)
        out = list(self._events)
        self._events.clear()
        return out

    def feed_payloads(self, data: BytesLike) -> list[bytes]:
        """Good payloads only, in order; errors are counted but not materialised.

        Frames still queued from :meth:`receive_data` come first so that mixing
        the two styles never reorders frames.
        """
        chunk = data if type(data) is bytes else bytes(data)
        out: list[bytes] = []
        if self._events:
            out.extend(e.payload for e in self._events if isinstance(e, Frame))
            self._events.clear()
        _, bodies, _ = self._bodies(chunk)
        if not bodies:
            return out
        stats = self.stats
        max_body = self._max_body
        max_decoded = self._max_payload + _CRC_LEN
        decode = cobs.decode
        decode_error = cobs.DecodeError
        crc = binascii.crc_hqx
        append = out.append
        good = 0
        for body in bodies:
            n = len(body)
            if not n:
                continue
            if n > max_body:
                stats.oversize += 1
                continue
            try:
                decoded = decode(body)
            except decode_error:
                stats.cobs += 1
                continue
            m = len(decoded)
            if m < _MIN_BODY:
                stats.short += 1
            elif crc(decoded, 0xFFFF):
                stats.crc += 1
            elif m > max_decoded:
                stats.oversize += 1
            else:
                good += 1
                append(decoded[:-2])
        stats.frames += good
        return out
