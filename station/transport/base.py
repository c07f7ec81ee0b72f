"""What the engine needs of a board's link, whatever the transport.

Every transport gives the run the same two things: a udsoncan connection for the
services, and a `drain()` of the samples received since the last call as one
`SAMPLE_DTYPE` array. The run never sees a byte, a frame or a CAN id.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import udsoncan.connections
from udsoncan.exceptions import TimeoutException

from firmware_protocol.messages import SAMPLE_DTYPE
from station.model import Transport

__all__ = ["BoardLink", "LinkStats", "QueueConnection"]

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


class BoardLink:
    """What the engine needs of a board's link, whatever the transport."""

    transport: Transport = Transport.SERIAL
    name: str = ""

    def __init__(self) -> None:
        self.stats = LinkStats()
        self.lost = threading.Event()
        self._samples: list[np.ndarray] = []
        self._pending = 0
        self._lock = threading.Lock()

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

    def reset_stream(self) -> None:
        """A new stream starts: forget any half-assembled sample (CAN assembles from 3 frames)."""

    # life cycle --------------------------------------------------------
    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def connection(self) -> udsoncan.connections.BaseConnection:
        raise NotImplementedError


