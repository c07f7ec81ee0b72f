"""CAN boards driven by udsoncan over can-isotp, and their sample frames reassembled.

In-process tests use python-can's ``virtual`` interface with a channel name of
their own; one test runs the fleet as a separate process on ``udp_multicast``
with a port of its own, which is how a station reaches boards across processes.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import isotp
import pytest
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection
from udsoncan.exceptions import NegativeResponseException, TimeoutException
from udsoncan.typing import ClientConfig

from firmware_protocol.messages import CanSampleAssembler, RawSample, Status, can_ids
from firmware_protocol.services import CommitResult, Identity, NvmStatus, VerifyResult
from mocks.chamber import SimClock
from mocks.faults import FaultConfig
from mocks.fleet import Fleet, FleetConfig

from .conftest import read_lines_until

ROOT = Path(__file__).resolve().parents[2]

HOST_ISOTP = {
    "stmin": 0,
    "blocksize": 0,
    "tx_padding": 0xCC,
    "tx_data_length": 8,
    "max_frame_size": 4095,
    "rx_flowcontrol_timeout": 1000,
    "rx_consecutive_frame_timeout": 1000,
}


class CanHost:
    """The station's side of one bus: one notifier, an ISO-TP stack per node, assemblers."""

    def __init__(self, interface: str, channel: str, nodes: list[int],
                 port: int | None = None) -> None:
        kwargs: dict[str, Any] = {"interface": interface, "channel": channel}
        if port is not None:
            kwargs.update(port=port, fd=False)
        self.bus = can.Bus(**kwargs)
        self.lock = threading.Lock()
        self.assemblers = {n: CanSampleAssembler(n) for n in nodes}
        self.samples: dict[int, list[RawSample]] = {n: [] for n in nodes}
        self.notifier = can.Notifier(self.bus, [self._on_frame], timeout=0.05)
        self.stacks: dict[int, isotp.NotifierBasedCanStack] = {}
        for n in nodes:
            ids = can_ids(n)
            address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=ids.request,
                                    rxid=ids.response)
            self.stacks[n] = isotp.NotifierBasedCanStack(self.bus, self.notifier,
                                                         address=address, params=HOST_ISOTP)

    def _on_frame(self, msg: can.Message) -> None:
        for n, asm in self.assemblers.items():
            ids = asm.ids
            if msg.arbitration_id in (ids.sample_a, ids.sample_g, ids.sample_x):
                sample = asm.feed(msg.arbitration_id, bytes(msg.data))
                if sample is not None:
                    with self.lock:
                        self.samples[n].append(sample)

    def client(self, node: int, config: ClientConfig) -> Client:
        c = Client(PythonIsoTpConnection(self.stacks[node]), config=config)
        c.open()
        return c

    def wait_samples(self, node: int, n: int, timeout: float = 5.0) -> list[RawSample]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.samples[node]) >= n:
                    break
            time.sleep(0.01)
        with self.lock:
            return list(self.samples[node])

    def settle(self, node: int, quiet_s: float = 0.2, timeout: float = 5.0) -> list[RawSample]:
        """The samples of ``node`` once none has arrived for ``quiet_s``."""
        deadline = time.monotonic() + timeout
        n, last_change = -1, time.monotonic()
        while time.monotonic() < deadline:
            with self.lock:
                m = len(self.samples[node])
            if m != n:
                n, last_change = m, time.monotonic()
            elif time.monotonic() - last_change >= quiet_s:
                break
            time.sleep(0.01)
        with self.lock:
            return list(self.samples[node])

    def close(self) -> None:
        for s in self.stacks.values():
            if s.started:
                s.stop()
        self.notifier.stop(timeout=1.0)
        self.bus.shutdown()


@pytest.fixture
def channel() -> str:
    return f"imucal-test-{uuid.uuid4().hex[:12]}"


@pytest.fixture
def fleet(channel: str, tmp_path: Path) -> Iterator[Fleet]:
    cfg = FleetConfig(n_serial=0, n_can=2, seed=5, clock=SimClock(manual=True),
                      can_interface="virtual", can_channel=channel, rundir=tmp_path)
    with Fleet(cfg) as f:
        yield f


@pytest.fixture
def host(fleet: Fleet, channel: str) -> Iterator[CanHost]:
    h = CanHost("virtual", channel, [1, 2])
    yield h
    h.close()


@pytest.fixture
def clients(fleet: Fleet, host: CanHost, secret: bytes,
            client_config: Callable[..., ClientConfig]) -> Iterator[Callable[[int], Client]]:
    made: list[Client] = []

    def make(index: int) -> Client:
        info = fleet.boards[index]
        assert info.node_id is not None
        c = host.client(info.node_id, client_config(secret, info.uid))
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def _routine(client: Client, routine: int, data: bytes | None = None) -> bytes:
    """Start a routine; its status record (the bytes after ``71 01 <id>``)."""
    resp = client.start_routine(routine, data=data)
    assert resp is not None and resp.service_data is not None
    record = resp.service_data.routine_status_record
    assert isinstance(record, bytes)
    return record


def _read(client: Client, did: int) -> bytes:
    value = client.read_data_by_identifier_first(did)
    assert isinstance(value, bytes)
    return value


def _advance(fleet: Fleet, seconds: float, step: float = 0.1) -> None:
    t = 0.0
    while t < seconds - 1e-9:
        fleet.clock.advance(step)
        t += step
        time.sleep(0.01)


def test_identity_of_two_nodes_on_one_bus(fleet: Fleet,
                                          clients: Callable[[int], Client]) -> None:
    for index, node in ((0, 1), (1, 2)):
        info = fleet.boards[index]
        assert info.transport == "can" and info.node_id == node
        ident = Identity.decode(_read(clients(index), 0xF180))
        assert ident.uid == info.uid and ident.node_id == node
        assert ident.serial == f"IMU-C000{index + 1}"


def test_wrong_key_refused(fleet: Fleet, clients: Callable[[int], Client]) -> None:
    client = clients(0)
    client.change_session(3)
    client.request_seed(1)
    with pytest.raises(NegativeResponseException) as exc:
        client.send_key(2, bytes(16))
    assert exc.value.response.code == 0x35
    client.unlock_security_access(1)  # the right key still works
    assert fleet.firmware(0).unlocked


def test_full_nvm_transaction_over_isotp(fleet: Fleet, host: CanHost,
                                         clients: Callable[[int], Client],
                                         make_record: Callable[..., bytes]) -> None:
    info = fleet.boards[1]
    assert info.truth is not None and info.node_id == 2
    client = clients(1)
    record = make_record(info.uid, 1, info.truth)
    client.change_session(3)
    client.unlock_security_access(1)
    client.write_data_by_identifier(0xF1B0, record)  # 651 bytes: a multi-frame ISO-TP write
    commit = CommitResult.decode(_routine(client, 0x0201))
    assert commit == CommitResult(slot=0, sequence=1)
    assert _read(client, 0xF1A1) == record
    verify = VerifyResult.decode(_routine(client, 0x0202, b"\x00"))
    assert verify.valid and verify.crc32 == struct.unpack("<I", record[-4:])[0]
    client.ecu_reset(1)
    time.sleep(0.15)
    status = NvmStatus.decode(_read(client, 0xF1A0))
    assert status.active_slot == 0 and status.slot_seq == (1, 0)
    assert _read(client, 0xF1A3) == record
    client.start_routine(0x0200, data=struct.pack("<H", 100))
    _advance(fleet, 0.5)
    samples = host.wait_samples(2, 40)
    assert len(samples) >= 40 and all(s.status & Status.COMPENSATED for s in samples)
    assert host.samples[1] == []  # node 1 was never asked to stream


def test_sample_frames_assemble_in_order(fleet: Fleet, host: CanHost,
                                         clients: Callable[[int], Client]) -> None:
    client = clients(0)
    client.start_routine(0x0200, data=struct.pack("<H", 100))
    _advance(fleet, 3.0)  # 301 samples: seq8 wraps once
    samples = host.wait_samples(1, 301)
    assert len(samples) == 301
    seqs = [s.seq for s in samples]
    assert all(b - a == 1 for a, b in zip(seqs, seqs[1:], strict=False))
    t_us = [s.t_us for s in samples]
    assert all(b - a == 10_000 for a, b in zip(t_us, t_us[1:], strict=False))
    asm = host.assemblers[1].stats
    assert asm.samples == 301 and asm.incomplete == 0
    assert fleet.link(0).stats.frames_sent == 3 * 301  # type: ignore[union-attr]


def test_dropped_frames_are_counted_incomplete(fleet: Fleet, host: CanHost,
                                               clients: Callable[[int], Client]) -> None:
    client = clients(0)
    client.start_routine(0x0200, data=struct.pack("<H", 100))
    fleet.set_faults(0, FaultConfig(drop=0.01))  # ≈ 7.7 % of frames lost
    _advance(fleet, 3.0)
    fleet.set_faults(0, FaultConfig())
    _advance(fleet, 1.0)
    samples = host.settle(1)
    stats = host.assemblers[1].stats
    assert stats.incomplete > 0
    assert fleet.link(0).stats.frames_dropped_out > 0  # type: ignore[union-attr]
    tail = samples[-90:]
    assert all(b.seq - a.seq == 1 for a, b in zip(tail, tail[1:], strict=False))


def test_unplugged_node_is_silent_then_back(fleet: Fleet, host: CanHost,
                                            clients: Callable[[int], Client]) -> None:
    client = clients(0)
    client.set_config("p2_timeout", 0.3)
    fleet.unplug(0, 0.6)
    with pytest.raises(TimeoutException):
        client.tester_present()
    time.sleep(0.6)
    assert Identity.decode(_read(client, 0xF180)).uid == fleet.boards[0].uid


# -- across processes: udp_multicast ---------------------------------------------------------


def _read_lines(proc: subprocess.Popen[str], timeout: float) -> list[str]:
    """Lines up to and including ``ready``; never blocks longer than ``timeout``."""
    lines = read_lines_until(proc, lambda ls: "ready" in ls, timeout)
    if "ready" not in lines:
        raise AssertionError(f"fleet did not print ready within {timeout} s: {lines!r}")
    return lines[:lines.index("ready") + 1]


def test_udp_multicast_fleet_in_another_process(free_udp_port: int, secret: bytes,
                                                client_config: Callable[..., ClientConfig],
                                                tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "mocks", "fleet", "--can", "1", "--json",
           "--can-interface", "udp_multicast", "--can-port", str(free_udp_port),
           "--rundir", str(tmp_path), "--seed", "3"]
    env = {k: v for k, v in os.environ.items() if k != "IMUCAL_SECRET"}
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    host: CanHost | None = None
    try:
        lines = _read_lines(proc, timeout=20.0)
        objects = [json.loads(line) for line in lines[:-1]]
        boards = [o for o in objects if "transport" in o]
        assert len(boards) == 1
        assert objects[-1]["sweep_end_s"] == pytest.approx(87.5 * 60)
        b = boards[0]
        assert b["transport"] == "can" and b["interface"] == "udp_multicast"
        assert b["port"] == free_udp_port and b["node_id"] == 1 and b["truth"] is not None
        host = CanHost("udp_multicast", b["channel"], [1], port=free_udp_port)
        uid = bytes.fromhex(b["uid"])
        with Client(PythonIsoTpConnection(host.stacks[1]),
                    config=client_config(secret, uid)) as client:
            ident = Identity.decode(_read(client, 0xF180))
            assert ident.uid == uid and ident.serial == b["serial"]
            client.change_session(3)
            client.unlock_security_access(1)
    finally:
        if host is not None:
            host.close()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
