"""Simulated boards on a python-can bus: periodic sample frames plus UDS over ISO-TP.

One :class:`CanBusHost` per bus holds the bus object and its single
``can.Notifier`` (python-can allows one reader per bus); every board on that
bus registers its ISO-TP stack as a listener of that notifier. Interfaces:
``virtual`` (in-process, for tests in one interpreter) and ``udp_multicast``
(across processes, the only bus that works between a fleet process and a
station without kernel CAN support).

Services use ``isotp.NotifierBasedCanStack`` with the SPEC §4 parameters
(rx 0x600+n, tx 0x680+n, padding 0xCC, board flow control BS 0 / STmin 0).
The stack runs its own two threads; the firmware is still driven by the
fleet's single I/O thread, which polls each stack for complete requests on
its timer tick, so the firmware never sees two threads.

CAN link faults act per frame, since that is what a CAN controller delivers:
with a per-byte rate p, a frame is dropped with probability 1-(1-p)^8 (any of
its eight bytes lost), a frame is corrupted (one data byte changed) with the
same formula, and garbage is a random frame on one of the node's own
identifiers. Drop applies both ways; corruption only to frames the board
sends (the host's requests are protected by the bus CRC on a real bus, and a
mock that silently rewrote a host request would test nothing useful). An
unplugged node is silent and deaf for ``unplug_s``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import itertools
import logging
import threading
from dataclasses import dataclass
from typing import Any

import can
import isotp
import numpy as np

from firmware_protocol.messages import RawSample, Status, can_ids, encode_can_sample

from .errors import FleetError
from .faults import FaultConfig
from .firmware import BoardFirmware

__all__ = [
    "DEFAULT_CAN_CHANNEL",
    "DEFAULT_CAN_PORT",
    "ISOTP_PARAMS",
    "CanBoardLink",
    "CanBusHost",
    "CanLinkStats",
    "open_bus",
]

log = logging.getLogger(__name__)

#: python-can's IPv4 default group for udp_multicast.
DEFAULT_CAN_CHANNEL = "239.74.163.2"
#: python-can's default udp_multicast port.
DEFAULT_CAN_PORT = 43113
#: SPEC §4: the board's ISO-TP parameters.
ISOTP_PARAMS: dict[str, Any] = {
    "stmin": 0,
    "blocksize": 0,
    "tx_padding": 0xCC,
    "tx_data_length": 8,
    "max_frame_size": 4095,
    "rx_flowcontrol_timeout": 1000,
    "rx_consecutive_frame_timeout": 1000,
    "blocking_send": False,
    "can_fd": False,
}
_OVERRUN = int(Status.OVERRUN)
_SEND_TIMEOUT_S = 0.05


def open_bus(interface: str, channel: str, port: int | None = None) -> can.BusABC:
    """A python-can bus for a fleet or a test host, with the options the mocks use."""
    kwargs: dict[str, Any] = {"interface": interface, "channel": channel}
    if interface == "udp_multicast":
        kwargs["port"] = DEFAULT_CAN_PORT if port is None else int(port)
        kwargs["fd"] = False
    elif interface == "virtual":
        kwargs["receive_own_messages"] = False
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        raise FleetError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc


class CanBusHost:
    """One bus and its one notifier, shared by every board on it."""

    def __init__(self, interface: str, channel: str, port: int | None = None) -> None:
        self.interface = interface
        self.channel = channel
        self.port = (DEFAULT_CAN_PORT if port is None else int(port)) \
            if interface == "udp_multicast" else None
        self.bus = open_bus(interface, channel, port)
        self.notifier = can.Notifier(self.bus, [], timeout=0.05)
        self._lock = threading.Lock()

    def send(self, msg: can.Message) -> bool:
        """Send one frame; False (and no exception) when the bus refuses it."""
        try:
            with self._lock:
                self.bus.send(msg, timeout=_SEND_TIMEOUT_S)
        except (can.CanError, OSError):
            return False
        return True

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.notifier.stop(timeout=1.0)
        with contextlib.suppress(Exception):
            self.bus.shutdown()


@dataclass
class CanLinkStats:
    requests: int = 0
    responses: int = 0
    samples_sent: int = 0
    samples_dropped: int = 0  # bus refused a frame, or the node was unplugged
    frames_sent: int = 0
    frames_dropped_out: int = 0
    frames_corrupted_out: int = 0
    frames_dropped_in: int = 0
    garbage_frames: int = 0
    ignored_while_unplugged: int = 0
    unplugs: int = 0
    replugs: int = 0


class _BoardStack(isotp.NotifierBasedCanStack):
    """The board's ISO-TP stack, with the link's faults between it and the bus.

    Frames not addressed to this node are dropped before they are buffered:
    every stack on a bus hears every sample frame of every board, and only the
    node's own request id matters here.
    """

    def __init__(self, link: CanBoardLink, host: CanBusHost, address: isotp.Address) -> None:
        self._link = link
        self._host = host
        self._rxid = link.ids.request
        super().__init__(
            host.bus, host.notifier, address=address, params=dict(ISOTP_PARAMS),
            error_handler=self._on_error,
        )
        self.txfn = self._tx

    def _on_error(self, exc: Exception) -> None:
        log.debug("%s: ISO-TP: %s", self._link.name, exc)

    def _on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id != self._rxid or msg.is_extended_id:
            return
        if not self._link.accept_incoming():
            return
        super()._on_message_received(msg)

    def _tx(self, msg: isotp.CanMessage) -> None:
        data = self._link.damage_outgoing(bytes(msg.data))
        if data is None:
            return
        self._host.send(can.Message(arbitration_id=msg.arbitration_id, data=data,
                                    is_extended_id=False, is_fd=False))


class CanBoardLink:
    """One board on a CAN bus: node id, ISO-TP services, periodic sample frames."""

    def __init__(
        self,
        name: str,
        firmware: BoardFirmware,
        host: CanBusHost,
        node_id: int,
        faults: FaultConfig | None = None,
        rng: np.random.Generator | None = None,
        *,
        fault_window_s: tuple[float, float] = (2.0, 60.0),
    ) -> None:
        self.name = name
        self.firmware = firmware
        self.host = host
        self.node_id = node_id
        self.ids = can_ids(node_id)
        self.faults = faults if faults is not None else FaultConfig()
        self._rng = rng if rng is not None else np.random.default_rng()
        self._rng_lock = threading.Lock()
        self.fault_window_s = fault_window_s
        self.stats = CanLinkStats()
        self._due: list[tuple[float, int, bytes]] = []
        self._order = itertools.count()
        self._unplug_at: list[float] = []
        self._unplugged_until: float | None = None
        self._drop_pending = False
        self._stack: _BoardStack | None = None

    # -- lifecycle ---------------------------------------------------------------

    def start(self, now: float) -> None:
        if self._stack is not None:
            return
        lo, hi = self.fault_window_s
        self._unplug_at = sorted(
            now + float(x) for x in self._rng.uniform(lo, hi, int(self.faults.unplug))
        )
        address = isotp.Address(isotp.AddressingMode.Normal_11bits,
                                rxid=self.ids.request, txid=self.ids.response)
        stack = _BoardStack(self, self.host, address)
        try:
            stack.start()
        except RuntimeError as exc:
            raise FleetError(f"{self.name}: ISO-TP stack did not start: {exc}") from exc
        self._stack = stack

    def close(self) -> None:
        if self._stack is not None:
            self._stack.stop()
            self._stack = None

    def set_faults(self, config: FaultConfig) -> None:
        self.faults = config

    @property
    def plugged(self) -> bool:
        return self._unplugged_until is None

    def unplug(self, now: float, duration_s: float | None = None) -> None:
        if self._unplugged_until is not None:
            return
        self._unplugged_until = now + (self.faults.unplug_s if duration_s is None else duration_s)
        self._due.clear()
        self.stats.unplugs += 1

    # -- faults (called from the stack's threads too) ---------------------------------

    def _frame_hit(self, p: float) -> bool:
        if p <= 0:
            return False
        with self._rng_lock:
            return float(self._rng.random()) < 1.0 - (1.0 - p) ** 8

    def accept_incoming(self) -> bool:
        if self._unplugged_until is not None:
            self.stats.ignored_while_unplugged += 1
            return False
        if self._frame_hit(self.faults.drop):
            self.stats.frames_dropped_in += 1
            return False
        return True

    def damage_outgoing(self, data: bytes) -> bytes | None:
        """The bytes of one board frame after the link faults, None when it is lost."""
        if self._unplugged_until is not None:
            return None
        if self._frame_hit(self.faults.drop):
            self.stats.frames_dropped_out += 1
            return None
        if data and self._frame_hit(self.faults.corrupt):
            with self._rng_lock:
                i = int(self._rng.integers(0, len(data)))
                flip = int(self._rng.integers(1, 256))
            buf = bytearray(data)
            buf[i] ^= flip
            data = bytes(buf)
            self.stats.frames_corrupted_out += 1
        return data

    def _maybe_garbage(self) -> None:
        p = self.faults.garbage
        if p <= 0:
            return
        with self._rng_lock:
            if float(self._rng.random()) >= p:
                return
            ids = self.ids
            choices = (ids.sample_a, ids.sample_g, ids.sample_x, ids.response)
            arb = int(choices[int(self._rng.integers(0, len(choices)))])
            n = int(self._rng.integers(0, 9))
            data = self._rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        self.stats.garbage_frames += 1
        self.host.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False,
                                   is_fd=False))

    # -- timer (fleet I/O thread) -----------------------------------------------------

    def tick(self, now: float, sim_t: float) -> None:
        """Take requests, send due responses and due samples."""
        if self._unplug_at and now >= self._unplug_at[0] and self._unplugged_until is None:
            self._unplug_at.pop(0)
            self.unplug(now)
        if self._unplugged_until is not None and now >= self._unplugged_until:
            self._unplugged_until = None
            self.stats.replugs += 1
        stack = self._stack
        if stack is not None:
            while stack.available():
                req = stack.recv(block=False)
                if req is None:
                    break
                self.stats.requests += 1
                if self._unplugged_until is not None:
                    continue
                for delay, resp in self.firmware.handle_request(bytes(req), now, sim_t=sim_t):
                    heapq.heappush(self._due, (now + delay, next(self._order), resp))
            while self._due and self._due[0][0] <= now:
                _, _, resp = heapq.heappop(self._due)
                stack.send(resp)
                self.stats.responses += 1
        samples = self.firmware.stream(sim_t, now)
        if self._unplugged_until is not None:
            self.stats.samples_dropped += len(samples)
            return
        for s in samples:
            self._send_sample(s)

    def next_due(self) -> float | None:
        return self._due[0][0] if self._due else None

    def _send_sample(self, s: RawSample) -> None:
        if self._drop_pending:
            s = dataclasses.replace(s, status=s.status | _OVERRUN)
        for arb, data in encode_can_sample(s, self.node_id):
            self._maybe_garbage()
            damaged = self.damage_outgoing(data)
            if damaged is None:
                continue
            msg = can.Message(arbitration_id=arb, data=damaged, is_extended_id=False,
                              is_fd=False)
            if not self.host.send(msg):
                # The controller's TX queue is full: the board drops this sample.
                self.stats.samples_dropped += 1
                self._drop_pending = True
                return
            self.stats.frames_sent += 1
        self._drop_pending = False
        self.stats.samples_sent += 1
