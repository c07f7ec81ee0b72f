"""A CAN board's gap longer than 256 samples is counted right by the station's windows.

The simulated board streams, then falls behind by more than 256 samples (its transmit
backlog overflows: the samples are dropped and the next one carries OVERRUN), exactly as
issue 11 saw on a real bus (gaps of 2,335 and 3,752 samples showing as 8-bit steps of 31
and 168). The frames go through the station's CAN sample assembler, whose 16-bit seq is
only right for gaps below 256, and then through WindowBuilder: with ``can=True`` (SPEC
§4, v1.1) it counts exactly the samples the board dropped; the 8-bit view alone would not.
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_protocol.messages import (
    SAMPLE_DTYPE,
    CanSampleAssembler,
    Scales,
    Status,
    encode_can_sample,
)
from mocks.firmware import BoardIdentity, BoardSpec, python_board
from mocks.physics import draw_truth
from station.config import Config
from station.run.windows import WindowBuilder

from ..mocks.test_firmware import ConstantSource

RATE = 10


def _stream_with_gap(gap_s: float) -> tuple[np.ndarray, int, list[int]]:
    """The station's view of a board that could not send for ``gap_s`` board seconds."""
    truth = draw_truth(np.random.default_rng(3))
    fw = python_board(BoardSpec(BoardIdentity(uid=bytes(range(12)), serial="IMU-C0001", node_id=4),
                       b"x" * 32, ConstantSource(truth), rng=np.random.default_rng(1),
                       max_backlog=20))
    fw.handle_request(b"\x31\x01\x02\x00" + RATE.to_bytes(2, "little"), 0.0)
    samples = []
    for t in range(1, 61):  # a link that keeps up: one second at a time
        samples += fw.stream(float(t), 0.0)
    samples += fw.stream(60.0 + gap_s, 0.0)  # the link was gone: only the last 20 survive
    for t in range(1, 31):
        samples += fw.stream(60.0 + gap_s + t, 0.0)
    dropped = fw.counters.samples_dropped
    asm = CanSampleAssembler(4)
    rows = []
    for s in samples:
        for arb, data in encode_can_sample(s, 4):
            got = asm.feed(arb, data)
            if got is not None:
                rows.append((got.seq, got.t_us, got.temp, got.gyro, got.accel, got.status))
    overrun = [i for i, s in enumerate(samples) if s.status & Status.OVERRUN]
    return np.array(rows, dtype=SAMPLE_DTYPE), dropped, overrun


@pytest.mark.parametrize("gap_s", [233.5, 375.2, 25.6])  # 2,335 / 3,752 / 256 samples at 10 Hz
def test_a_long_gap_is_counted_exactly(gap_s: float) -> None:
    block, dropped, overrun = _stream_with_gap(gap_s)
    assert dropped >= 256 - 20 and len(overrun) == 1  # the gap is real, and flagged
    cfg = Config()
    cfg = type(cfg)(**{**cfg.__dict__, "stream": type(cfg.stream)(rate_hz=RATE)})
    can = WindowBuilder(cfg, Scales(), can_rate_hz=cfg.stream.rate_hz)
    can.feed(block)
    assert can.stats.lost == dropped
    eight_bit = WindowBuilder(cfg, Scales())  # the 16-bit rule on the assembler's seq
    eight_bit.feed(block)
    assert eight_bit.stats.lost == dropped % 256  # what the aliasing made of it
