"""A simulated board behind a pseudo-terminal, as the station sees a USB-UART adapter.

The board owns the pty master; the station opens the slave path with pyserial
exactly as it would open ``/dev/ttyUSB0``. The slave side is put in raw mode
at once (before the station can open it, or the line discipline would echo
and mangle bytes) and the board keeps its own slave fd open for the life of
the "adapter", so the pty survives the station closing and reopening the port,
and a write never fails with EIO just because nobody has the port open.

A stable symlink per board (``<rundir>/serial0 -> /dev/pts/N``) plays the
part of ``/dev/serial/by-id/...``: an ``unplug`` fault closes the pty (the
station's reads fail as on a real unplug), removes the link, and later makes
a new pty and points the link at it, so a station that reconnects by the
stable name finds the board again, on a new ``/dev/pts`` number.

The pty carries what a UART at ``baud`` would, in both directions (8N1: 10 bits
a byte, :class:`~mocks.wire.Wire`): bytes the board sends wait in its transmit
buffer and reach the pty only once the wire has had time to carry them; bytes
the station writes reach the board's frame decoder the same way, so a request is
handled when its last byte would have arrived. The transmit buffer holds
``tx_buffer`` bytes: a sample that does not fit is dropped whole and the next
one that fits carries OVERRUN, with the seq jump, as a board with a full UART
FIFO does. That happens when the station asks a rate the wire cannot carry, or
stops reading (the pty and then the adapter's buffer fill, and the wire waits). Service responses go through
the same buffer and the same wire, behind the samples already in it, so an NVM
transaction takes its wire time; they are never dropped.
"""

from __future__ import annotations

import contextlib
import errno
import heapq
import itertools
import os
import selectors
import tty
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from firmware_protocol.errors import MessageError
from firmware_protocol.framing import Frame
from firmware_protocol.messages import PayloadType, UdsPayload, decode_payload

from .core import LinkedBoard
from .errors import FleetError
from .faults import FaultConfig, LinkFaults
from .wire import UART_BITS_PER_BYTE, UART_SAMPLE_BYTES, Overrun, Wire

__all__ = [
    "DEFAULT_ADAPTER_LIMIT",
    "DEFAULT_BAUD",
    "DEFAULT_OUT_LIMIT",
    "FAULT_WINDOW_S",
    "SerialBoardLink",
    "SerialLinkStats",
    "frame_sample_rows",
]

#: The fleet's default UART rate. SPEC §1's default is 115,200 baud, which at the
#: fleet's default x120 carries 3 Hz of board time per board (11,520 bytes/s / 26 bytes /
#: 120); 921,600 baud, the usual top rate of USB-UART bridges (FTDI, CP210x, CH340),
#: carries 29 Hz, room for the station's 5 Hz with its service traffic.
DEFAULT_BAUD = 921_600
#: Bytes the board's UART transmit buffer holds; a sample that does not fit is dropped.
DEFAULT_OUT_LIMIT = 4 * 1024
#: Bytes the USB-UART bridge and its host driver hold when the host reads late.
DEFAULT_ADAPTER_LIMIT = 32 * 1024
#: Real seconds after the link starts within which the random fault points (unplug) fall.
FAULT_WINDOW_S = (2.0, 60.0)
_READ_CHUNK = 4096
#: Host bytes read ahead of the wire before the board stops reading the pty.
_IN_LIMIT = 4096


@dataclass
class SerialLinkStats:
    """What the link did, as a test would count it on the wire."""

    bytes_in: int = 0  # read from the pty (the wire delivers them to the decoder in time)
    bytes_out: int = 0  # written to the pty
    frames_in: int = 0
    frame_errors_in: int = 0
    payload_errors_in: int = 0
    host_samples_in: int = 0  # SAMPLE payloads from the host: not a host's business, ignored
    requests: int = 0
    responses: int = 0
    samples_sent: int = 0
    samples_dropped: int = 0  # lost to a full transmit buffer (OVERRUN) or while unplugged
    unplugs: int = 0
    replugs: int = 0


def _crc16(data: bytes, crc: int) -> int:
    """CRC-16/CCITT-FALSE register after ``data`` (bitwise; only to build the tables)."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


_SAMPLE_TYPE = int(PayloadType.SAMPLE)
_BODY = 21  # the sample's bytes after the type byte


def _crc_tables() -> tuple[int, npt.NDArray[np.uint16]]:
    """A CRC without reflection or final xor is linear over GF(2): the CRC of a payload of
    fixed length is the CRC of its fixed part (the type byte, from 0xFFFF, then zeros)
    xor, for each position, the contribution of the byte there (from 0, alone)."""
    base = _crc16(bytes([_SAMPLE_TYPE]) + bytes(_BODY), 0xFFFF)
    table = np.zeros((_BODY, 256), dtype=np.uint16)
    for p in range(_BODY):
        for v in range(256):
            table[p, v] = _crc16(bytes(p) + bytes([v]) + bytes(_BODY - p - 1), 0)
    return base, table


_CRC_BASE, _CRC_POS = _crc_tables()


def frame_sample_rows(rows: npt.NDArray[np.void]) -> npt.NDArray[np.uint8]:
    """Every ``SAMPLE_DTYPE`` row framed for the UART (SPEC §1, §3): (n, 26) bytes.

    The same bytes as ``encode_frame(sample_payload(s))`` for each sample, computed for
    all rows at once: the CRC-16 from per-position tables (:func:`_crc_tables`), COBS
    in closed form, which a 24-byte body allows (no run reaches 254 bytes): the code
    byte is the distance to the first zero, each zero becomes the distance to the next.
    """
    n = rows.shape[0]
    body = np.empty((n, 24), dtype=np.uint8)
    body[:, 0] = _SAMPLE_TYPE
    body[:, 1:22] = np.ascontiguousarray(rows).view(np.uint8).reshape(n, _BODY)
    crc = np.bitwise_xor.reduce(_CRC_POS[np.arange(_BODY), body[:, 1:22]], axis=1) ^ _CRC_BASE
    body[:, 22] = crc >> 8
    body[:, 23] = crc & 0xFF
    zero = body == 0
    pos = np.where(zero, np.arange(24), 24)
    nxt = np.empty((n, 25), dtype=np.int64)
    nxt[:, 24] = 24
    nxt[:, :24] = np.minimum.accumulate(pos[:, ::-1], axis=1)[:, ::-1]
    out = np.empty((n, UART_SAMPLE_BYTES), dtype=np.uint8)
    out[:, 0] = nxt[:, 0] + 1
    out[:, 1:25] = np.where(zero, nxt[:, 1:25] - np.arange(24), body)
    out[:, 25] = 0
    return out


class SerialBoardLink:
    """One board's UART: a pty pair, the wire in both directions, a frame decoder.

    Driven by one I/O thread (the fleet's): :meth:`on_readable` and
    :meth:`on_writable` from its selector, :meth:`service` whenever
    :meth:`next_due` says or the fleet ticks, and the fleet's sample step
    (:meth:`accept_samples`, then :meth:`send_sample_frames`).
    """

    def __init__(
        self,
        name: str,
        firmware: LinkedBoard,
        link_path: str | Path,
        faults: FaultConfig | None = None,
        rng: np.random.Generator | None = None,
        *,
        selector: selectors.BaseSelector | None = None,
        baud: int = DEFAULT_BAUD,
        out_limit: int = DEFAULT_OUT_LIMIT,
        adapter_limit: int = DEFAULT_ADAPTER_LIMIT,
        fault_window_s: tuple[float, float] = FAULT_WINDOW_S,
    ) -> None:
        if baud <= 0:
            raise FleetError(f"{name}: baud must be > 0, got {baud}")
        self.name = name
        self.firmware = firmware
        self.link_path = Path(link_path)
        self.faults = faults if faults is not None else FaultConfig()
        self._rng = rng if rng is not None else np.random.default_rng()
        self.link_faults = LinkFaults(self.faults, self._rng)
        self._selector = selector
        self.baud = int(baud)
        self.out_limit = int(out_limit)
        self.fault_window_s = fault_window_s
        self.stats = SerialLinkStats()
        self.decoder = firmware.frame_decoder()
        self.tx_wire = Wire(baud / UART_BITS_PER_BYTE)
        """Board -> host: what has gone over the wire (bytes)."""
        self.rx_wire = Wire(baud / UART_BITS_PER_BYTE)
        """Host -> board: what has come over the wire (bytes)."""
        self.overrun = Overrun()
        """Dropped samples, and the OVERRUN the next one sent carries."""
        self._master: int | None = None
        self._slave: int | None = None
        self._pty_path: str | None = None
        self._registered: int = 0
        self._pty_full = False
        self._out = bytearray()
        self._out_base = 0  # bytes carried by the wire before _out[0]
        self._adapter = bytearray()  # carried, not yet taken by the pty
        self.adapter_limit = int(adapter_limit)
        self._resp_ends: deque[int] = deque()  # where queued responses end (absolute)
        self._in = bytearray()
        self._due: list[tuple[float, int, bytes]] = []
        self._order = itertools.count()
        self._unplug_at: list[float] = []
        self._replug_at: float | None = None
        self._started = False

    # -- lifecycle -------------------------------------------------------------

    @property
    def pty_path(self) -> str | None:
        """The current ``/dev/pts/N`` (None while unplugged)."""
        return self._pty_path

    @property
    def fd(self) -> int | None:
        return self._master

    @property
    def plugged(self) -> bool:
        return self._master is not None

    @property
    def tx_queued(self) -> int:
        """Bytes in the transmit buffer, not yet on the wire."""
        return len(self._out)

    @property
    def adapter_buffered(self) -> int:
        """Bytes the wire carried that the pty has not taken yet."""
        return len(self._adapter)

    def start(self, now: float) -> None:
        """Create the pty and the stable link; schedule the unplug faults."""
        if self._started:
            return
        self._started = True
        lo, hi = self.fault_window_s
        self._unplug_at = sorted(
            now + float(x) for x in self._rng.uniform(lo, hi, int(self.faults.unplug))
        )
        self._plug()

    def close(self) -> None:
        """Tear the pty down and remove the link (end of the fleet)."""
        self._unplug_io()
        with contextlib.suppress(FileNotFoundError):
            self.link_path.unlink()
        self._started = False

    def _plug(self) -> None:
        try:
            master, slave = os.openpty()
        except OSError as exc:
            raise FleetError(f"{self.name}: cannot open a pty: {exc}") from exc
        try:
            tty.setraw(slave)
            os.set_blocking(master, False)
            path = os.ttyname(slave)
        except OSError as exc:
            os.close(master)
            os.close(slave)
            raise FleetError(f"{self.name}: cannot configure the pty: {exc}") from exc
        self._master, self._slave, self._pty_path = master, slave, path
        self.decoder.reset()
        self._clear_buffers()
        self._relink(path)
        self._update_interest()

    def _clear_buffers(self) -> None:
        self._out_base += len(self._out)
        self._out.clear()
        self._adapter.clear()
        self._resp_ends.clear()
        self._in.clear()
        self._pty_full = False

    def _relink(self, target: str) -> None:
        """Point the stable name at ``target`` atomically (no moment without a link)."""
        tmp = self.link_path.with_name(f".{self.link_path.name}.{os.getpid()}.tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        self.link_path.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(target, tmp)
        os.replace(tmp, self.link_path)

    def _unplug_io(self) -> None:
        if self._master is not None:
            if self._selector is not None and self._registered:
                with contextlib.suppress(KeyError, ValueError):
                    self._selector.unregister(self._master)
            self._registered = 0
            os.close(self._master)
        if self._slave is not None:
            os.close(self._slave)
        self._master = self._slave = None
        self._pty_path = None
        self._clear_buffers()
        self._due.clear()

    def unplug(self, now: float, duration_s: float | None = None) -> None:
        """Pull the cable: the pty goes away and the stable name disappears."""
        if self._master is None:
            return
        self._unplug_io()
        with contextlib.suppress(FileNotFoundError):
            self.link_path.unlink()
        self.stats.unplugs += 1
        self._replug_at = now + (self.faults.unplug_s if duration_s is None else duration_s)

    def set_faults(self, config: FaultConfig) -> None:
        """Change the link faults at run time (the board's own faults live in the firmware)."""
        self.faults = config
        self.link_faults = LinkFaults(config, self._rng)

    def replug(self) -> None:
        if self._master is not None:
            return
        self._replug_at = None
        self._plug()
        self.stats.replugs += 1

    # -- selector --------------------------------------------------------------

    def _update_interest(self) -> None:
        sel, fd = self._selector, self._master
        if sel is None or fd is None:
            return
        want = ((selectors.EVENT_READ if len(self._in) < _IN_LIMIT else 0)
                | (selectors.EVENT_WRITE if self._pty_full else 0))
        if want == self._registered:
            return
        if not want:
            sel.unregister(fd)
        elif self._registered:
            sel.modify(fd, want, self)
        else:
            sel.register(fd, want, self)
        self._registered = want

    def on_readable(self, now: float, sim_t: float) -> None:
        """Bytes from the host: onto the wire towards the board's decoder."""
        fd = self._master
        if fd is None:
            return
        try:
            data = os.read(fd, _READ_CHUNK)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EBADF):
                return
            raise
        if not data:
            return
        self.stats.bytes_in += len(data)
        if not self._in:
            self.rx_wire.ready(now)
        self._in += data
        self.service(now, sim_t)

    def on_writable(self, now: float) -> None:
        """The pty had been full and has room again."""
        self._pty_full = False
        self._flush(now)
        self._update_interest()

    # -- timer -----------------------------------------------------------------

    def service(self, now: float, sim_t: float) -> None:
        """Everything due by ``now``: faults, arrived requests, due responses, the wire."""
        if self._unplug_at and now >= self._unplug_at[0] and self._master is not None:
            self._unplug_at.pop(0)
            self.unplug(now)
        if self._replug_at is not None and now >= self._replug_at:
            self.replug()
        if self._master is None:
            return
        if self._in:
            self._deliver(now, sim_t)
        self._send_due(now)
        self._flush(now)

    def next_due(self) -> float | None:
        """Real time the link next needs :meth:`service`: a response or request that is due,
        or the moment the wire has carried a whole request or response."""
        due = self._due[0][0] if self._due else None
        if self._in:
            end = self._in.find(0)
            if end >= 0:
                t = self.rx_wire.done_at(end + 1)
                due = t if due is None else min(due, t)
        if self._resp_ends:
            t = self.tx_wire.done_at(self._resp_ends[0] - self._out_base)
            due = t if due is None else min(due, t)
        return due

    def _deliver(self, now: float, sim_t: float) -> None:
        """Hand the decoder the host bytes the wire has carried by ``now``."""
        n = min(len(self._in), self.rx_wire.available(now))
        if n <= 0:
            return
        data = bytes(self._in[:n])
        del self._in[:n]
        self.rx_wire.carry(n)
        if self.faults.link_active:
            data = self.link_faults.incoming(data)
        for event in self.decoder.feed(data):
            if not isinstance(event, Frame):
                self.stats.frame_errors_in += 1
                self._nak(event.kind, now)
                continue
            self.stats.frames_in += 1
            try:
                msg = decode_payload(event.payload)
            except MessageError:
                self.stats.payload_errors_in += 1
                self._nak("payload", now)
                continue
            if isinstance(msg, UdsPayload):
                self.stats.requests += 1
                for delay, resp in self.firmware.handle_request(msg.data, now, sim_t=sim_t):
                    heapq.heappush(self._due, (now + delay, next(self._order), resp))
            else:
                self.stats.host_samples_in += 1
        self._update_interest()

    def _nak(self, kind: str, now: float) -> None:
        """SPEC §1 rule 7 (v1.1): tell the host a frame was dropped, so it resends at once."""
        nak = self.firmware.link_nak(kind)
        if nak is not None:
            self._emit(nak, now)

    # -- output ----------------------------------------------------------------

    def _emit(self, frame: bytes, now: float, frame_boundary: bool = True) -> None:
        if self.faults.link_active:
            frame = self.link_faults.outgoing(frame, frame_boundary)
        if not self._out:
            self.tx_wire.ready(now)
        self._out += frame

    def _send_due(self, now: float) -> None:
        due = self._due
        while due and due[0][0] <= now:
            _, _, resp = heapq.heappop(due)
            self._emit(self.firmware.uds_frame(resp), now)
            self._resp_ends.append(self._out_base + len(self._out))
            self.stats.responses += 1

    def accept_samples(self, rows: npt.NDArray[np.void], now: float,
                       due: float | None = None) -> int:
        """How many of these due samples (a prefix) the transmit buffer takes.

        The rest are dropped and counted; the first sample taken after a drop gets
        OVERRUN here, before it is framed. While unplugged the board streams into
        nothing: every sample is lost, and the host sees only the seq gap.

        ``due`` is the real time the fleet should have made them (its tick's schedule):
        when the fleet itself ran late, an idle wire could have carried them from then,
        so its lateness shows as samples arriving late, not as samples lost.
        """
        n = rows.shape[0]
        if self._master is None:
            self.stats.samples_dropped += n
            return 0
        if not self._out:
            self.tx_wire.ready(now if due is None else min(now, due))
        # what the wire carries by now leaves the buffer at the next flush: not in the way
        moves = min(self.tx_wire.available(now), self.adapter_limit - len(self._adapter))
        queued = len(self._out) - max(0, moves)
        keep = min(n, max(0, self.out_limit - queued) // UART_SAMPLE_BYTES)
        self.stats.samples_dropped += self.overrun.take(rows, keep)
        return keep

    def send_sample_frames(self, frames: npt.NDArray[np.uint8], now: float,
                           due: float | None = None) -> None:
        """Queue the framed samples :meth:`accept_samples` took (:meth:`service` writes)."""
        k = frames.shape[0]
        if not k:
            return
        if not self._out:
            self.tx_wire.ready(now if due is None else min(now, due))
        if self.faults.link_active:
            for frame in frames:
                self._emit(frame.tobytes(), now)
        else:
            self._out += frames.tobytes()
        self.stats.samples_sent += k

    def _flush(self, now: float) -> None:
        """Carry over the wire what it can by ``now``, then hand the pty what it takes.

        Bytes the wire has carried wait in the adapter (``adapter_limit`` bytes: the
        USB-UART bridge and its host driver) while the pty is full; only a full adapter
        makes the wire wait. So a host that stops reading backs the board up (its
        samples drop, with OVERRUN), while a burst the pty cannot take at once (after
        the fleet itself was late) is only delayed.
        """
        fd = self._master
        if fd is None:
            return
        room = self.adapter_limit - len(self._adapter)
        n = min(len(self._out), self.tx_wire.available(now), room)
        if n > 0:
            self._adapter += self._out[:n]
            del self._out[:n]
            self.tx_wire.carry(n)
            self._out_base += n
            while self._resp_ends and self._resp_ends[0] <= self._out_base:
                self._resp_ends.popleft()
        elif self._out and room <= 0:
            self.tx_wire.stall(now)  # the adapter is full: the wire waits, no credit builds
        if not self._adapter or self._pty_full:
            return
        try:
            w = os.write(fd, self._adapter)
        except (BlockingIOError, InterruptedError):
            w = 0
        except OSError as exc:
            if exc.errno not in (errno.EIO, errno.EAGAIN):
                raise
            w = 0
        if w > 0:
            self.stats.bytes_out += w
            del self._adapter[:w]
        if self._adapter:
            self._pty_full = True
            self._update_interest()
