"""Simulated boards on a simulated CAN bus: periodic sample frames plus UDS over ISO-TP.

A :class:`CanBus` is one bus of the fleet: the transport the station listens on
(python-can's ``udp_multicast`` datagrams between processes, or its in-process
``virtual`` bus for tests) and the bus's timing. Its boards share it as boards on
a real bus do: every frame takes its bits (:func:`~mocks.wire.can_frame_bits`,
worst-case stuffing as SPEC §4 counts) of the configured bitrate, one frame at a
time, and when several boards have a frame ready the lowest identifier goes first
(arbitration), so sample frames (0x100 …) go before ISO-TP responses (0x680 …).
Frames the station sends (requests, flow control) are seen on the bus and take
their bits too. Each board queues its frames in order in its controller's
transmit queue; a sample that does not fit (``tx_queue_frames``) is dropped whole
and the next one carries OVERRUN with the seq jump. ISO-TP frames always queue.

Everything runs on the fleet's one I/O thread, without python-can notifiers or
ISO-TP threads: the bus's socket is in the fleet's selector, the board's ISO-TP
stack is ``isotp.TransportLayerLogic`` driven by :meth:`CanBus.service`, with the
SPEC §4 parameters (rx 0x600+n, tx 0x680+n, padding 0xCC, flow control BS 0 /
STmin 0). On ``udp_multicast`` the fleet sends from a socket of its own and reads
the group on another, so it can tell its own frames from the station's by the
sending port and never decodes them; the datagrams are python-can's own format
(a msgpack map, as ``can.interfaces.udp_multicast.utils.pack_message`` makes it).

CAN link faults act per frame, since that is what a CAN controller delivers:
with a per-byte rate p, a frame is hit with probability 1-(1-p)^8 (any of its
eight bytes). ``corrupt`` is what bit errors do on a real bus (ISO 11898-1): every
node's CRC check rejects the frame, an error frame (:data:`ERROR_FRAME_BITS`)
destroys it and the sending controller retransmits it at once, as often as it is
hit; nothing damaged reaches anyone, and the cost is bus time (both ways:
``frames_retransmitted``). ``drop`` is a frame lost whole (a receiver that
overflowed, a controller in one-shot mode), both ways. Garbage is a random
frame on one of the node's own identifiers. An unplugged node is silent and
deaf for ``unplug_s``.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import heapq
import ipaddress
import itertools
import logging
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol

import can
import isotp
import msgpack
import numpy as np
import numpy.typing as npt

from firmware_protocol.messages import CAN_REQUEST_BASE, can_ids

from .core import CanUds, LinkedBoard
from .errors import FleetError
from .faults import FaultConfig
from .wire import Overrun, Wire, can_frame_bits

__all__ = [
    "DEFAULT_BITRATE",
    "DEFAULT_CAN_CHANNEL",
    "DEFAULT_CAN_PORT",
    "DEFAULT_TX_QUEUE_FRAMES",
    "ISOTP_PARAMS",
    "CanBoardLink",
    "CanBus",
    "CanBusStats",
    "CanLinkStats",
    "can_sample_frames",
    "pack_datagram",
]

log = logging.getLogger(__name__)

#: python-can's IPv4 default group for udp_multicast.
DEFAULT_CAN_CHANNEL = "239.74.163.2"
#: python-can's default udp_multicast port.
DEFAULT_CAN_PORT = 43113
#: SPEC §4's default bitrate.
DEFAULT_BITRATE = 500_000
#: Frames a board's CAN controller and driver queue for sending; beyond, samples drop.
DEFAULT_TX_QUEUE_FRAMES = 256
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
_BITS = [can_frame_bits(n) for n in range(9)]
_RCVBUF = 4 * 1024 * 1024
_RETRY_S = 0.001  # after the transport refused a frame
_RECV_MAX = 4096
_ISO, _SAMPLE, _JUNK = 0, 1, 2  # what a queued frame is: ISO-TP, sample, garbage fault
_KIND = 3  # the kind's bits; above them, how often the bus destroyed the frame (retransmissions)
_RETX = 4
#: An active error frame: 6 dominant flag bits, up to 6 echoed, 8 delimiter bits, 3 intermission.
ERROR_FRAME_BITS = 23
_MAX_RETX = 32  # a controller hit this often in a row is error-passive anyway: it goes through

#: One sample as its three 8-byte frames A, G, X (SPEC §4).
_CAN_SAMPLE_DTYPE = np.dtype([
    ("a_seq", "u1"), ("status", "u1"), ("temp", "<i2"), ("t_us", "<u4"),
    ("g_seq", "u1"), ("g_zero", "u1"), ("gyro", "<i2", (3,)),
    ("x_seq", "u1"), ("x_zero", "u1"), ("accel", "<i2", (3,)),
])
assert _CAN_SAMPLE_DTYPE.itemsize == 24


def can_sample_frames(rows: npt.NDArray[np.void]) -> npt.NDArray[np.uint8]:
    """Every ``SAMPLE_DTYPE`` row as its frames A, G, X: (n, 3, 8) bytes.

    The same bytes as ``encode_can_sample`` for each sample, for all rows at once.
    """
    out = np.zeros(rows.shape[0], dtype=_CAN_SAMPLE_DTYPE)
    seq8 = (rows["seq"] & 0xFF).astype(np.uint8)
    out["a_seq"] = out["g_seq"] = out["x_seq"] = seq8
    out["status"] = rows["status"]
    out["temp"] = rows["temp"]
    out["t_us"] = rows["t_us"]
    out["gyro"] = rows["gyro"]
    out["accel"] = rows["accel"]
    return out.view(np.uint8).reshape(-1, 3, 8)


def _message_map(arbitration_id: int, data: bytes, timestamp: float) -> dict[str, Any]:
    """A frame as python-can's ``pack_message`` lays it out (same keys, same order)."""
    return {
        "timestamp": timestamp, "arbitration_id": arbitration_id, "is_extended_id": False,
        "is_remote_frame": False, "is_error_frame": False, "channel": None,
        "dlc": len(data), "data": data, "is_fd": False, "bitrate_switch": False,
        "error_state_indicator": False,
    }


_TEMPLATES: dict[tuple[int, int], tuple[bytes, bytes, bytes]] = {}
_TS = struct.Struct(">d")


def _template(arbitration_id: int, size: int) -> tuple[bytes, bytes, bytes]:
    """(head, middle, tail) of a frame's datagram, packed by msgpack itself once."""
    key = (arbitration_id, size)
    parts = _TEMPLATES.get(key)
    if parts is None:
        packed = msgpack.packb(_message_map(arbitration_id, b"\xa5" * size, 0.0),
                               use_bin_type=True)
        at = packed.index(b"\xa4data\xc4" + bytes([size])) + 7
        if packed[11] != 0xCB:  # pragma: no cover - msgpack's float64 marker
            raise FleetError("unexpected msgpack layout for a CAN datagram")
        parts = (packed[:12], packed[20:at], packed[at + size:])
        _TEMPLATES[key] = parts
    return parts


def pack_datagram(arbitration_id: int, data: bytes, timestamp: float) -> bytes:
    """One classic 11-bit frame as python-can's udp_multicast datagram (a msgpack map).

    msgpack writes a map's entries in order and a float64 as ``0xcb`` + 8 bytes, so a
    frame is a fixed head, the timestamp, a middle fixed per identifier and length, the
    data and a fixed tail; those pieces are packed once by msgpack itself and cached.
    """
    head, middle, tail = _template(arbitration_id, len(data))
    return head + _TS.pack(timestamp) + middle + data + tail


class _BusIO(Protocol):
    def fileno(self) -> int | None: ...
    def receive(self) -> list[tuple[int, bytes]]: ...
    def send_many(self, frames: list[tuple[int, bytes]]) -> int: ...
    def close(self) -> None: ...


_SO_ATTACH_FILTER = 26  # Linux
# classic BPF on the UDP header: drop datagrams whose source port is k, keep the rest
_BPF_DROP_PORT = ((0x28, 0, 0, 0),  # ldh [0]: the UDP source port
                  (0x15, 0, 1, None),  # jeq #k: next, else skip one
                  (0x06, 0, 0, 0),  # ret #0: drop
                  (0x06, 0, 0, 0xFFFFFFFF))  # ret #-1: keep all


def _drop_own_datagrams(sock: socket.socket, port: int) -> ctypes.Array[ctypes.c_char] | None:
    """Have the kernel drop datagrams sent from ``port`` before they reach ``sock``.

    Multicast loops back to every socket of the group on this host, ours included: at
    thousands of frames a second, our own frames would wake the fleet's loop and cost a
    read each. Linux only; elsewhere (None) they are skipped after reading.
    """
    code = b"".join(struct.pack("HBBI", c, jt, jf, port if k is None else k)
                    for c, jt, jf, k in _BPF_DROP_PORT)
    buf = ctypes.create_string_buffer(code, len(code))
    prog = struct.pack("HL", len(_BPF_DROP_PORT), ctypes.addressof(buf))
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, prog)
    except OSError:
        return None
    return buf  # the kernel copied it; kept only for symmetry with the socket's life


class _UdpMulticastIO:
    """python-can's udp_multicast wire format, read and written by the fleet itself."""

    def __init__(self, group: str, port: int) -> None:
        try:
            family = socket.AF_INET6 if ipaddress.ip_address(group).version == 6 \
                else socket.AF_INET
        except ValueError as exc:
            raise FleetError(f"udp_multicast channel {group!r} is not an IP address") from exc
        self._dest = (group, port)
        rx = socket.socket(family, socket.SOCK_DGRAM)
        tx = socket.socket(family, socket.SOCK_DGRAM)
        try:
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            with contextlib.suppress(OSError):
                rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
            rx.bind(("", port))
            group_bin = socket.inet_pton(family, group)
            if family == socket.AF_INET:
                rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                              group_bin + struct.pack("@I", socket.INADDR_ANY))
                tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 1))
            else:
                rx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP,
                              group_bin + struct.pack("@I", 0))
                tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS,
                              struct.pack("@I", 1))
            rx.setblocking(False)
            with contextlib.suppress(OSError):
                tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _RCVBUF)
            tx.bind(("", 0))
            tx.setblocking(False)
        except OSError as exc:
            rx.close()
            tx.close()
            raise FleetError(f"cannot open udp_multicast bus {group} port {port}: {exc}") from exc
        self._rx, self._tx = rx, tx
        self._own_port = tx.getsockname()[1]
        self._filter = _drop_own_datagrams(rx, self._own_port)
        self.foreign_errors = 0

    def fileno(self) -> int | None:
        return self._rx.fileno()

    def receive(self) -> list[tuple[int, bytes]]:
        """Every frame waiting from others (the station): (identifier, data)."""
        out: list[tuple[int, bytes]] = []
        for _ in range(_RECV_MAX):
            try:
                data, addr = self._rx.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if addr[1] == self._own_port:
                continue
            try:
                d = msgpack.unpackb(data, raw=False)
                if d.get("is_extended_id") or d.get("is_remote_frame") or d.get("is_error_frame") \
                        or d.get("is_fd"):
                    continue
                out.append((int(d["arbitration_id"]), bytes(d["data"])))
            except (ValueError, KeyError, TypeError, AttributeError,
                    msgpack.exceptions.ExtraData):
                self.foreign_errors += 1
        return out

    def send_many(self, frames: list[tuple[int, bytes]]) -> int:
        """Send frames in order; how many went (the socket can be full: the rest wait)."""
        ts = _TS.pack(time.time())
        sendto, dest, templates = self._tx.sendto, self._dest, _TEMPLATES
        for i, (arb, data) in enumerate(frames):
            parts = templates.get((arb, len(data))) or _template(arb, len(data))
            try:
                sendto(parts[0] + ts + parts[1] + data + parts[2], dest)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.ENOBUFS, errno.EWOULDBLOCK):
                    return i
                raise
        return len(frames)

    def close(self) -> None:
        self._rx.close()
        self._tx.close()


class _VirtualIO:
    """python-can's in-process ``virtual`` bus (tests), polled on every service."""

    def __init__(self, channel: str) -> None:
        try:
            self._bus = can.Bus(interface="virtual", channel=channel,
                                receive_own_messages=False)
        except (can.CanError, OSError, ValueError) as exc:
            raise FleetError(f"cannot open CAN bus virtual:{channel}: {exc}") from exc

    def fileno(self) -> int | None:
        return None

    def receive(self) -> list[tuple[int, bytes]]:
        out: list[tuple[int, bytes]] = []
        for _ in range(_RECV_MAX):
            msg = self._bus.recv(timeout=0)
            if msg is None:
                break
            if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame):
                out.append((int(msg.arbitration_id), bytes(msg.data)))
        return out

    def send_many(self, frames: list[tuple[int, bytes]]) -> int:
        for i, (arb, data) in enumerate(frames):
            try:
                self._bus.send(can.Message(arbitration_id=arb, data=data,
                                           is_extended_id=False, is_fd=False), timeout=0)
            except can.CanError:
                return i
        return len(frames)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._bus.shutdown()


@dataclass
class CanBusStats:
    """What went over one simulated bus (bits with worst-case stuffing, SPEC §4)."""

    board_frames: int = 0
    board_bits: int = 0
    host_frames: int = 0  # frames from others seen on the bus (the station's requests, FC)
    host_bits: int = 0
    send_errors: int = 0  # times the transport was full (the frames waited)


class CanBus:
    """One simulated bus: its transport, its bitrate, the boards on it, arbitration."""

    def __init__(self, interface: str, channel: str, port: int | None = None, *,
                 bitrate: int = DEFAULT_BITRATE, index: int = 0) -> None:
        if bitrate <= 0:
            raise FleetError(f"CAN bitrate must be > 0, got {bitrate}")
        self.interface = interface
        self.channel = channel
        self.index = index
        self.bitrate = int(bitrate)
        self.port: int | None
        self.io: _BusIO
        if interface == "udp_multicast":
            self.port = DEFAULT_CAN_PORT if port is None else int(port)
            self.io = _UdpMulticastIO(channel, self.port)
        elif interface == "virtual":
            self.port = None
            self.io = _VirtualIO(channel)
        else:
            raise FleetError(f"CAN interface {interface!r}: virtual or udp_multicast")
        self.wire = Wire(self.bitrate)
        """Bits on the bus, from the boards and from the station."""
        self.stats = CanBusStats()
        self.nodes: dict[int, CanBoardLink] = {}
        self._pending = 0  # frames queued by the boards
        self._iso_pending = 0  # of those, ISO-TP frames (latency matters: wake for them)

    def fileno(self) -> int | None:
        return self.io.fileno()

    def attach(self, link: CanBoardLink) -> None:
        if link.node_id in self.nodes:
            raise FleetError(f"bus {self.index}: node {link.node_id} twice")
        self.nodes[link.node_id] = link

    def close(self) -> None:
        self.io.close()

    # -- frames from the station ------------------------------------------------

    def on_readable(self, now: float, sim_t: float) -> None:
        """The station's frames: the boards they are for answer at once."""
        got = self._receive(now)
        for link in got:
            link.service(now, sim_t)
        if got:
            self._arbitrate(now)

    def _receive(self, now: float) -> list[CanBoardLink]:
        """Read the station's frames; the boards that got one."""
        got: list[CanBoardLink] = []
        for arb, data in self.io.receive():
            bits = _BITS[min(len(data), 8)]
            link = self.nodes.get(arb - CAN_REQUEST_BASE)
            if link is not None:  # the host's controller retransmits what the bus destroyed
                bits += (bits + ERROR_FRAME_BITS) * link.retransmissions()
            self.wire.occupy(bits, now)
            self.stats.host_frames += 1
            self.stats.host_bits += bits
            if link is not None and arb == link.ids.request:
                link.on_host_frame(data)
                got.append(link)
        return got

    # -- the bus ------------------------------------------------------------------

    def queued(self, now: float, frames: int = 1, iso: bool = False) -> None:
        """A board queued ``frames`` frames (called by the board's link)."""
        if not self._pending:
            self.wire.ready(now)
        self._pending += frames
        if iso:
            self._iso_pending += frames

    def service(self, now: float, sim_t: float) -> None:
        """Station frames in, every board's services, then the bus carries what it can."""
        if self.io.fileno() is None:
            self._receive(now)
        for link in self.nodes.values():
            link.service(now, sim_t)
        self._arbitrate(now)

    def next_due(self) -> float | None:
        due: float | None = None
        for link in self.nodes.values():
            d = link.next_due()
            if d is not None and (due is None or d < due):
                due = d
        if self._iso_pending:
            t = self.wire.free_at
            due = t if due is None else min(due, t)
        return due

    def _arbitrate(self, now: float) -> None:
        """Send frames one after the other while the bus is free by ``now``; the lowest
        identifier among the boards' first frames wins each time. A frame goes on the
        bus when it starts, so the bus is ahead of ``now`` by at most one frame."""
        wire = self.wire
        if not self._pending or wire.free_at > now:
            return
        heads = [(q[0][0], node, link) for node, link in self.nodes.items()
                 if (q := link.queue)]
        heapq.heapify(heads)
        picked: list[tuple[CanBoardLink, tuple[int, bytes, int]]] = []
        free_at, rate = wire.free_at, wire.rate
        while heads and free_at <= now:
            _, node, link = heads[0]
            frame = link.queue.popleft()
            picked.append((link, frame))
            free_at += (_BITS[len(frame[1])] * (1 + frame[2] // _RETX)
                        + ERROR_FRAME_BITS * (frame[2] // _RETX)) / rate
            if link.queue:
                heapq.heapreplace(heads, (link.queue[0][0], node, link))
            else:
                heapq.heappop(heads)
        sent = self.io.send_many([(arb, data) for _, (arb, data, _) in picked])
        stats = self.stats
        for link, (_, data, kind) in picked[:sent]:
            bits = _BITS[len(data)]
            wire.carry(bits)
            stats.board_frames += 1
            stats.board_bits += bits
            if kind >= _RETX:  # the destroyed tries and their error frames took the bus too
                extra = (bits + ERROR_FRAME_BITS) * (kind // _RETX)
                wire.carry(extra)
                stats.board_bits += extra
            self._pending -= 1
            if kind & _KIND == _ISO:
                self._iso_pending -= 1
            link.sent(kind & _KIND)
        if sent < len(picked):
            # the transport is full (nobody reads fast enough): the rest wait, in order,
            # and the bus tries again a little later (as a controller retries)
            stats.send_errors += 1
            for link, frame in reversed(picked[sent:]):
                link.queue.appendleft(frame)
            wire.stall(now + _RETRY_S)

    def discard(self, link: CanBoardLink) -> None:
        """A board's queue was emptied (unplug): forget its frames."""
        for _, _, kind in link.queue:
            self._pending -= 1
            if kind & _KIND == _ISO:
                self._iso_pending -= 1
        link.queue.clear()


@dataclass
class CanLinkStats:
    requests: int = 0
    responses: int = 0
    samples_sent: int = 0  # samples queued for the bus
    samples_dropped: int = 0  # the transmit queue was full, or the node was unplugged
    frames_sent: int = 0  # sample frames that went on the bus
    iso_frames_sent: int = 0  # ISO-TP frames that went on the bus
    frames_dropped_out: int = 0
    frames_retransmitted: int = 0  # tries the bus destroyed (``corrupt``), both ways
    frames_dropped_in: int = 0
    garbage_frames: int = 0
    ignored_while_unplugged: int = 0
    unplugs: int = 0
    replugs: int = 0


class CanBoardLink:
    """One board on a simulated CAN bus: node id, ISO-TP services, sample frames."""

    def __init__(
        self,
        name: str,
        firmware: LinkedBoard,
        bus: CanBus,
        node_id: int,
        faults: FaultConfig | None = None,
        rng: np.random.Generator | None = None,
        *,
        fault_window_s: tuple[float, float] = (2.0, 60.0),
        tx_queue_frames: int = DEFAULT_TX_QUEUE_FRAMES,
    ) -> None:
        self.name = name
        self.firmware = firmware
        self.bus = bus
        self.node_id = node_id
        self.ids = can_ids(node_id)
        self.faults = faults if faults is not None else FaultConfig()
        self._rng = rng if rng is not None else np.random.default_rng()
        self.fault_window_s = fault_window_s
        self.tx_queue_frames = int(tx_queue_frames)
        self.stats = CanLinkStats()
        self.queue: deque[tuple[int, bytes, int]] = deque()
        """Frames waiting for the bus, in order: (identifier, data, kind)."""
        self.overrun = Overrun()
        """Dropped samples, and the OVERRUN the next one sent carries."""
        self.now = 0.0
        self._sample_ids = (self.ids.sample_a, self.ids.sample_g, self.ids.sample_x)
        self._due: list[tuple[float, int, bytes]] = []
        self._order = itertools.count()
        self._unplug_at: list[float] = []
        self._unplugged_until: float | None = None
        self._rx: deque[isotp.CanMessage] = deque()
        self._stack: isotp.TransportLayerLogic | None = None
        self.own_uds: CanUds | None = firmware.attach_can()
        """The board's own ISO-TP server (a C board), or None: can-isotp serves it."""

    # -- lifecycle ---------------------------------------------------------------

    def start(self, now: float) -> None:
        if self._stack is not None:
            return
        self.now = now
        lo, hi = self.fault_window_s
        self._unplug_at = sorted(
            now + float(x) for x in self._rng.uniform(lo, hi, int(self.faults.unplug))
        )
        address = isotp.Address(isotp.AddressingMode.Normal_11bits,
                                rxid=self.ids.request, txid=self.ids.response)
        self._stack = isotp.TransportLayerLogic(
            rxfn=self._iso_rx, txfn=self._iso_tx, address=address,
            error_handler=self._on_error, params=dict(ISOTP_PARAMS))
        self.bus.attach(self)

    def close(self) -> None:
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
        self.bus.discard(self)
        self.stats.unplugs += 1

    # -- ISO-TP ----------------------------------------------------------------------

    def _on_error(self, exc: Exception) -> None:
        log.debug("%s: ISO-TP: %s", self.name, exc)

    def _iso_rx(self, timeout: float) -> isotp.CanMessage | None:
        return self._rx.popleft() if self._rx else None

    def _iso_tx(self, msg: isotp.CanMessage) -> None:
        data = self.damage_outgoing(bytes(msg.data))
        if data is not None:
            self._enqueue(msg.arbitration_id, data, _ISO + _RETX * self.retransmissions())

    def on_host_frame(self, data: bytes) -> None:
        """A frame on this node's request identifier (called by the bus)."""
        if not self.accept_incoming():
            return
        if self.own_uds is not None:
            self.stats.requests += 1 if data[:1] and data[0] >> 4 in (0, 1) else 0
            self.own_uds.frame(self.ids.request, data, self.now)
            self._flush_own(self.own_uds)
            return
        self._rx.append(isotp.CanMessage(arbitration_id=self.ids.request, dlc=len(data),
                                         data=data, extended_id=False))

    # -- faults -------------------------------------------------------------------------

    def _frame_hit(self, p: float) -> bool:
        if p <= 0:
            return False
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
        return data

    def retransmissions(self) -> int:
        """How often the bus destroys one frame of this node before it goes through
        (``corrupt``: each try is hit with 1-(1-p)^8; the controller retries at once)."""
        n = 0
        while n < _MAX_RETX and self._frame_hit(self.faults.corrupt):
            n += 1
        self.stats.frames_retransmitted += n
        return n

    def _maybe_garbage(self) -> None:
        p = self.faults.garbage
        if p <= 0 or float(self._rng.random()) >= p:
            return
        ids = self.ids
        choices = (ids.sample_a, ids.sample_g, ids.sample_x, ids.response)
        arb = int(choices[int(self._rng.integers(0, len(choices)))])
        n = int(self._rng.integers(0, 9))
        self.stats.garbage_frames += 1
        self._enqueue(arb, self._rng.integers(0, 256, n, dtype=np.uint8).tobytes(), _JUNK)

    # -- the board's side (fleet I/O thread) -------------------------------------------

    def _enqueue(self, arb: int, data: bytes, kind: int) -> None:
        self.bus.queued(self.now, 1, kind & _KIND == _ISO)
        self.queue.append((arb, data, kind))

    def sent(self, kind: int) -> None:
        """The bus carried one of this board's frames."""
        if kind == _SAMPLE:
            self.stats.frames_sent += 1
        elif kind == _ISO:
            self.stats.iso_frames_sent += 1

    def service(self, now: float, sim_t: float) -> None:
        """Faults, requests that arrived, responses that are due (called by the bus)."""
        self.now = now
        if self._unplug_at and now >= self._unplug_at[0] and self._unplugged_until is None:
            self._unplug_at.pop(0)
            self.unplug(now)
        if self._unplugged_until is not None and now >= self._unplugged_until:
            self._unplugged_until = None
            self.stats.replugs += 1
        if self.own_uds is not None:
            self._flush_own(self.own_uds)
            return
        stack = self._stack
        if stack is None:
            return
        if self._rx or stack.is_rx_active() or stack.transmitting():
            stack.process()
            while stack.available():
                req = stack.recv(block=False)
                if req is None:
                    break
                self.stats.requests += 1
                if self._unplugged_until is not None:
                    continue
                for delay, resp in self.firmware.handle_request(bytes(req), now, sim_t=sim_t):
                    heapq.heappush(self._due, (now + delay, next(self._order), resp))
        if self._due and self._due[0][0] <= now:
            while self._due and self._due[0][0] <= now:
                _, _, resp = heapq.heappop(self._due)
                stack.send(resp)
                self.stats.responses += 1
            stack.process()

    def _flush_own(self, uds: CanUds) -> None:
        """Queue the frames the board's own ISO-TP server sent (its timers run here)."""
        for arb, data in uds.service(self.now):
            if arb != self.ids.response:
                continue  # samples come from the fleet's frames of the rows
            out = self.damage_outgoing(data)
            if out is not None:
                self._enqueue(arb, out, _ISO + _RETX * self.retransmissions())
                self.stats.responses += 1 if out[0] >> 4 in (0, 1) else 0

    def next_due(self) -> float | None:
        if self.own_uds is not None:
            # the server's timers (N_Bs, STmin pacing) want a look now and then
            return self.now + 0.01 if self.own_uds.busy() else None
        return self._due[0][0] if self._due else None

    def accept_samples(self, rows: npt.NDArray[np.void], now: float,
                       due: float | None = None) -> int:
        """How many of these due samples (a prefix) the transmit queue takes.

        The rest are dropped and counted; the first sample taken after a drop gets
        OVERRUN here, before it is framed. An unplugged node loses them all. When the
        fleet ran late (``due`` before ``now``), the queue also takes this board's share
        of what the bus could have carried meanwhile: the fleet's lateness delays
        samples, it does not lose them.
        """
        self.now = now
        n = rows.shape[0]
        if self._unplugged_until is not None:
            self.stats.samples_dropped += n
            return 0
        room = self.tx_queue_frames - len(self.queue)
        if due is not None and due < now:
            share = self.bus.wire.rate / _BITS[8] / max(1, len(self.bus.nodes))
            room += int((now - due) * share)
        keep = min(n, max(0, room) // 3)
        self.stats.samples_dropped += self.overrun.take(rows, keep)
        return keep

    def send_sample_frames(self, frames: npt.NDArray[np.uint8], now: float,
                           due: float | None = None) -> None:
        """Queue the A, G, X frames of the samples :meth:`accept_samples` took.

        ``due``: when the fleet should have made them; an idle bus could have started
        carrying them then (the fleet's own lateness delays samples, it does not lose
        them)."""
        self.now = now
        k = frames.shape[0]
        if not k:
            return
        ids = self._sample_ids
        faulty = bool(self.faults.drop or self.faults.corrupt or self.faults.garbage)
        flat = frames.reshape(-1, 8)
        if not faulty:
            self.bus.queued(now if due is None else min(now, due), 3 * k)
            data = flat.tobytes()
            self.queue.extend((ids[i % 3], data[8 * i:8 * i + 8], _SAMPLE)
                              for i in range(3 * k))
        else:
            for i, row in enumerate(flat):
                self._maybe_garbage()
                damaged = self.damage_outgoing(row.tobytes())
                if damaged is not None:
                    self._enqueue(ids[i % 3], damaged, _SAMPLE + _RETX * self.retransmissions())
        self.stats.samples_sent += k
