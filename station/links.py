"""Transports: a board reached by a serial URL or by a node id on a CAN bus.

Both kinds give the engine the same two things: a udsoncan connection for the
services, and a `drain()` of the samples received since the last call as one
`SAMPLE_DTYPE` array. The engine never sees a byte, a frame or a CAN id.

Serial targets are pyserial URLs (`serial_for_url`): a device path, `socket://`,
`rfc2217://`, `hwgrep://`. CAN targets are `INTERFACE:CHANNEL` strings handed to
`can.Bus`; every bus object gets exactly one `can.Notifier` (python-can allows
only one reader per bus), shared by all nodes on it.
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import udsoncan.connections
from udsoncan.exceptions import TimeoutException

from firmware_protocol.framing import FrameDecoder, encode_frame
from firmware_protocol.messages import (
    SAMPLE_DTYPE,
    CanSampleAssembler,
    PayloadStats,
    RawSample,
    can_ids,
    classify_can_id,
    split_payloads,
    uds_payload,
)

from . import serial_pool
from .errors import TransportError

log = logging.getLogger(__name__)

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
    unknown_type: int = 0
    bad_length: int = 0
    incomplete: int = 0
    isotp_errors: int = 0
    dropped_backlog: int = 0
    unsolicited: int = 0
    disconnects: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class _QueueConnection(udsoncan.connections.BaseConnection):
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

    def open(self) -> _QueueConnection:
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

    transport: str = ""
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

    # life cycle --------------------------------------------------------
    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def connection(self) -> udsoncan.connections.BaseConnection:
        raise NotImplementedError


class SerialLink(BoardLink):
    """A board behind a pyserial URL, read by the shared pool (station/serial_pool.py)."""

    transport = "serial"

    def __init__(self, url: str, baudrate: int = 115200) -> None:
        super().__init__()
        self.url = url
        self.name = url
        self.baudrate = baudrate
        self._ser: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._write_lock = threading.Lock()
        self._conn = _QueueConnection(url, self._send_uds)
        self._conn.board_link = self
        self._payload_stats = PayloadStats()
        self._decoder = FrameDecoder()
        self._fd: int | None = None

    def open(self) -> None:
        import serial

        # pyserial's rfc2217 client refuses any write_timeout (NotImplementedError);
        # its socket's own 5 s timeout bounds a write there instead
        write_timeout = None if self.url.lower().startswith("rfc2217://") else 2.0
        try:
            self._ser = serial.serial_for_url(
                self.url, baudrate=self.baudrate, timeout=0.05, write_timeout=write_timeout
            )
        except (serial.SerialException, OSError, ValueError, NotImplementedError) as exc:
            raise TransportError(f"{self.url}: cannot open: {exc}") from None
        self.lost.clear()
        self._stop.clear()
        self._conn.open()
        self._decoder = FrameDecoder()
        self._fd = _pollable_fd(self._ser)
        if self._fd is not None:
            serial_pool.pool().add(self._fd, self._on_bytes, self._mark_lost)
        else:
            self._thread = threading.Thread(target=self._reader, name=f"rx {self.url}", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._fd is not None:
            serial_pool.pool().remove(self._fd)  # before the close: the fd number is reused
            self._fd = None
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:  # noqa: BLE001 - closing a vanished port may fail any way
                pass
            self._ser = None
        self._conn.close()

    def connection(self) -> udsoncan.connections.BaseConnection:
        return self._conn

    def _send_uds(self, data: bytes) -> None:
        # the second 0x00 (an empty frame, ignored by any receiver) ends the frame even if
        # noise damaged its own delimiter, so a v1.1 board drops and NAKs it at once (SPEC §1)
        frame = encode_frame(uds_payload(data)) + b"\x00"
        ser = self._ser
        if ser is None:
            raise TransportError(f"{self.url}: not open")
        try:
            with self._write_lock:
                ser.write(frame)
        except Exception as exc:  # noqa: BLE001 - pyserial raises several types
            self._mark_lost(f"write failed: {exc}")
            raise TransportError(f"{self.url}: write failed: {exc}") from None
        if self._fd is not None:
            serial_pool.pool().kick()  # the answer is read at once, not after the pool's pause

    def _mark_lost(self, why: str) -> None:
        if not self.lost.is_set():
            log.warning("%s: link lost: %s", self.url, why)
            self.stats.disconnects += 1
            self.lost.set()

    def _reader(self) -> None:
        """The thread of a port without a descriptor the pool can watch (rfc2217://, loop://)."""
        ser = self._ser
        while not self._stop.is_set():
            try:
                waiting = ser.in_waiting
                data = ser.read(waiting if waiting > 0 else 1)
            except Exception as exc:  # noqa: BLE001 - EIO, SerialException, socket errors
                self._mark_lost(str(exc))
                return
            if data:
                self._on_bytes(data)

    def _on_bytes(self, data: bytes) -> None:
        """Bytes off the port, from the pool's thread or this port's own; never both."""
        self.stats.bytes_in += len(data)
        payloads = self._decoder.feed_payloads(data)
        d = self._decoder.stats
        self.stats.frames = d.frames
        self.stats.crc = d.crc
        self.stats.frame_errors = d.errors
        if not payloads:
            return
        batch = split_payloads(payloads, self._payload_stats)
        self.stats.unknown_type = self._payload_stats.unknown_type
        self.stats.bad_length = self._payload_stats.bad_length
        self.stats.naks = self._payload_stats.naks
        self._push_samples(batch.samples)
        for u in batch.uds:
            self.stats.uds += 1
            if not self._conn.put(u.data):
                self.stats.unsolicited += 1


def _pollable_fd(ser: Any) -> int | None:
    """The non-blocking descriptor of a device path or socket:// port, else None.

    pyserial opens device paths O_NONBLOCK and socket:// sockets non-blocking,
    and reading their fd directly is what its own read() does; rfc2217:// and
    the other URL handlers keep their own buffers, so they are read through pyserial.
    """
    from serial import serialposix
    from serial.urlhandler import protocol_socket

    if isinstance(ser, serialposix.Serial | protocol_socket.Serial):
        try:
            fd = ser.fileno()
        except Exception:  # noqa: BLE001 - a closed or odd port: use the thread
            return None
        return fd if isinstance(fd, int) and fd >= 0 else None
    return None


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
    exchanges: threading.BoundedSemaphore = field(
        default_factory=lambda: threading.BoundedSemaphore(CAN_EXCHANGES_PER_BUS)
    )


#: receive buffer asked for a udp_multicast bus socket (the kernel caps it at rmem_max)
UDP_RCVBUF = 4 << 20


def _widen_receive_buffer(bus: Any) -> None:
    """Give a udp_multicast bus socket room for a GIL pause's worth of frames.

    Every CAN frame is one datagram costing ~1 KiB of socket buffer, so the
    default 208 KiB holds ~200 frames: 30 ms of four boards' samples at the
    simulated speeds. When the Notifier thread waits that long for the GIL the
    kernel drops the rest, silently (they show up as lost samples). Real CAN
    interfaces queue in the driver; only this cross-process bus needs it.
    """
    import socket

    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if not isinstance(sock, socket.socket):
        return
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, UDP_RCVBUF)
            return
        except OSError:  # SO_RCVBUFFORCE needs CAP_NET_ADMIN; SO_RCVBUF is capped, not refused
            continue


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
                if link.interface == "udp_multicast":
                    _widen_receive_buffer(bus)
                entry = _BusEntry(bus=bus, notifier=None)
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
    """The one notifier listener of a bus: routes sample frames to their node."""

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


def _filtered_stack_class() -> Any:
    import isotp

    class _NodeStack(isotp.NotifierBasedCanStack):  # type: ignore[misc]
        """An ISO-TP stack that drops every frame but its node's response id at once.

        Every stack on a bus hears every frame of every node (the notifier has
        one listener per stack); without this each sample frame would be queued
        into and woken up in every node's stack threads.
        """

        _rxid: int = 0

        def _on_message_received(self, msg: Any) -> None:
            if msg.arbitration_id != self._rxid or msg.is_extended_id:
                return
            super()._on_message_received(msg)

    return _NodeStack


class _GatedConnection(udsoncan.connections.BaseConnection):
    """Holds one of the bus's exchange slots from a request until its response."""

    board_link: BoardLink | None = None

    def __init__(self, inner: Any, gate: threading.BoundedSemaphore, name: str) -> None:
        super().__init__(name)
        self.inner = inner
        self.gate = gate
        self._held = False

    def _release(self) -> None:
        if self._held:
            self._held = False
            self.gate.release()

    def open(self) -> _GatedConnection:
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
            self.gate.acquire(timeout=10.0)
            self._held = True
        self.inner.specific_send(payload, timeout)

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        try:
            frame: bytes | None = self.inner.specific_wait_frame(timeout)
        except Exception:
            self._release()
            raise
        # a response-pending (7F xx 78) keeps the slot: the real answer follows
        if not (frame and len(frame) == 3 and frame[0] == 0x7F and frame[2] == 0x78):
            self._release()
        return frame


class CanLink(BoardLink):
    """A board at a node id on a shared bus: ISO-TP for services, periodic sample frames."""

    transport = "can"

    def __init__(
        self,
        hub: CanBusHub,
        interface: str,
        channel: str,
        node_id: int,
        port: int = 0,
        bus_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.hub = hub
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

    def open(self) -> None:
        import isotp

        self._entry = self.hub.attach(self)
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
        stack_cls = _filtered_stack_class()
        stack_cls._rxid = self.ids.response
        self._stack = stack_cls(
            self._entry.bus,
            self._entry.notifier,
            address=address,
            params=params,
            error_handler=self._isotp_error,
        )
        inner = udsoncan.connections.PythonIsoTpConnection(self._stack, name=self.name)
        self._conn = _GatedConnection(inner, self._entry.exchanges, self.name)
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


def wait_until(predicate: Callable[[], bool], timeout: float, step: float = 0.01) -> bool:
    """Poll with a deadline; the only sleeping loop the engine uses."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()
