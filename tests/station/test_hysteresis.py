"""Hysteresis measured from the points: heating and cooling curves at equal temperature."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mocks.chamber import Profile, Segment
from mocks.physics import BoardPhysics, draw_truth
from station.config import load_config
from station.model import Point
from station.run.hysteresis import hysteresis
from station.run.judge import hysteresis_checks


def _points(gap: float, temps: list[float]) -> list[Point]:
    out = []
    for i, t in enumerate(temps):
        rising = i > 0 and t > temps[i - 1] or (i == 0 and temps[1] > t)
        off = 0.01 * (t - 25.0) + (gap / 2 if rising else -gap / 2)
        out.append(Point(0, i, i * 1000, t, (off, -off, 2 * off), (off / 100, 0.0, 0.0)))
    return out


SWEEP = [float(t) for t in range(24, -6, -1)] + [float(t) for t in range(-4, 71)] \
    + [float(t) for t in range(69, 20, -1)]


def test_the_gap_between_heating_and_cooling_is_measured_per_axis() -> None:
    h = hysteresis(_points(0.2, SWEEP), "gyro")
    assert h is not None
    assert h.rms == pytest.approx((0.2, 0.2, 0.4), abs=1e-9)
    assert h.max == pytest.approx((0.2, 0.2, 0.4), abs=1e-9)
    assert h.low_c == pytest.approx(-4.0) and h.high_c == pytest.approx(69.0)
    a = hysteresis(_points(0.2, SWEEP), "accel")
    assert a is not None and a.rms[0] == pytest.approx(0.002) and a.rms[1] == 0.0


def test_no_gap_no_hysteresis_and_one_way_says_nothing() -> None:
    h = hysteresis(_points(0.0, SWEEP), "gyro")
    assert h is not None and max(h.max) < 1e-12
    one_way = [float(t) for t in range(-20, 80)]
    assert hysteresis(_points(0.2, one_way), "gyro") is None
    assert hysteresis_checks(_points(0.2, one_way), "gyro", 0.1, "dps", 0.8) == []


def test_over_the_limit_fails_with_the_figure() -> None:
    checks = hysteresis_checks(_points(0.3, SWEEP), "gyro", 0.1, "dps", 0.8)
    judged = [c for c in checks if c.name == "hysteresis"]
    assert [c.axis for c in judged] == ["x", "y", "z"]
    assert not any(c.passed for c in judged)
    assert "hysteresis gyro.x = 0.3 dps (limit <= 0.1)" in judged[0].describe()
    ok = hysteresis_checks(_points(0.04, SWEEP), "gyro", 0.1, "dps", 0.8)
    assert all(c.passed for c in ok)


def test_config_has_hysteresis_limits_for_both_sensors() -> None:
    cfg = load_config(None)
    assert cfg.limits.gyro.hysteresis_max == pytest.approx(1.0)
    assert cfg.limits.accel.hysteresis_max == pytest.approx(0.005)


def test_mock_hysteresis_shows_as_a_gap_between_the_directions() -> None:
    """The mock's per-board hysteresis: heating minus cooling at equal die temperature."""
    truth = draw_truth(np.random.default_rng(5), hysteresis=True).with_hysteresis(0.2)
    assert truth.hysteresis_gyro_dps == pytest.approx(tuple(
        0.2 * np.sign(v) for v in truth.hysteresis_gyro_dps))
    quiet = dataclasses.replace(truth, gyro_noise_dps=0.0, accel_noise_g=0.0, temp_noise_c=0.0,
                                temp_quant_c=0.0)
    prof = Profile(25.0, (Segment.ramp(-10.0, 3.0), Segment.ramp(60.0, 3.0)))
    b = BoardPhysics(quiet, prof, np.random.default_rng(1))
    cool = b.samples(300.0, 1.0, 1)        # on the way down
    down_t = float(cool.temp_c[0])
    # find the same die temperature on the way up
    t_up = np.arange(800.0, 2200.0, 0.5)
    tb = b.board_temperature(t_up)
    k = int(np.argmin(np.abs(tb - down_t)))
    b2 = BoardPhysics(quiet, prof, np.random.default_rng(1))
    up = b2.samples(float(t_up[k]), 1.0, 1)
    gap = up.gyro_dps[0] - cool.gyro_dps[0]
    slope_err = np.abs(np.asarray(truth.gyro.slope_low)) * abs(float(up.temp_c[0]) - down_t)
    assert np.all(np.abs(gap - np.asarray(truth.hysteresis_gyro_dps) * 0.99) < 0.01 + slope_err)
