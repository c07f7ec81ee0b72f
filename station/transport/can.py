"""A board at a node id on a shared CAN bus: ISO-TP for services, periodic sample frames.

CAN targets are `INTERFACE:CHANNEL` strings handed to `can.Bus`; every bus
object gets exactly one `can.Notifier` (python-can allows only one reader per
bus) with one listener of ours, which classifies each frame by its identifier
and hands it to its node: sample frames to the node's assembler, response
frames to a queue that the node's ISO-TP stack (`isotp.TransportLayer`, through
its public rxfn/txfn interface) reads. Each bus admits a bounded number of
multi-frame exchanges at once. Only public python-can and can-isotp API is used.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import socket
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import udsoncan.connections
from udsoncan.exceptions import TimeoutException

from firmware_protocol.messages import (
    SAMPLE_DTYPE,
    CanFrameKind,
    CanSampleAssembler,
    RawSample,
    can_ids,
    classify_can_id,
)
from station.config import Config
from station.errors import TransportError
from station.model import Target, Transport
from station.transport.base import BoardLink, LinkStats

__all__ = [
    "CAN_EXCHANGES_PER_BUS",
    "GATE_TIMEOUT_S",
    "UDP_RCVBUF",
    "CanBusHub",
    "CanLink",
    "GatedConnection",
    "NO_BITRATE",
    "ReceiveBuffer",
    "parse_can_target",
    "receive_buffer_of",
    "widen_receive_buffer",
]

#: python-can interfaces whose channel is not a device that takes a bitrate
NO_BITRATE = ("virtual", "udp_multicast")

log = logging.getLogger(__name__)


#: multi-frame ISO-TP exchanges in flight per bus. All runners start together;
#: 32 boards reading two 648-byte slots at once is ~6,000 frames inside one P2
#: (bench/BENCHMARKS.md, part 6): even a real bus would time some out.
CAN_EXCHANGES_PER_BUS = 4


@dataclass
class _BusEntry:
    bus: Any
    notifier: Any
    nodes: dict[int, CanLink] = field(default_factory=dict)
    users: int = 0
    receive_buffer: ReceiveBuffer | None = None
    """What the bus socket's receive buffer was asked to be and got (datagram buses)."""
    exchanges: threading.BoundedSemaphore = field(
        default_factory=lambda: threading.BoundedSemaphore(CAN_EXCHANGES_PER_BUS)
    )


#: receive buffer asked for a udp_multicast bus socket (SO_RCVBUFFORCE with CAP_NET_ADMIN,
#: else SO_RCVBUF, which the kernel caps at net.core.rmem_max)
UDP_RCVBUF = 16 << 20


@dataclass(frozen=True)
class ReceiveBuffer:
    """What a bus socket's receive buffer was asked to be and what the kernel gave."""

    asked: int
    got: int
    forced: bool
    """True when SO_RCVBUFFORCE took it (beyond rmem_max); False: SO_RCVBUF, capped."""


def receive_buffer_of(bus: Any) -> int | None:
    """The receive buffer (bytes, as the kernel reports it) of a bus with a socket fd, or None."""
    sock = _socket_of(bus)
    if sock is None:
        return None
    with sock:
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def _socket_of(bus: Any) -> socket.socket | None:
    """A duplicate of the bus's socket, through python-can's public ``BusABC.fileno()``.

    The duplicate shares the kernel socket, so options set on it apply to the
    bus; closing it leaves the bus's own descriptor open.
    """
    try:
        fd = int(bus.fileno())
    except (NotImplementedError, AttributeError, TypeError, ValueError, OSError):
        return None
    if fd < 0:
        return None
    try:
        sock = socket.socket(fileno=os.dup(fd))
    except OSError:
        return None
    if sock.type != socket.SOCK_DGRAM:
        sock.close()
        return None
    return sock


def widen_receive_buffer(bus: Any, size: int = UDP_RCVBUF) -> ReceiveBuffer | None:
    """Give a datagram bus socket (udp_multicast) room for a GIL pause's worth of frames.

    Every CAN frame is one datagram costing ~1 KiB of socket buffer, so the
    default 208 KiB holds ~200 frames: 30 ms of four boards' samples at the
    simulated speeds. When the bus's reader waits that long for the GIL the
    kernel drops the rest, silently (they show up as lost samples). Real CAN
    interfaces queue in the driver; only this cross-process bus needs it.
    None: the bus has no datagram socket (a real adapter, the virtual bus).
    """
    sock = _socket_of(bus)
    if sock is None:
        return None
    with sock:
        forced = False
        force = getattr(socket, "SO_RCVBUFFORCE", None)
        if force is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, force, size)
                forced = True
            except OSError:  # needs CAP_NET_ADMIN
                pass
        if not forced:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)  # capped, never refused
        got = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    buf = ReceiveBuffer(size, got, forced)
    log.info("CAN bus socket receive buffer: asked %d B, got %d B (%s)", size, got,
             "SO_RCVBUFFORCE" if forced else "SO_RCVBUF, capped at net.core.rmem_max")
    return buf


class CanBusHub:
    """Opens each CAN bus once and fans its frames out to the nodes on it."""

    def __init__(self) -> None:
        self._buses: dict[tuple[str, str, int], _BusEntry] = {}
        self._lock = threading.Lock()

    def attach(self, link: CanLink) -> _BusEntry:
        import can

        key = (link.interface, link.channel, link.port)
        with self._lock:
            entry = self._buses.get(key)
            if entry is None:
                kwargs: dict[str, Any] = dict(link.bus_kwargs)
                if link.port and link.interface == "udp_multicast":
                    kwargs["port"] = link.port
                try:
                    bus = can.Bus(interface=link.interface, channel=link.channel, **kwargs)
                except Exception as exc:  # noqa: BLE001 - python-can backends raise anything
                    raise TransportError(
                        f"CAN {link.interface}:{link.channel}: cannot open: {exc}"
                    ) from None
                entry = _BusEntry(bus=bus, notifier=None)
                if link.interface == "udp_multicast" and link.receive_buffer:
                    entry.receive_buffer = widen_receive_buffer(bus, link.receive_buffer)
                notifier = can.Notifier(bus, [_Dispatcher(entry)], timeout=0.05)
                entry.notifier = notifier
                self._buses[key] = entry
            entry.nodes[link.node_id] = link
            entry.users += 1
            return entry

    def detach(self, link: CanLink) -> None:
        key = (link.interface, link.channel, link.port)
        with self._lock:
            entry = self._buses.get(key)
            if entry is None:
                return
            entry.nodes.pop(link.node_id, None)
            entry.users -= 1
            if entry.users <= 0:
                try:
                    entry.notifier.stop(timeout=1.0)
                finally:
                    entry.bus.shutdown()
                del self._buses[key]

    def shutdown(self) -> None:
        with self._lock:
            entries = list(self._buses.values())
            self._buses.clear()
        for entry in entries:
            try:
                entry.notifier.stop(timeout=1.0)
            finally:
                entry.bus.shutdown()


class _Dispatcher:
    """The one notifier listener of a bus (python-can's Listener interface): routes each
    frame by its identifier to its node, samples to the assembler, responses to ISO-TP."""

    def __init__(self, entry: _BusEntry) -> None:
        self.entry = entry

    def __call__(self, msg: Any) -> None:
        self.on_message_received(msg)

    def on_message_received(self, msg: Any) -> None:
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        hit = classify_can_id(msg.arbitration_id)
        if hit is None:
            return
        kind, node = hit
        link = self.entry.nodes.get(node)
        if link is not None:
            link._on_frame(msg.arbitration_id, bytes(msg.data), kind)

    def on_error(self, exc: Exception) -> None:
        for link in list(self.entry.nodes.values()):
            link._mark_lost(f"bus error: {exc}")

    def stop(self) -> None:
        pass


#: frames of one node's responses queued for its ISO-TP stack (a 4095-byte answer is 586)
ISOTP_QUEUE_FRAMES = 4096

#: how long a request waits for one of its bus's exchange slots before it is a "bus busy"
#: timeout (counted, and retried like any other timeout by the service client)
GATE_TIMEOUT_S = 10.0


class GatedConnection(udsoncan.connections.BaseConnection):
    """Holds one of the bus's exchange slots from a request until its response.

    The slot is held only when it was acquired: an acquire that times out is a
    "bus busy" that the service client counts and retries (it raises udsoncan's
    TimeoutException, the same as a request nobody answered), and nothing is
    released that this connection does not hold, so the bus's BoundedSemaphore
    can never be over-released however the exchange ends.
    """

    board_link: BoardLink | None = None
    """The link behind it: its counters measure the line for the service client."""

    def __init__(self, inner: Any, gate: threading.BoundedSemaphore, name: str,
                 stats: LinkStats | None = None, gate_timeout_s: float = GATE_TIMEOUT_S) -> None:
        super().__init__(name)
        self.inner = inner
        self.gate = gate
        self.stats = stats
        self.gate_timeout_s = gate_timeout_s
        self._held = False

    @property
    def held(self) -> bool:
        return self._held

    def _release(self) -> None:
        if self._held:
            self._held = False
            self.gate.release()

    def open(self) -> GatedConnection:
        self.inner.open()
        return self

    def close(self) -> None:
        self._release()
        self.inner.close()

    def is_open(self) -> bool:
        return bool(self.inner.is_open())

    def empty_rxqueue(self) -> None:
        self._release()
        self.inner.empty_rxqueue()

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        if not self._held:
            if not self.gate.acquire(timeout=self.gate_timeout_s):
                if self.stats is not None:
                    self.stats.bus_busy += 1
                raise TimeoutException(
                    f"bus busy: no free exchange slot on the bus within {self.gate_timeout_s:g} s"
                )
            self._held = True
        try:
            self.inner.specific_send(payload, timeout)
        except Exception:  # the slot is released whatever failed; the error goes on up
            self._release()
            raise

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        try:
            frame: bytes | None = self.inner.specific_wait_frame(timeout)
        except Exception:  # the slot is released whatever failed; the error goes on up
            self._release()
            raise
        # a response-pending (7F xx 78) keeps the slot: the real answer follows
        if not (frame and len(frame) == 3 and frame[0] == 0x7F and frame[2] == 0x78):
            self._release()
        return frame


class CanLink(BoardLink):
    """A board at a node id on a shared bus: ISO-TP for services, periodic sample frames."""

    transport = Transport.CAN
    damage_observable = False  # a lost CAN frame leaves no trace on the host's side
    can_reenumerate = False

    @property
    def wire_rate(self) -> float:
        return float(self.bus_kwargs.get("bitrate") or 500_000)

    @classmethod
    def from_target(cls, target: Target, config: Config, hub: CanBusHub | None = None) -> CanLink:
        """The registry's factory (station/transport/__init__.py): `hub` is the run's, or one
        of its own, which closes the bus with the link (right for a single-board command)."""
        kwargs: dict[str, Any] = {}
        if target.interface not in NO_BITRATE and config.can.bitrate > 0:
            kwargs["bitrate"] = config.can.bitrate
        return cls(hub or CanBusHub(), target.interface, target.channel, target.node_id,
                   port=target.port, bus_kwargs=kwargs, receive_buffer=config.can.receive_buffer)

    def __init__(
        self,
        hub: CanBusHub,
        interface: str,
        channel: str,
        node_id: int,
        port: int = 0,
        bus_kwargs: dict[str, Any] | None = None,
        receive_buffer: int = UDP_RCVBUF,
    ) -> None:
        super().__init__()
        self.hub = hub
        self.receive_buffer = receive_buffer
        """Bytes asked for the bus socket's receive buffer (datagram buses; 0: the OS's)."""
        self.interface = interface
        self.channel = channel
        self.node_id = node_id
        self.port = port
        self.bus_kwargs = dict(bus_kwargs or {})
        self.name = f"{interface}:{channel}" + (f"@{port}" if port else "") + f":{node_id}"
        self.ids = can_ids(node_id)
        self._assembler = CanSampleAssembler(node_id)
        self._entry: _BusEntry | None = None
        self._stack: Any = None
        self._conn: Any = None
        self._rows: list[tuple[int, int, int, tuple[int, int, int], tuple[int, int, int], int]] = []
        self._iso_rx: queue.Queue[Any] = queue.Queue(maxsize=ISOTP_QUEUE_FRAMES)

    def open(self) -> None:
        import can
        import isotp

        self._entry = self.hub.attach(self)
        bus = self._entry.bus
        rxq = self._iso_rx
        while not rxq.empty():  # frames of an earlier opening (a reconnect) are stale
            rxq.get_nowait()

        def rxfn(timeout: float) -> Any:
            try:
                return rxq.get(timeout=timeout)
            except queue.Empty:
                return None

        def txfn(m: Any) -> None:
            bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data,
                                 is_extended_id=m.is_extended_id, is_fd=m.is_fd,
                                 bitrate_switch=m.bitrate_switch))

        address = isotp.Address(
            isotp.AddressingMode.Normal_11bits, txid=self.ids.request, rxid=self.ids.response
        )
        params = {
            "tx_padding": 0xCC,
            "tx_data_length": 8,
            "max_frame_size": 4095,
            "rx_flowcontrol_timeout": 1000,
            "rx_consecutive_frame_timeout": 1000,
            "blocking_send": False,
        }
        # a plain TransportLayer (public rxfn/txfn interface), fed by the bus's one listener with
        # this node's response frames only: no notifier listener per node (BENCHMARKS §1, item 1)
        self._stack = isotp.TransportLayer(
            rxfn=rxfn, txfn=txfn, address=address, params=params, error_handler=self._isotp_error
        )
        inner = udsoncan.connections.PythonIsoTpConnection(self._stack, name=self.name)
        self._conn = GatedConnection(inner, self._entry.exchanges, self.name, self.stats)
        self._conn.board_link = self
        self._conn.open()
        self.lost.clear()

    def _isotp_error(self, error: Exception) -> None:
        self.stats.isotp_errors += 1
        log.debug("%s: ISO-TP: %s", self.name, error)

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:  # noqa: BLE001
                pass
            self._conn = None
        if self._entry is not None:
            self.hub.detach(self)
            self._entry = None

    def connection(self) -> udsoncan.connections.BaseConnection:
        if self._conn is None:
            raise TransportError(f"{self.name}: not open")
        conn: udsoncan.connections.BaseConnection = self._conn
        return conn

    def _mark_lost(self, why: str) -> None:
        if not self.lost.is_set():
            self.stats.disconnects += 1
            self.lost.set()

    def _on_frame(self, arb_id: int, data: bytes, kind: Any) -> None:
        if kind is CanFrameKind.RESPONSE:
            import isotp

            try:
                self._iso_rx.put_nowait(isotp.CanMessage(arbitration_id=arb_id, data=data, dlc=len(data)))
            except queue.Full:  # a stack that stopped reading: ISO-TP times the exchange out
                self.stats.isotp_errors += 1
            return
        if kind is CanFrameKind.REQUEST:
            return  # our own requests, heard back on a bus that echoes them
        sample: RawSample | None = self._assembler.feed(arb_id, data)
        self.stats.frames = self._assembler.stats.frames
        self.stats.incomplete = self._assembler.stats.incomplete
        self.stats.bad_length = self._assembler.stats.bad_length
        if sample is None:
            return
        row = (sample.seq, sample.t_us, sample.temp, sample.gyro, sample.accel, sample.status)
        with self._lock:
            self._rows.append(row)

    def drain(self) -> np.ndarray:
        with self._lock:
            rows, self._rows = self._rows, []
        if rows:
            self._push_samples(np.array(rows, dtype=SAMPLE_DTYPE))
        return super().drain()

    def reset_stream(self) -> None:
        self._assembler.reset()


#: one item of a CAN node list: a node id or a range of them ("3" or "1-4")
_NODE_ITEM = re.compile(r"\d+(-\d+)?")


def parse_can_target(text: str) -> tuple[str, str, list[int], int]:
    """INTERFACE:CHANNEL[:NODES][@PORT] -> (interface, channel, nodes, port).

    NODES is a comma-separated list of node ids and ranges (``1,2,5-8``). The
    channel of udp_multicast is an IP address, so the node list is taken after
    the last colon only when it is made of such items. ``config[:NODES]`` takes
    interface and channel from python-can's own configuration.
    """
    port = 0
    if "@" in text:
        text, _, p = text.rpartition("@")
        try:
            port = int(p)
        except ValueError:
            raise ValueError(f"bad CAN port in {text!r}@{p}") from None
    parts = text.split(":")
    if parts[0] == "config" and len(parts) <= 2:
        # python-can's own conventions: CAN_INTERFACE / CAN_CHANNEL, ~/.canrc, /etc/can.conf
        interface, channel = _python_can_default()
        parts = [interface, channel, *parts[1:]] if len(parts) == 2 else [interface, channel]
    if len(parts) < 2 or not parts[0]:
        raise ValueError(f"CAN target {text!r}: expected INTERFACE:CHANNEL[:NODE,...]")
    nodes: list[int] = []
    last = parts[-1]
    items = [p.strip() for p in last.split(",")]
    if len(parts) >= 3 and all(_NODE_ITEM.fullmatch(p) for p in items):
        for item in items:
            lo, _, hi = item.partition("-")
            first, end = int(lo), int(hi or lo)
            if end < first:
                raise ValueError(f"CAN node range {item!r} in {text!r} runs backwards")
            if not (1 <= first and end <= 63):
                raise ValueError(f"CAN node id {first if first < 1 else end} out of range 1..63")
            nodes += range(first, end + 1)
        parts = parts[:-1]
    interface, channel = parts[0], ":".join(parts[1:])
    for n in nodes:
        if not 1 <= n <= 63:
            raise ValueError(f"CAN node id {n} out of range 1..63")
    return interface, channel, nodes, port


def _python_can_default() -> tuple[str, str]:
    """The interface and channel python-can's configuration names, for the target ``config``."""
    import can

    missing = ValueError(
        "CAN target 'config': python-can has no interface and channel configured "
        "(set CAN_INTERFACE and CAN_CHANNEL, or a [default] section in ~/.canrc)"
    )
    try:
        cfg = can.util.load_config()
    except can.CanInterfaceNotImplementedError as exc:
        if '"None"' in str(exc):  # load_config's way of saying that no source names one
            raise missing from None
        raise ValueError(f"CAN target 'config': python-can's configuration: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a bad file
        raise ValueError(f"CAN target 'config': python-can's configuration: {exc}") from None
    interface, channel = cfg.get("interface"), cfg.get("channel")
    if not interface or channel is None:
        raise missing
    return str(interface), str(channel)


