"""The shell and its core (mocks/board.py, mocks/core.py): the seam is the Protocol.

A link must carry any core: these tests put a core of a few lines (no UDS server, no
NVM) in the shell and drive it through a serial link's pty and a CAN link's frames,
and check by their imports that the links know nothing but the Protocol. BoardSpec is
what every board is built from: what the fleet says of a board (BoardInfo) must be
what its spec says, and a board rebuilt from the spec must be the same board.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import os
import tty
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from firmware_protocol.framing import Frame, FrameDecoder, encode_frame
from firmware_protocol.messages import UdsPayload, decode_payload, uds_payload
from firmware_protocol.nvm import NvmRecord
from firmware_protocol.services import NRC, NvmStatus, Session, negative_response
from mocks.board import Board
from mocks.can_link import CanBoardLink, CanBus
from mocks.core import BlockPlan, BoardCore, BoardSpec, CanUds, FirmwareCounters, LinkedBoard
from mocks.faults import FaultConfig
from mocks.firmware import BoardIdentity, PythonCore, python_board
from mocks.flash import Flash
from mocks.fleet import BoardInfo, Fleet, FleetConfig
from mocks.serial_link import SerialBoardLink

MOCKS = Path(__file__).resolve().parents[2] / "mocks"
UID = bytes(range(1, 13))
SECRET = b"k" * 16
#: The modules a link may not import: every concrete board and core.
CONCRETE = {"board", "firmware", "cboard", "cfirmware", "uds", "session", "stream",
            "nvm_state", "memory_services", "field", "fleet"}


class _NoSamples:
    """A source that is never asked (the echo core does not stream)."""

    truth = None

    def samples(self, t0: float, dt: float, n: int) -> Any:
        raise AssertionError("the echo core streams nothing")


class EchoIsoTp:
    """An ISO-TP server of the echo core's own: single frames only, answered at once."""

    def __init__(self, core: EchoCore, tick: Callable[[float], float]) -> None:
        self.core = core
        self.tick = tick
        self.out: list[tuple[int, bytes]] = []

    def frame(self, arb_id: int, data: bytes, now: float) -> None:
        sim_t = self.tick(now)
        n = data[0] & 0x0F
        for resp in self.core.dispatch(bytes(data[1:1 + n]), now, sim_t):
            self.out.append((0x680 + 5, bytes([len(resp)]) + resp.ljust(7, b"\xcc")))

    def service(self, now: float) -> list[tuple[int, bytes]]:
        out, self.out = self.out, []
        return out

    def busy(self) -> bool:
        return False


class EchoCore:
    """A BoardCore of a few lines: TesterPresent answers, everything else is 0x11."""

    def __init__(self, spec: BoardSpec, counters: FirmwareCounters, *,
                 own_can: bool = False) -> None:
        self.spec = spec
        self.counters = counters
        self.own_can = own_can
        self.seen: list[tuple[bytes, float, float]] = []
        self.armed: list[FaultConfig] = []
        self.resets = 0

    session = Session.DEFAULT
    unlocked = False
    streaming = False
    active_slot: int | None = None
    active_record: NvmRecord | None = None
    staged: bytes | None = None
    max_rate = 100

    def nvm_status(self) -> NvmStatus:
        return NvmStatus(active_slot=None, slot_valid=(False, False), staged=False,
                         slot_seq=(0, 0), write_count=0)

    def arm(self, faults: FaultConfig) -> None:
        self.armed.append(faults)

    def dispatch(self, req: bytes, now: float, sim_t: float) -> list[bytes]:
        self.seen.append((req, now, sim_t))
        if req == b"\x3e\x00":
            return [b"\x7e\x00"]
        return [negative_response(req[0], NRC.SERVICE_NOT_SUPPORTED)]

    def reset(self, now: float, sim_t: float) -> None:
        self.resets += 1

    def frame_decoder(self) -> FrameDecoder:
        return FrameDecoder()

    def uds_frame(self, response: bytes) -> bytes:
        return encode_frame(uds_payload(response)) + b"\x00"

    def nak_frame(self, kind: str) -> bytes | None:
        return None

    def plan(self, sim_t: float, now: float | None, stalled: Callable[[], bool],
             max_backlog: int) -> BlockPlan | None:
        return None

    def form_block(self, plan: BlockPlan, temp: npt.NDArray[np.int64],
                   gyro: npt.NDArray[np.int64], accel: npt.NDArray[np.int64],
                   saturated: npt.NDArray[np.bool_],
                   status: npt.NDArray[np.int64]) -> npt.NDArray[np.void] | None:
        return None

    def attach_can(self, tick: Callable[[float], float]) -> CanUds | None:
        return EchoIsoTp(self, tick) if self.own_can else None


def _spec(**kw: Any) -> BoardSpec:
    return BoardSpec(BoardIdentity(uid=UID, serial="IMU-E0001", node_id=5), SECRET,
                     _NoSamples(), **kw)  # type: ignore[arg-type]


def _imports(path: Path) -> set[str]:
    """The mocks modules a file imports (relative or ``mocks.X``), TYPE_CHECKING too."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level == 1:
                names.add(mod.split(".")[0] if mod else "")
                names.update(a.name for a in node.names if not mod)
            elif mod.startswith("mocks."):
                names.add(mod.split(".")[1])
        elif isinstance(node, ast.Import):
            names.update(a.name.split(".")[1] for a in node.names if a.name.startswith("mocks."))
    return names


@pytest.mark.parametrize("link", ["serial_link", "can_link", "net_bridge", "wire", "faults"])
def test_the_links_know_the_protocol_only(link: str) -> None:
    names = _imports(MOCKS / f"{link}.py")
    assert not names & CONCRETE, sorted(names & CONCRETE)
    if link in ("serial_link", "can_link"):
        assert "core" in names  # the board they carry is a core.LinkedBoard


def test_the_cores_and_the_shell_have_the_protocols_shape() -> None:
    board = Board(_spec(), EchoCore)
    assert isinstance(board.core, BoardCore) and isinstance(board, LinkedBoard)
    fw = python_board(_spec())
    assert isinstance(fw.core, PythonCore) and isinstance(fw.core, BoardCore)
    # the shell made one set of counters and one rng/flash, and the core got them
    assert board.core.counters is board.counters
    assert fw.core.nvm.flash is fw.flash
    # the shell arms the core with its faults at once, and again on every change
    assert board.core.armed == [FaultConfig()]
    board.faults = FaultConfig(brownout=1)
    assert board.core.armed[-1] == FaultConfig(brownout=1)


class _Host:
    """The station's end of the pty: raw and non-blocking."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.decoder = FrameDecoder()
        self.answers: list[bytes] = []

    def send(self, req: bytes) -> None:
        os.write(self.fd, encode_frame(uds_payload(req)) + b"\x00")

    def read(self) -> None:
        with contextlib.suppress(BlockingIOError):
            data = os.read(self.fd, 4096)
            for ev in self.decoder.feed(data):
                if isinstance(ev, Frame):
                    msg = decode_payload(ev.payload)
                    if isinstance(msg, UdsPayload):
                        self.answers.append(msg.data)


def _exchange(link: SerialBoardLink, host: _Host, req: bytes, t: float,
              until: float) -> tuple[float, list[bytes]]:
    """Send one request and turn the link's crank on a fake clock until ``until``."""
    before = len(host.answers)
    host.send(req)
    while t < until:
        t += 0.001
        link.on_readable(t, t * 10.0)
        link.service(t, t * 10.0)
        host.read()
    return t, host.answers[before:]


def test_a_core_of_a_few_lines_answers_through_a_serial_link(tmp_path: Path) -> None:
    board = Board(_spec(), EchoCore)
    link = SerialBoardLink("echo0", board, tmp_path / "echo0")
    link.start(100.0)
    assert link.pty_path is not None
    host = _Host(link.pty_path)
    try:
        t, got = _exchange(link, host, b"\x3e\x00", 100.0, 100.05)
        assert got == [b"\x7e\x00"]
        t, got = _exchange(link, host, b"\x22\xf1\x80", t, t + 0.05)
        assert got == [b"\x7f\x22\x11"]
        # the core saw the requests with the shell's clocks (real and simulated seconds)
        seen = board.core.seen
        assert [r for r, _, _ in seen] == [b"\x3e\x00", b"\x22\xf1\x80"]
        assert all(100.0 < now <= t and sim_t == pytest.approx(now * 10.0)
                   for _, now, sim_t in seen)
        assert board.counters.requests == 2 and board.counters.responses == 2
        # the board-level faults are the shell's, whatever the core: slow delays the answer
        board.faults = FaultConfig(slow=30.0)
        t0 = t
        t, got = _exchange(link, host, b"\x3e\x00", t, t + 0.02)
        assert got == [] and len(board.core.seen) == 3  # handled, answer not yet due
        t, got = _exchange(link, host, b"\x3e\x00", t, t0 + 0.08)
        assert got[:1] == [b"\x7e\x00"] and link.stats.responses >= 3
    finally:
        os.close(host.fd)
        link.close()


def test_a_core_with_its_own_iso_tp_serves_a_can_link() -> None:
    bus = CanBus("virtual", "echo-core-test")
    board = Board(_spec(), lambda s, c: EchoCore(s, c, own_can=True))
    link = CanBoardLink("echo-can", board, bus, 5)
    try:
        link.start(10.0)
        assert isinstance(link.own_uds, EchoIsoTp)
        link.on_host_frame(bytes([2, 0x3E, 0x00]) + b"\xcc" * 5)
        # the answer is queued for the bus as the core's server sent it, no can-isotp between
        assert [(arb, data[:3]) for arb, data, _ in link.queue] == [(0x685, b"\x02\x7e\x00")]
        assert link.stats.requests == 1 and link.stats.responses == 1
        assert [r for r, _, _ in board.core.seen] == [b"\x3e\x00"]
    finally:
        link.close()
        bus.close()


def test_a_spec_resolves_once_and_refuses_what_no_board_is() -> None:
    spec = _spec()
    assert spec.rng is None and spec.flash is None
    done = spec.resolved()
    assert done.rng is not None and done.flash is not None
    again = done.resolved()
    assert again.rng is done.rng and again.flash is done.flash  # idempotent: shared objects
    assert dataclasses.replace(spec, rng=np.random.default_rng(1)).resolved().flash is not None
    with pytest.raises(ValueError, match="12 bytes"):
        BoardSpec(BoardIdentity(uid=b"short", serial="X"), SECRET, _NoSamples())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="protocol"):
        _spec(protocol="2.0")


def test_the_fleets_board_info_is_what_its_spec_says(tmp_path: Path) -> None:
    fleet = Fleet(FleetConfig(n_serial=1, n_can=1, seed=4, rundir=tmp_path,
                              can_channel="spec-roundtrip", persist_nvm=False))
    fleet.start(thread=False)
    try:
        for i, info in enumerate(fleet.boards):
            board = fleet.firmware(i)
            spec = board.spec
            ident = spec.identity
            assert (info.uid, info.serial, info.max_rate) == (ident.uid, ident.serial,
                                                              ident.max_rate)
            assert info.node_id == (ident.node_id if info.transport == "can" else None)
            assert info.truth == spec.truth and spec.truth is not None
            assert BoardInfo.from_dict(info.to_dict()) == info
            # the spec is the whole board: one rebuilt from it answers as the fleet's does
            twin = python_board(dataclasses.replace(spec, flash=Flash(),
                                                    rng=np.random.default_rng(0)))
            for req in (b"\x22\xf1\x80", b"\x22\xf1\x8c", b"\x22\xf1\xa0"):
                assert twin.handle_request(req, 1.0) == board.handle_request(req, 1.0)
    finally:
        fleet.stop()
