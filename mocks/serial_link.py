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

Writes never block: bytes go into a bounded outbound buffer that the I/O loop
drains when the master is writable. A host that stops reading fills the pty
(about 16 KB on Linux) and then the buffer; further samples are dropped and
the next one that fits carries OVERRUN, as a board with a full UART FIFO
would do. Service responses are never dropped: they are small and the host is
waiting for them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import heapq
import itertools
import os
import selectors
import tty
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_protocol.errors import MessageError
from firmware_protocol.framing import Frame, FrameDecoder, encode_frame
from firmware_protocol.messages import (
    RawSample,
    Status,
    UdsPayload,
    decode_payload,
    sample_payload,
)

from .errors import FleetError
from .faults import FaultConfig, LinkFaults
from .firmware import BoardFirmware

__all__ = ["DEFAULT_OUT_LIMIT", "FAULT_WINDOW_S", "SerialBoardLink", "SerialLinkStats"]

#: Bytes the board buffers beyond what the pty holds before it drops samples.
DEFAULT_OUT_LIMIT = 16 * 1024
#: Real seconds after the link starts within which the random fault points (unplug) fall.
FAULT_WINDOW_S = (2.0, 60.0)
_READ_CHUNK = 4096
_OVERRUN = int(Status.OVERRUN)


@dataclass
class SerialLinkStats:
    """What the link did, as a test would count it on the wire."""

    bytes_in: int = 0
    bytes_out: int = 0
    frames_in: int = 0
    frame_errors_in: int = 0
    payload_errors_in: int = 0
    host_samples_in: int = 0  # SAMPLE payloads from the host: not a host's business, ignored
    requests: int = 0
    responses: int = 0
    samples_sent: int = 0
    samples_dropped: int = 0  # lost to a full outbound buffer (OVERRUN) or while unplugged
    unplugs: int = 0
    replugs: int = 0


class SerialBoardLink:
    """One board's UART: a pty pair, a frame decoder and the outbound buffer.

    Driven by one I/O thread (the fleet's): :meth:`on_readable`,
    :meth:`on_writable` from its selector, :meth:`tick` from its timer.
    """

    def __init__(
        self,
        name: str,
        firmware: BoardFirmware,
        link_path: str | Path,
        faults: FaultConfig | None = None,
        rng: np.random.Generator | None = None,
        *,
        selector: selectors.BaseSelector | None = None,
        out_limit: int = DEFAULT_OUT_LIMIT,
        fault_window_s: tuple[float, float] = FAULT_WINDOW_S,
    ) -> None:
        self.name = name
        self.firmware = firmware
        self.link_path = Path(link_path)
        self.faults = faults if faults is not None else FaultConfig()
        self._rng = rng if rng is not None else np.random.default_rng()
        self.link_faults = LinkFaults(self.faults, self._rng)
        self._selector = selector
        self.out_limit = int(out_limit)
        self.fault_window_s = fault_window_s
        self.stats = SerialLinkStats()
        self.decoder = FrameDecoder()
        self._master: int | None = None
        self._slave: int | None = None
        self._pty_path: str | None = None
        self._registered: int = 0
        self._out = bytearray()
        self._drop_pending = False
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
        self._out.clear()
        self._relink(path)
        self._update_interest()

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
        self._out.clear()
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
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if self._out else 0)
        if want == self._registered:
            return
        if self._registered:
            sel.modify(fd, want, self)
        else:
            sel.register(fd, want, self)
        self._registered = want

    def on_readable(self, now: float, sim_t: float) -> None:
        """Bytes from the host: decode frames, hand requests to the firmware."""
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
        if self.faults.link_active:
            data = self.link_faults.incoming(data)
        for event in self.decoder.feed(data):
            if not isinstance(event, Frame):
                self.stats.frame_errors_in += 1
                self._nak(event.kind)
                continue
            self.stats.frames_in += 1
            try:
                msg = decode_payload(event.payload)
            except MessageError:
                self.stats.payload_errors_in += 1
                self._nak("payload")
                continue
            if isinstance(msg, UdsPayload):
                self.stats.requests += 1
                for delay, resp in self.firmware.handle_request(msg.data, now, sim_t=sim_t):
                    heapq.heappush(self._due, (now + delay, next(self._order), resp))
            else:
                self.stats.host_samples_in += 1
        self._send_due(now)
        self._flush()

    def _nak(self, kind: str) -> None:
        """SPEC §1 rule 7 (v1.1): tell the host a frame was dropped, so it resends at once."""
        nak = self.firmware.link_nak(kind)
        if nak is not None:
            self._emit(nak)

    def on_writable(self) -> None:
        self._flush()

    # -- timer -----------------------------------------------------------------

    def tick(self, now: float, sim_t: float) -> None:
        """Advance the board to ``sim_t``: faults, due responses, due samples."""
        if self._unplug_at and now >= self._unplug_at[0] and self._master is not None:
            self._unplug_at.pop(0)
            self.unplug(now)
        if self._replug_at is not None and now >= self._replug_at:
            self.replug()
        samples = self.firmware.stream(sim_t, now)
        if self._master is None:
            # The board keeps running with nobody on the other end of its UART.
            self.stats.samples_dropped += len(samples)
            return
        self._send_due(now)
        self._queue_samples(samples)
        self._flush()

    def next_due(self) -> float | None:
        """Real time of the next scheduled response, for the loop's select timeout."""
        return self._due[0][0] if self._due else None

    # -- output ----------------------------------------------------------------

    def _emit(self, frame: bytes) -> None:
        if self.faults.link_active:
            frame = self.link_faults.outgoing(frame)
        self._out += frame

    def _send_due(self, now: float) -> None:
        due = self._due
        while due and due[0][0] <= now:
            _, _, resp = heapq.heappop(due)
            self._emit(self.firmware.uds_frame(resp))
            self.stats.responses += 1

    def _queue_samples(self, samples: list[RawSample]) -> None:
        limit = self.out_limit
        for s in samples:
            if self._drop_pending:
                s = dataclasses.replace(s, status=s.status | _OVERRUN)
            frame = encode_frame(sample_payload(s))
            if len(self._out) + len(frame) > limit:
                self.stats.samples_dropped += 1
                self._drop_pending = True
                continue
            self._drop_pending = False
            self._emit(frame)
            self.stats.samples_sent += 1

    def _flush(self) -> None:
        fd = self._master
        if fd is None:
            return
        while self._out:
            try:
                n = os.write(fd, self._out)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EAGAIN):
                    break
                raise
            if n <= 0:
                break
            self.stats.bytes_out += n
            del self._out[:n]
        self._update_interest()
