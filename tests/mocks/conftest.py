"""Shared helpers for the board-side tests: NVM records built from a board's truth.

A record is built the way the station would build it, from exact (T, offset)
points of the truth, so a board compensated with it must output about zero
gyro rate and the fixture's gravity: that is what the tests check.
"""

from __future__ import annotations

import array
import fcntl
import os
import selectors
import socket
import subprocess
import termios
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import udsoncan
import udsoncan.configs
from udsoncan.typing import ClientConfig

from firmware_protocol.estimator import EstimatorConfig, SensorEstimator
from firmware_protocol.nvm import NvmRecord, encode_record
from firmware_protocol.services import DID_LENGTHS, compute_key
from mocks.fleet import DEMO_SECRET
from mocks.physics import BoardTruth

RecordMaker = Callable[..., bytes]


def build_record(
    uid: bytes,
    sequence: int,
    truth: BoardTruth,
    *,
    t_min: float = -20.0,
    t_max: float = 85.0,
    station_id: str = "TEST-STATION",
) -> bytes:
    """A layout-1 record whose state is the exact fit of ``truth`` over [t_min, t_max]."""
    cfg = EstimatorConfig()
    gyro = SensorEstimator(cfg)
    accel = SensorEstimator(cfg)
    for t in np.arange(t_min, t_max + 1e-9, 1.5):
        gyro.add(float(t), truth.gyro.offset(float(t)).tolist())
        accel.add(float(t), truth.accel.offset(float(t)).tolist())
    rec = NvmRecord(
        sequence=sequence,
        uid=uid,
        model=0,
        flags=NvmRecord.FLAG_CENTRED,
        breakpoint=cfg.breakpoint,
        t_ref=cfg.t_ref,
        min_dt=cfg.min_dt,
        n_cap=cfg.n_cap,
        decay=cfg.decay,
        t_min=t_min,
        t_max=t_max,
        min_spread=cfg.min_spread,
        cal_time=1_700_000_000,
        station_id=station_id,
        gyro_state=tuple(float(v) for v in gyro.state),
        accel_state=tuple(float(v) for v in accel.state),
    )
    return encode_record(rec)


@pytest.fixture
def make_record() -> RecordMaker:
    """``make_record(uid, sequence, truth, t_min=..., t_max=...) -> bytes``."""
    return build_record


@pytest.fixture
def secret() -> bytes:
    return DEMO_SECRET


@pytest.fixture
def free_udp_port() -> int:
    """A UDP port nobody on this host is bound to right now (one per test)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


# -- a udsoncan client configured for the board's DIDs -----------------------------------


class RawCodec(udsoncan.DidCodec):
    """A DID as its raw bytes: the tests decode with firmware_protocol, not with udsoncan."""

    def __init__(self, length: int) -> None:
        self.length = length

    def encode(self, *args: object, **kwargs: object) -> bytes:
        value = args[0]
        assert isinstance(value, bytes | bytearray)
        return bytes(value)

    def decode(self, payload: bytes) -> bytes:
        return bytes(payload)

    def __len__(self) -> int:
        return self.length


def _security_algo(level: int, seed: bytes, params: dict[str, bytes]) -> bytes:
    return compute_key(params["secret"], params["uid"], bytes(seed))


def uds_client_config(
    secret: bytes, uid: bytes = bytes(12), p2_s: float = 1.0
) -> ClientConfig:
    """Client config with every board DID as raw bytes and the SPEC §6 key function.

    ``use_server_timing`` is off so that a test's timeouts do not depend on the
    board's advertised P2 (50 ms), which a loaded CI machine can miss.
    """
    cfg: ClientConfig = dict(udsoncan.configs.default_client_config)  # type: ignore[assignment]
    cfg["data_identifiers"] = {int(did): RawCodec(n) for did, n in DID_LENGTHS.items()}
    cfg["security_algo"] = _security_algo
    cfg["security_algo_params"] = {"secret": secret, "uid": uid}
    cfg["use_server_timing"] = False
    cfg["p2_timeout"] = p2_s
    cfg["p2_star_timeout"] = 6.0
    cfg["request_timeout"] = 8.0
    return cfg


@pytest.fixture
def client_config() -> Callable[..., ClientConfig]:
    """``client_config(secret, uid=..., p2_s=1.0) -> dict`` for ``udsoncan.Client``."""
    return uds_client_config


def pty_delivered(link: Any, nbytes: int, timeout: float = 5.0) -> None:
    """Wait (real time, bounded) until a board's pty holds ``nbytes`` the host wrote.

    The kernel moves pty bytes on its own schedule; a test that runs the fleet on a
    made-up clock must not let that clock run ahead of them.
    """
    assert link.fd is not None
    buf = array.array("i", [0])
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        fcntl.ioctl(link.fd, termios.FIONREAD, buf)
        if buf[0] >= nbytes:
            return
        time.sleep(0.001)
    raise AssertionError(f"the pty did not deliver {nbytes} bytes within {timeout} s")


def read_lines_until(proc: subprocess.Popen[str], want: Callable[[list[str]], bool],
                     timeout: float) -> list[str]:
    """A process's stdout lines until ``want(lines)`` holds, EOF, or ``timeout``: never
    blocks longer (a line-by-line ``readline`` could wait forever)."""
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    lines: list[str] = []
    buf = ""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not want(lines):
        if not sel.select(max(0.0, deadline - time.monotonic())):
            continue
        chunk = os.read(proc.stdout.fileno(), 65536).decode()
        if not chunk:
            break
        buf += chunk
        while "\n" in buf:
            line, buf = buf.split("\n", 1)
            lines.append(line)
    sel.close()
    return lines
