"""The one reader thread for all serial ports: bytes reach the right port, a vanished
port is reported once, a removed port gets nothing more, one bad callback hurts no other."""

from __future__ import annotations

import os
import threading
import time
import tty
from collections.abc import Callable, Iterator

import pytest

from firmware_protocol.framing import encode_frame
from firmware_protocol.messages import RawSample, sample_payload
from station.transport.serial import SerialLink
from station.transport.serial_pool import SerialReaderPool


class Port:
    """A pty pair: the test writes the master, the pool reads the slave (as the station does)."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.slave, False)
        self.data = bytearray()
        self.lost: list[str] = []
        self.got = threading.Event()

    def on_data(self, b: bytes) -> None:
        self.data += b
        self.got.set()

    def on_lost(self, why: str) -> None:
        self.lost.append(why)
        self.got.set()

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def ports() -> Iterator[Callable[[], Port]]:
    made: list[Port] = []

    def make() -> Port:
        p = Port()
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


def wait_for(pred: Callable[[], bool], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def test_bytes_reach_the_port_they_were_written_to(ports: Callable[[], Port]) -> None:
    pool = SerialReaderPool()
    ps = [ports() for _ in range(8)]
    for p in ps:
        pool.add(p.slave, p.on_data, p.on_lost)
    for k in range(20):
        for i, p in enumerate(ps):
            os.write(p.master, bytes([i]) * (k + 1))
    want = sum(range(1, 21))
    assert wait_for(lambda: all(len(p.data) == want for p in ps))
    for i, p in enumerate(ps):
        assert set(p.data) == {i} and not p.lost


def test_removed_port_gets_no_more_bytes(ports: Callable[[], Port]) -> None:
    pool = SerialReaderPool()
    a, b = ports(), ports()
    pool.add(a.slave, a.on_data, a.on_lost)
    pool.add(b.slave, b.on_data, b.on_lost)
    os.write(a.master, b"one")
    assert wait_for(lambda: bytes(a.data) == b"one")
    pool.remove(a.slave)
    os.write(a.master, b"two")
    os.write(b.master, b"b")
    assert wait_for(lambda: bytes(b.data) == b"b")
    time.sleep(0.05)  # several more rounds of the loop
    assert bytes(a.data) == b"one" and not a.lost


def test_a_vanished_port_is_reported_once_and_the_others_go_on(ports: Callable[[], Port]) -> None:
    pool = SerialReaderPool()
    gone, alive = ports(), ports()
    pool.add(gone.slave, gone.on_data, gone.on_lost)
    pool.add(alive.slave, alive.on_data, alive.on_lost)
    os.close(gone.master)  # the board's side of the pty disappears: EIO on the slave
    assert wait_for(lambda: bool(gone.lost))
    os.write(alive.master, b"still here")
    assert wait_for(lambda: bytes(alive.data) == b"still here")
    time.sleep(0.05)
    assert len(gone.lost) == 1 and not alive.lost


def test_a_failing_callback_does_not_stop_the_loop(ports: Callable[[], Port]) -> None:
    pool = SerialReaderPool()
    bad, good = ports(), ports()

    def boom(b: bytes) -> None:
        raise RuntimeError("bug in one port's decoder")

    pool.add(bad.slave, boom, bad.on_lost)
    pool.add(good.slave, good.on_data, good.on_lost)
    os.write(bad.master, b"x")
    os.write(good.master, b"y")
    assert wait_for(lambda: bytes(good.data) == b"y")
    os.write(good.master, b"z")
    assert wait_for(lambda: bytes(good.data) == b"yz")


def test_a_callback_may_remove_its_own_port(ports: Callable[[], Port]) -> None:
    pool = SerialReaderPool()
    p = ports()
    calls: list[bytes] = []

    def once(b: bytes) -> None:
        calls.append(b)
        pool.remove(p.slave)

    pool.add(p.slave, once, p.on_lost)
    os.write(p.master, b"first")
    assert wait_for(lambda: bool(calls))
    os.write(p.master, b"second")
    time.sleep(0.05)
    # one call only (a pty may hand over the first write in pieces: the rest is not read)
    assert len(calls) == 1 and b"first".startswith(calls[0])


def test_adding_a_closed_fd_reports_the_port_lost() -> None:
    pool = SerialReaderPool()
    r, w = os.pipe()
    os.close(r)
    os.close(w)
    lost: list[str] = []
    pool.add(r, lambda b: None, lost.append)
    assert lost and "cannot watch" in lost[0]


def test_a_serial_link_on_a_device_path_uses_the_pool_not_a_thread(ports: Callable[[], Port]) -> None:
    p = ports()
    link = SerialLink(os.ttyname(p.slave))
    link.open()
    try:
        assert link._thread is None and link._fd is not None
        sample = RawSample(7, 123_456, 2500, (1, 2, 3), (4, 5, 1000), 0)
        os.write(p.master, b"\x13\x37garbage\x00" + encode_frame(sample_payload(sample)))
        assert wait_for(lambda: link.stats.frames == 1)
        assert link.stats.frame_errors == 1  # the garbage, up to its delimiter
        block = link.drain()
        assert block.size == 1 and int(block["seq"][0]) == 7 and int(block["t_us"][0]) == 123_456
        os.close(p.master)
        p.master = -1
        assert link.lost.wait(10.0)
    finally:
        link.close()


def test_the_loop_survives_an_unexpected_error(ports: Callable[[], Port]) -> None:
    pool = SerialReaderPool()
    real = pool._round
    calls = {"n": 0}

    def flaky() -> bool:
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("something nobody foresaw")
        return real()

    pool._round = flaky  # type: ignore[method-assign]
    p = ports()
    pool.add(p.slave, p.on_data, p.on_lost)
    for chunk in (b"a", b"b", b"c"):
        os.write(p.master, chunk)
        time.sleep(0.02)
    assert wait_for(lambda: bytes(p.data) == b"abc")
    assert calls["n"] >= 3 and pool._thread is not None and pool._thread.is_alive()
