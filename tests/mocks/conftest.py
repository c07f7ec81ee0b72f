"""Shared helpers for the board-side tests: NVM records built from a board's truth.

A record is built the way the station would build it, from exact (T, offset)
points of the truth, so a board compensated with it must output about zero
gyro rate and the fixture's gravity: that is what the tests check.
"""

from __future__ import annotations

import socket
from collections.abc import Callable

import numpy as np
import pytest

from firmware_protocol.estimator import EstimatorConfig, SensorEstimator
from firmware_protocol.nvm import NvmRecord, encode_record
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
