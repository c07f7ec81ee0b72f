"""How long a v1.1 host waits for one answer, and the segment sizes it uses (SPEC §5.11).

A damaged request never reaches the board's UDS server (the UART frame fails its
CRC, the CAN frame its bus CRC): the board answers nothing and the host learns of
the loss only by its own timeout. On a noisy link that timeout is paid once per
lost request, so it must be what the contract allows and no more: the board's
server time P2 (50 ms, §5.1) plus the time the request and its answer spend on
the wire, plus an allowance for the host's own path (a USB adapter's latency
timer, the OS). A board that needs longer says so with responsePending (0x78)
and gets P2* (5 s) as always.

The segment sizes are the measured optimum of BENCHMARKS.md (part 5b): big
enough that the per-segment overhead (header, CRC, round trip) stays small on a
clean link, small enough that a segment still gets through at 1 % corrupted
bytes.
"""

from __future__ import annotations

import math
from typing import Final, Literal

from firmware_protocol.framing import max_encoded_len
from firmware_protocol.services import P2_MS

__all__ = [
    "CAN_BITS_PER_FRAME",
    "CAN_SEGMENT",
    "UART_BITS_PER_BYTE",
    "UART_SEGMENT",
    "attempt_timeout_s",
    "isotp_frames",
    "uart_wire_bytes",
    "wire_s",
]

Transport = Literal["serial", "can"]

#: 8N1: start + 8 data + stop.
UART_BITS_PER_BYTE: Final = 10
#: SPEC §4's worst case for a classic 8-byte frame with bit stuffing.
CAN_BITS_PER_FRAME: Final = 135
#: Data bytes per ReadMemoryByAddress / WriteMemoryByAddress segment (measured, SPEC §5.11).
UART_SEGMENT: Final = 64
CAN_SEGMENT: Final = 250


def uart_wire_bytes(pdu_len: int) -> int:
    """Bytes one UDS PDU occupies on the UART: type byte, CRC-16, COBS, delimiter (§1)."""
    return max_encoded_len(1 + pdu_len)


def isotp_frames(pdu_len: int) -> int:
    """Classic CAN frames of one ISO-TP message, the receiver's flow control included
    (§4: block size 0, so one FC per multi-frame message)."""
    if pdu_len <= 7:
        return 1
    return 1 + math.ceil((pdu_len - 6) / 7) + 1


def wire_s(transport: Transport, pdu_len: int, rate: float) -> float:
    """Seconds one PDU spends on the wire at ``rate`` (baud on UART, bit/s on CAN)."""
    if rate <= 0:
        return 0.0
    if transport == "serial":
        return uart_wire_bytes(pdu_len) * UART_BITS_PER_BYTE / rate
    return isotp_frames(pdu_len) * CAN_BITS_PER_FRAME / rate


def attempt_timeout_s(
    transport: Transport,
    request_len: int,
    response_len: int,
    rate: float,
    allowance_s: float,
) -> float:
    """P2 + the request's and the answer's wire time + the host's allowance (§5.11)."""
    return (P2_MS / 1000.0 + wire_s(transport, request_len, rate)
            + wire_s(transport, response_len, rate) + allowance_s)
