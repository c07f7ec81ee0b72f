"""What the engine needs of a board's link, whatever the transport.

Every transport gives the run the same two things: a udsoncan connection for the
services, and a `drain()` of the samples received since the last call as one
`SAMPLE_DTYPE` array. The run never sees a byte, a frame or a CAN id.

What differs between transports and matters to the code above is asked as a
*capability* of the link (python-can's ``BusABC`` style), never by testing the
transport's tag: whether damage is observable, the host's allowance for a late
answer, the wire rate, the wire bits one sample costs, whether the board can
re-enumerate at another port, and the kind a SPEC §5.11 budget plans with.
"""

from __future__ import annotations

import abc
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import udsoncan.connections
from udsoncan.exceptions import TimeoutException

from firmware_protocol import transfer
from firmware_protocol.messages import SAMPLE_DTYPE
from station.model import Transport

__all__ = ["BoardLink", "LinkCapabilities", "LinkStats", "QueueConnection", "capabilities_of"]

_UDS_QUEUE_MAX = 64
_SAMPLE_BACKLOG_MAX = 200_000


@dataclass
class LinkStats:
    """Counters a test engineer reads when a board misbehaves."""

    bytes_in: int = 0
    frames: int = 0
    frame_errors: int = 0
    crc: int = 0
    samples: int = 0
    uds: int = 0
    naks: int = 0
    """LINK_NAK payloads: the board dropped a damaged request and said so (SPEC v1.1 §1)."""
    unknown_type: int = 0
    bad_length: int = 0
    incomplete: int = 0
    isotp_errors: int = 0
    dropped_backlog: int = 0
    unsolicited: int = 0
    disconnects: int = 0
    bus_busy: int = 0
    """CAN requests that found no free exchange slot on their bus in time (retried)."""

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class QueueConnection(udsoncan.connections.BaseConnection):
    """A udsoncan connection whose frames come from a queue filled by a reader."""

    board_link: BoardLink | None = None
    """The link behind it: its counters measure the line for the service client."""

    def __init__(self, name: str, send: Callable[[bytes], None]) -> None:
        super().__init__(name)
        self._send = send
        self.rx: queue.Queue[bytes] = queue.Queue(maxsize=_UDS_QUEUE_MAX)
        self._open = False

    def put(self, data: bytes) -> bool:
        try:
            self.rx.put_nowait(data)
            return True
        except queue.Full:
            return False

    def open(self) -> QueueConnection:
        self._open = True
        return self

    def close(self) -> None:
        self._open = False

    def is_open(self) -> bool:
        return self._open

    def empty_rxqueue(self) -> None:
        while True:
            try:
                self.rx.get_nowait()
            except queue.Empty:
                return

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        self._send(payload)

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        try:
            return self.rx.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutException(f"no response within {timeout} s") from None


@dataclass(frozen=True)
class LinkCapabilities:
    """What the service client and the planners ask of a link, as plain data."""

    kind: transfer.Transport
    """The kind a SPEC §5.11 budget plans with ("serial": UART frames, "can": ISO-TP)."""
    damage_observable: bool
    """The reader counts damaged frames (CRC) and the board's LINK_NAKs, so a wait can end
    the moment its answer is lost (SPEC §1 rule 7). CAN loses frames silently."""
    late_answer_s: float
    """The host's allowance for an answer later than P2 + wire time (SPEC §5.11); not the
    client's LATE_ANSWER_S (the quiet wait after a silent attempt, the same on every link)."""
    wire_rate: float
    """Baud of a serial port, bit rate of a CAN bus."""
    wire_bits_per_sample: int
    """What one streamed sample costs the wire (SPEC §3: 26 bytes of 10 bits; §4: 3 frames)."""
    can_reenumerate: bool
    """The board may come back at another port after a reset (a USB serial adapter)."""
    sequence_bits: int = 16
    """Width of the stream's sequence number: a short one (CAN's 8 bits, SPEC §4) wraps
    within a second and is unwrapped with the sample's time at the stream rate."""
    frames_per_sample: int = 1
    """Receive events one streamed sample costs the host (a serial frame; 3 CAN frames)."""
    shared_medium: bool = False
    """All the boards on one channel share its capacity (a CAN bus's nodes), rather than
    one board to a link (a serial port): the link budget divides it among them."""


#: A link that is not a BoardLink (a connection with no link behind it): serial budgets,
#: nothing observable; what the client always assumed of it.
NO_LINK = LinkCapabilities("serial", False, 0.025, 115_200.0, 26 * 10, False)

#: What a link of each kind can do unless it says otherwise (a test double that names only
#: its kind behaves as a real link of that kind).
KIND_DEFAULTS: dict[Transport, LinkCapabilities] = {
    Transport.SERIAL: LinkCapabilities("serial", True, 0.025, 115_200.0, 26 * 10, True),
    Transport.CAN: LinkCapabilities("can", False, 0.030, 500_000.0, 3 * transfer.CAN_BITS_PER_FRAME,
                                    False, sequence_bits=8, frames_per_sample=3,
                                    shared_medium=True),
}


class BoardLink(abc.ABC):
    """What the engine needs of a board's link, whatever the transport.

    A transport implements :meth:`open`, :meth:`close` and :meth:`connection` and
    pushes samples with :meth:`_push_samples`; it states its capabilities by
    overriding the properties below (class attributes will do).
    """

    transport: ClassVar[Transport] = Transport.SERIAL
    """The transport's name (the records' and the registry's key), not a capability."""
    name: str = ""

    def __init__(self) -> None:
        self.stats = LinkStats()
        self.lost = threading.Event()
        self._samples: list[np.ndarray] = []
        self._pending = 0
        self._lock = threading.Lock()

    # capabilities ------------------------------------------------------
    @property
    def capabilities(self) -> LinkCapabilities:
        kind = KIND_DEFAULTS[self.transport]
        return LinkCapabilities(self.budget_kind, self.damage_observable, self.late_answer_s,
                                self.wire_rate, self.wire_bits_per_sample, self.can_reenumerate,
                                kind.sequence_bits, kind.frames_per_sample, kind.shared_medium)

    @property
    def budget_kind(self) -> transfer.Transport:
        return KIND_DEFAULTS[self.transport].kind

    @property
    def damage_observable(self) -> bool:
        return KIND_DEFAULTS[self.transport].damage_observable

    @property
    def late_answer_s(self) -> float:
        return KIND_DEFAULTS[self.transport].late_answer_s

    @property
    def wire_rate(self) -> float:
        return KIND_DEFAULTS[self.transport].wire_rate

    @property
    def wire_bits_per_sample(self) -> int:
        return KIND_DEFAULTS[self.transport].wire_bits_per_sample

    @property
    def can_reenumerate(self) -> bool:
        return KIND_DEFAULTS[self.transport].can_reenumerate

    # samples -----------------------------------------------------------
    def _push_samples(self, block: np.ndarray) -> None:
        if block.size == 0:
            return
        with self._lock:
            if self._pending + block.size > _SAMPLE_BACKLOG_MAX:
                self.stats.dropped_backlog += int(block.size)
                return
            self._samples.append(block)
            self._pending += int(block.size)
            self.stats.samples += int(block.size)

    def drain(self) -> np.ndarray:
        """Samples received since the last call, in arrival order."""
        with self._lock:
            blocks, self._samples, self._pending = self._samples, [], 0
        if not blocks:
            return np.empty(0, dtype=SAMPLE_DTYPE)
        if len(blocks) == 1:
            return blocks[0]
        # np.concatenate promotes structured dtypes field by field in Python (~8 µs a block)
        return np.frombuffer(b"".join(b.tobytes() for b in blocks), dtype=SAMPLE_DTYPE)

    def discard_samples(self) -> None:
        self.drain()

    def reset_stream(self) -> None:  # noqa: B027 - a hook: only a CAN link assembles across frames
        """A new stream starts: forget any half-assembled sample (CAN assembles from 3 frames)."""

    # life cycle --------------------------------------------------------
    @abc.abstractmethod
    def open(self) -> None:
        """Open the port or join the bus; raises TransportError."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the port or leave the bus; never raises."""

    @abc.abstractmethod
    def connection(self) -> udsoncan.connections.BaseConnection:
        """The udsoncan connection the service client talks through."""


def capabilities_of(link: object) -> LinkCapabilities:
    """A link's capabilities; :data:`NO_LINK` for a connection with no BoardLink behind it.

    Anything with a ``capabilities`` attribute of this type counts (a test's loopback).
    """
    caps = getattr(link, "capabilities", None)
    return caps if isinstance(caps, LinkCapabilities) else NO_LINK
