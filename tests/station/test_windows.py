"""Windows on the board clock: still windows become points, bumped ones are rejected."""

from __future__ import annotations

import numpy as np

from firmware_protocol.messages import SAMPLE_DTYPE, Scales, Status
from mocks.chamber import Profile, Segment
from mocks.physics import BoardPhysics, draw_truth
from station.config import Config
from station.run.windows import WindowBuilder

SCALES = Scales()


def _block(t_s: np.ndarray, temp: np.ndarray, gyro: np.ndarray, accel: np.ndarray, seq0: int = 0) -> np.ndarray:
    n = t_s.size
    arr = np.zeros(n, dtype=SAMPLE_DTYPE)
    arr["seq"] = (np.arange(n) + seq0) % 65536
    arr["t_us"] = (np.round(t_s * 1e6).astype(np.int64)) % (1 << 32)
    arr["temp"] = np.round(temp / SCALES.temp_lsb)
    arr["gyro"] = np.clip(np.round(gyro / SCALES.gyro_lsb), -32767, 32767)
    arr["accel"] = np.clip(np.round(accel / SCALES.accel_lsb), -32767, 32767)
    return arr


def _physics(bumps: float) -> BoardPhysics:
    rng = np.random.default_rng(11)
    truth = draw_truth(rng, bump_rate_per_h=bumps)
    return BoardPhysics(truth, Profile(start_c=30.0, segments=(Segment.soak(3600.0),)), rng, start_board_c=30.0)


def test_still_board_gives_still_windows_with_true_offsets() -> None:
    phys = _physics(0.0)
    blk = phys.samples(0.0, 0.1, 4000)  # 10 Hz, 400 s
    wb = WindowBuilder(Config(), SCALES)
    wins = wb.feed(_block(blk.t_s, blk.temp_c, blk.gyro_dps, blk.accel_g))
    assert len(wins) == 99  # 100 windows of 4 s, the last still open
    assert all(w.still for w in wins)
    truth = phys.truth.gyro.offset(np.mean([w.temperature for w in wins]))
    mean = np.mean([w.gyro_mean for w in wins], axis=0)
    assert np.allclose(mean, truth, atol=0.01)


def test_bumped_windows_are_rejected_and_counted() -> None:
    phys = _physics(120.0)  # two bumps a minute
    blk = phys.samples(0.0, 0.1, 6000)
    wb = WindowBuilder(Config(), SCALES)
    wins = wb.feed(_block(blk.t_s, blk.temp_c, blk.gyro_dps, blk.accel_g))
    moving = blk.moving.reshape(-1, 40)[: len(wins)].any(axis=1)
    assert moving.sum() >= 5
    rejected = np.array([not w.still for w in wins])
    # every window that contained a bump is rejected; quiet ones are kept
    assert np.all(rejected[moving])
    assert not rejected[~moving].any()
    assert wb.stats.rejected == int(rejected.sum())
    assert all("std" in (w.reason or "") for w in wins if not w.still)


def test_time_wrap_and_lost_samples_use_board_time() -> None:
    t = (np.arange(200) * 0.1) + ((1 << 32) / 1e6 - 5.0)  # crosses the u32 µs wrap
    temp = np.full(200, 25.0)
    g = np.zeros((200, 3))
    a = np.tile([0.0, 0.0, 1.0], (200, 1))
    blk = _block(t, temp, g, a)
    keep = np.ones(200, bool)
    keep[50:60] = False  # ten samples lost on the link
    wb = WindowBuilder(Config(), SCALES)
    wins = wb.feed(blk[keep])
    assert wb.stats.lost == 10
    spans = np.diff([w.t_end_us for w in wins])
    assert np.all(spans > 0)  # monotonic across the wrap
    assert all(w.still for w in wins)


def test_a_window_with_a_saturated_sample_is_rejected_however_still_it_looks() -> None:
    phys = _physics(0.0)
    blk = phys.samples(0.0, 0.1, 400)  # ten 4 s windows
    block = _block(blk.t_s, blk.temp_c, blk.gyro_dps, blk.accel_g)
    block["status"][45] |= int(Status.SATURATED)  # in the second window
    wb = WindowBuilder(Config(), SCALES)
    wins = wb.feed(block)
    assert [w.still for w in wins] == [True, False] + [True] * (len(wins) - 2)
    assert wins[1].reason == "1 saturated sample"
    assert wb.stats.saturated == 1 and wb.stats.rejected == 1
