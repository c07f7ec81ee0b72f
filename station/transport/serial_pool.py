"""One reader thread for every serial port that has a file descriptor.

A thread per port costs little at a calibration's sample rates, but at full
line rate 64 threads each wake hundreds of times a second for a few hundred
bytes, and the GIL hand-overs, not the data, take the CPU: 0.64–1.24 cores in
bench/BENCHMARKS.md part 1, at the edge of the one core Python has. One
``selectors`` loop over every port's fd, reading whatever is there and then
pausing ``BATCH_S`` so that reads are large, needs ~0.4 cores for the same
bytes. Ports without a descriptor (``rfc2217://`` runs its own thread and
queue, ``loop://``) keep a thread of their own in :class:`~station.transport.serial.SerialLink`.

Callbacks run on the pool's thread, one port at a time; :meth:`remove` returns
only once the loop has let go of the fd, so a closed port's number, reused by
the next ``open``, never receives the old port's bytes.
"""

from __future__ import annotations

import logging
import os
import selectors
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)

OnData = Callable[[bytes], None]
OnLost = Callable[[str], None]


@dataclass
class _Port:
    on_data: OnData
    on_lost: OnLost


class SerialReaderPool:
    """Reads many non-blocking fds from one thread; started on the first port."""

    #: pause after a round that read something, so the next round's reads are larger
    BATCH_S = 0.01
    #: the longest ``remove`` waits for the loop to let go of an fd
    REMOVE_TIMEOUT_S = 2.0

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ops: list[tuple[str, int, _Port | None, threading.Event]] = []
        self._ports: dict[int, _Port] = {}
        self._sel: selectors.BaseSelector | None = None
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._kick = threading.Event()

    def add(self, fd: int, on_data: OnData, on_lost: OnLost) -> None:
        """Watch ``fd`` (already non-blocking) until :meth:`remove` or until it fails."""
        self._submit("add", fd, _Port(on_data, on_lost))

    def kick(self) -> None:
        """End the batching pause now: a request was sent and its answer is awaited, and a
        request-answer exchange must not wait out ``BATCH_S`` (a segmented v1.1 transfer is
        dozens of them)."""
        self._kick.set()

    def remove(self, fd: int) -> None:
        """Stop watching ``fd``; after this returns no callback for it runs again."""
        if threading.current_thread() is self._thread:
            self._drop(fd)  # from a callback: the loop is here, not in select()
            return
        self._submit("remove", fd, None)

    def _submit(self, op: str, fd: int, port: _Port | None) -> None:
        done = threading.Event()
        with self._lock:
            self._start_locked()
            self._ops.append((op, fd, port, done))
        self._wake()
        if not done.wait(self.REMOVE_TIMEOUT_S):
            log.warning("serial reader pool did not %s fd %d in time", op, fd)

    def _start_locked(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._loop, name="serial readers", daemon=True)
        self._thread.start()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"\0")
        except (BlockingIOError, OSError):
            pass  # the pipe is full: the loop is already due to wake

    def _apply_ops(self) -> None:
        with self._lock:
            ops, self._ops = self._ops, []
        for op, fd, port, done in ops:
            try:
                if op == "add" and port is not None:
                    self._drop(fd)
                    assert self._sel is not None
                    self._sel.register(fd, selectors.EVENT_READ, None)
                    self._ports[fd] = port
                else:
                    self._drop(fd)
            except (OSError, ValueError) as exc:  # a bad or already closed fd
                if port is not None:
                    port.on_lost(f"cannot watch the port: {exc}")
            finally:
                done.set()

    def _drop(self, fd: int) -> None:
        if self._ports.pop(fd, None) is not None and self._sel is not None:
            try:
                self._sel.unregister(fd)
            except (KeyError, ValueError, OSError):
                pass

    def _loop(self) -> None:
        while True:
            try:
                read_any = self._round()
            except Exception:  # noqa: BLE001 - the thread serves every port: it must not die
                log.exception("serial reader pool")
                read_any = False
                time.sleep(0.05)
            if read_any:
                # let the bytes pile up a little: fewer, larger reads (the point of the pool),
                # unless a request went out and its answer is awaited (kick)
                self._kick.wait(self.BATCH_S)
            self._kick.clear()

    def _round(self) -> bool:
        """Apply pending adds and removes, wait for bytes, hand them over; True if any came."""
        sel = self._sel
        assert sel is not None
        self._apply_ops()
        read_any = False
        for key, _ in sel.select(0.5):
            fd = key.fd
            if fd == self._wake_r:
                try:
                    while os.read(fd, 4096):
                        pass
                except BlockingIOError:
                    pass
                continue
            port = self._ports.get(fd)
            if port is None:
                continue
            try:
                data = os.read(fd, 1 << 16)
            except BlockingIOError:
                continue
            except OSError as exc:  # EIO: the pty's other side has gone; a USB adapter unplugged
                self._drop(fd)
                port.on_lost(str(exc))
                continue
            if not data:
                self._drop(fd)
                port.on_lost("end of file (device disconnected)")
                continue
            read_any = True
            try:
                port.on_data(data)
            except Exception:  # noqa: BLE001 - one port's bug must not stop the others
                log.exception("serial reader callback for fd %d", fd)
        return read_any


_POOL = SerialReaderPool()


def pool() -> SerialReaderPool:
    """The process's pool: every SerialLink with an fd shares it."""
    return _POOL
