"""What a physical link can carry: UART bytes at the baud rate, CAN frames at the bitrate.

The simulated clock runs ``speed`` times faster than the wall clock, but the links
between the boards and the station are real (ptys, UDP datagrams) and run on the
wall clock. A board streaming ``rate`` Hz of board time therefore offers
``rate x speed`` samples per real second to its link, and a real link carries only
so many. These are the SPEC's numbers, in one place, for the links, the fleet (which
lowers each board's ``max_rate`` to what its link carries, SPEC §5.3) and the station
(which budgets its buses from the same formulas):

- UART (SPEC §1, 8N1): 10 bits on the wire per byte; a sample frame is 26 bytes (§3).
- CAN (SPEC §4): a classic data frame with an 11-bit identifier and ``dlc`` data bytes
  takes, with worst-case bit stuffing, ``47 + 8·dlc + floor((34 + 8·dlc - 1) / 4)``
  bits: 47 bits of frame overhead (SOF, identifier, RTR, IDE, r0, DLC, CRC and its
  delimiter, ACK slot and delimiter, EOF, intermission) and one stuff bit per four
  bits of the 34 + 8·dlc bits from SOF to the end of the CRC that are stuffed. That is
  135 bits for an 8-byte frame (SPEC §4: 47 + 64 + 24), 55 for an empty one; a sample
  is three 8-byte frames, 405 bits.

:class:`Wire` is the accounting of one direction of one medium: a pty direction or
a whole CAN bus. It never lets more through than its rate allows since it first had
something to carry, and it is the figure the tests check (``carried`` against
``rate x busy time``), so nothing depends on how fast the machine is.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from firmware_protocol.messages import Status
from firmware_protocol.services import STREAM_RATE_MAX

__all__ = [
    "CAN_SAMPLE_BITS",
    "Overrun",
    "UART_BITS_PER_BYTE",
    "UART_SAMPLE_BYTES",
    "Wire",
    "can_frame_bits",
    "can_max_rate",
    "can_samples_per_s",
    "uart_max_rate",
    "uart_samples_per_s",
]

#: 8N1: start bit, 8 data bits, stop bit (SPEC §1).
UART_BITS_PER_BYTE = 10
#: One sample on the UART wire: 22-byte payload + CRC-16, COBS, delimiter (SPEC §3).
UART_SAMPLE_BYTES = 26


def can_frame_bits(dlc: int) -> int:
    """Bits one classic CAN data frame (11-bit id) takes on the bus, worst-case stuffing."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, not {dlc}")
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


#: A sample on CAN: the three 8-byte frames A, G and X (SPEC §4).
CAN_SAMPLE_BITS = 3 * can_frame_bits(8)


def uart_samples_per_s(baud: int) -> float:
    """Samples per real second one UART carries in one direction."""
    return baud / UART_BITS_PER_BYTE / UART_SAMPLE_BYTES


def can_samples_per_s(bitrate: int) -> float:
    """Samples per real second one CAN bus carries, shared by every board on it."""
    return bitrate / CAN_SAMPLE_BITS


def _board_rate(samples_per_s: float, speed: float) -> int:
    """Whole Hz of board time that ``samples_per_s`` real samples carry at ``speed``."""
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be a finite number > 0, got {speed!r}")
    # a hair of tolerance so that an exact fit (e.g. 1,200 samples/s at x120 = 10 Hz) is one
    return min(STREAM_RATE_MAX, math.floor(samples_per_s / speed * (1 + 1e-12)))


def uart_max_rate(baud: int, speed: float) -> int:
    """The highest stream rate (Hz of board time) one board's UART carries at ``speed``.

    0 means not even 1 Hz fits: a fleet refuses that speed.
    """
    return _board_rate(uart_samples_per_s(baud), speed)


def can_max_rate(bitrate: int, speed: float, boards: int) -> int:
    """The highest stream rate each of ``boards`` boards sharing one bus can have at once.

    The bus is shared equally: a board cannot know its neighbours, but a simulated bus
    does, and giving every board its share means that any rate a board accepts is one
    the bus carries when all of them stream. 0: not even 1 Hz each fits.
    """
    return _board_rate(can_samples_per_s(bitrate) / max(1, boards), speed)


class Wire:
    """One direction of a serial medium: at most ``rate`` units (bytes or bits) a second.

    ``free_at`` is the real time at which everything handed over so far has been
    carried; it never runs ahead of the time the caller says it is, so ``carried``
    never exceeds ``rate x (now - started)``, the invariant tests check. Time the wire
    spends idle is not banked: an idle wire starts afresh when something is ready.
    """

    def __init__(self, rate: float) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"a wire needs a finite rate > 0, got {rate!r}")
        self.rate = float(rate)
        self.free_at = -math.inf
        self.started: float | None = None
        """Real time the wire first had something to carry."""
        self.carried = 0
        """Units carried since the start."""

    def ready(self, t: float) -> None:
        """Something is ready to go at ``t``: an idle wire starts then, a busy one goes on."""
        if t > self.free_at:
            self.free_at = t
        if self.started is None:
            self.started = t

    def available(self, now: float) -> int:
        """Whole units the wire can carry from where it is up to ``now`` (0 before
        anything was ready)."""
        if now <= self.free_at or self.started is None:
            return 0
        return int((now - self.free_at) * self.rate + 1e-9)  # not lost to rounding

    def carry(self, units: int) -> None:
        """Account ``units`` as carried, back to back after what went before."""
        self.free_at += units / self.rate
        self.carried += units

    def occupy(self, units: int, now: float) -> None:
        """Someone else's ``units``, seen at ``now``, were on the medium and took its time.

        They ended by ``now`` at the latest; if the wire was busy then, they pushed what
        was still to come back by their length.
        """
        end = max(self.free_at, now - units / self.rate) + units / self.rate
        self.free_at = end
        self.carried += units
        if self.started is None:
            self.started = now - units / self.rate

    def stall(self, now: float) -> None:
        """The far end took nothing: the wire waits (no credit builds up meanwhile)."""
        if now > self.free_at:
            self.free_at = now

    def done_at(self, units: int) -> float:
        """Real time at which ``units`` more, queued now, will have been carried."""
        return self.free_at + units / self.rate

    @property
    def busy_s(self) -> float:
        """Seconds of wire time carried so far."""
        return self.carried / self.rate


class Overrun:
    """What a transmit queue that is full does to a board's samples (SPEC §3).

    A sample that does not fit is dropped whole; the first one sent after a drop
    carries OVERRUN (its seq jump shows how many). Shared by both links, which decide
    only how many fit.
    """

    def __init__(self) -> None:
        self.pending = False
        """A sample was dropped: the next one sent carries OVERRUN."""

    def take(self, rows: npt.NDArray[np.void], keep: int) -> int:
        """Keep the first ``keep`` of these ``SAMPLE_DTYPE`` rows (OVERRUN set on the first
        if samples were dropped before it); the number dropped."""
        n = rows.shape[0]
        if keep and self.pending:
            rows["status"][0] |= _OVERRUN
        if n:
            self.pending = keep < n
        return n - keep


_OVERRUN = int(Status.OVERRUN)
