"""The simulated board must tell the truth it was given, within its noise."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocks.chamber import Profile, Segment
from mocks.errors import ConfigError, UsageError
from mocks.physics import (
    BUMP_GYRO_DPS,
    BoardPhysics,
    BoardTruth,
    SampleBlock,
    SampleSource,
    SensorTruth,
    draw_truth,
    noise_scale,
)


def soak(temp_c: float, hours: float = 2.0) -> Profile:
    return Profile(temp_c, (Segment.soak(hours * 3600.0),))


def board(seed: int = 1, profile: Profile | None = None, **truth_kw: object) -> BoardPhysics:
    truth = draw_truth(np.random.default_rng(seed))
    if truth_kw:
        truth = dataclasses.replace(truth, **truth_kw)  # type: ignore[arg-type]
    return BoardPhysics(truth, profile or Profile.default(), np.random.default_rng(seed + 1000))


# -- truth -----------------------------------------------------------------------------


def test_sensor_offset_is_piecewise_with_the_high_piece_owning_the_knot() -> None:
    s = SensorTruth(25.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (-0.1, -0.2, -0.3), (0.0, 0.0, 0.01))
    out = s.offset(np.array([15.0, 25.0, 35.0]))
    assert out.shape == (3, 3)
    np.testing.assert_allclose(out[0], [0.0, 0.0, 1.0])  # 1-1, 2-2, 3-3+0.01*100
    np.testing.assert_allclose(out[1], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(out[2], [0.0, 0.0, 1.0])
    assert s.offset(25.0).shape == (3,)
    assert s.offset(np.zeros((4, 5))).shape == (4, 5, 3)
    slope, intercept = s.line("low")
    assert slope == (0.1, 0.2, 0.3)
    np.testing.assert_allclose(intercept, [1.0 - 2.5, 2.0 - 5.0, 3.0 - 7.5])


def test_truth_dict_is_json_and_round_trips() -> None:
    truth = draw_truth(np.random.default_rng(3), curved=True, gravity=(0, 0, -1))
    d = truth.to_dict()
    assert BoardTruth.from_dict(json.loads(json.dumps(d))) == truth
    for sensor, st_truth in (("gyro", truth.gyro), ("accel", truth.accel)):
        for piece in ("low", "high"):
            slope = np.array(d[sensor][piece]["slope"])
            intercept = np.array(d[sensor][piece]["intercept"])
            # intercept is the linear part's value at 0 °C, as the station reports it
            np.testing.assert_allclose(intercept + slope * 25.0, st_truth.at_knot)
    assert d["gyro"]["unit"] == "dps" and d["accel"]["unit"] == "g"


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_draw_truth_ranges(seed: int) -> None:
    t = draw_truth(np.random.default_rng(seed))
    for s in (t.gyro, t.accel):
        assert s.knot_c == 25.0
        assert s.curvature == (0.0, 0.0, 0.0)
    g = np.abs(np.r_[t.gyro.slope_low, t.gyro.slope_high])
    assert np.all((g >= 0.005) & (g <= 0.090))
    assert np.all(np.abs(t.gyro.at_knot) <= 1.0)
    a = np.abs(np.r_[t.accel.slope_low, t.accel.slope_high])
    assert np.all((a >= 0.0005) & (a <= 0.002))
    assert np.all(np.abs(t.accel.at_knot) <= 0.030)
    assert t.gravity == (0.0, 0.0, 1.0)


def test_draw_truth_signs_are_mixed() -> None:
    slopes = np.array([draw_truth(np.random.default_rng(s)).gyro.slope_low for s in range(50)])
    assert (slopes > 0).any() and (slopes < 0).any()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_draw_truth_flags_change_only_what_they_name(seed: int) -> None:
    plain = draw_truth(np.random.default_rng(seed))
    curved = draw_truth(np.random.default_rng(seed), curved=True)
    bad = draw_truth(np.random.default_rng(seed), out_of_limits=True)
    assert curved.gyro.slope_low == plain.gyro.slope_low
    assert np.all(np.abs(curved.gyro.curvature) <= 2e-4)
    assert np.all(np.abs(curved.accel.curvature) <= 5e-6)
    assert any(c != 0 for c in curved.gyro.curvature)
    before = np.r_[plain.gyro.slope_low, plain.gyro.slope_high]
    after = np.r_[bad.gyro.slope_low, bad.gyro.slope_high]
    changed = np.flatnonzero(before != after)
    assert len(changed) == 1
    assert abs(after[changed[0]]) == pytest.approx(0.3)
    assert bad.accel == plain.accel


def test_draw_truth_knot_and_gravity_parameters() -> None:
    t = draw_truth(np.random.default_rng(0), knot_c=30.0, gravity=(0, -1, 0), bump_rate_per_h=2)
    assert t.gyro.knot_c == t.accel.knot_c == 30.0
    assert t.gravity == (0.0, -1.0, 0.0)
    assert t.bump_rate_per_h == 2.0


def test_truth_validation() -> None:
    t = draw_truth(np.random.default_rng(0))
    with pytest.raises(ConfigError, match="unit vector"):
        BoardTruth(t.gyro, t.accel, gravity=(0.0, 0.0, 2.0))
    with pytest.raises(ConfigError, match="gyro_noise_dps"):
        BoardTruth(t.gyro, t.accel, gyro_noise_dps=-1.0)
    with pytest.raises(ConfigError):
        SensorTruth(25.0, (1.0, 2.0), (0, 0, 0), (0, 0, 0))  # type: ignore[arg-type]


# -- sampling --------------------------------------------------------------------------


def test_board_physics_is_a_sample_source() -> None:
    assert isinstance(board(), SampleSource)


def test_block_shapes_and_read_only() -> None:
    blk = board().samples(0.0, 0.01, 50)
    assert len(blk) == 50
    assert blk.t_s.shape == blk.temp_c.shape == blk.moving.shape == (50,)
    assert blk.gyro_dps.shape == blk.accel_g.shape == (50, 3)
    np.testing.assert_allclose(np.diff(blk.t_s), 0.01)
    with pytest.raises(ValueError):
        blk.gyro_dps[0, 0] = 1.0
    assert len(board().samples(0.0, 0.01, 0)) == 0


@pytest.mark.parametrize("temp_c", [-15.0, 60.0])
def test_still_board_mean_equals_truth_within_noise(temp_c: float) -> None:
    b = board(7, soak(temp_c))
    n = 60_000
    blk = b.samples(100.0, 0.01, n)
    truth = b.truth
    tb = temp_c + truth.self_heating_c  # settled: started at equilibrium
    np.testing.assert_allclose(b.board_temperature(blk.t_s), tb)
    bound_g = 4 * truth.gyro_noise_dps / math.sqrt(n)
    bound_a = 4 * truth.accel_noise_g / math.sqrt(n)
    np.testing.assert_allclose(blk.gyro_dps.mean(axis=0), truth.gyro.offset(tb), atol=bound_g)
    np.testing.assert_allclose(blk.accel_g.mean(axis=0),
                               np.asarray(truth.gravity) + truth.accel.offset(tb), atol=bound_a)
    assert blk.temp_c.mean() == pytest.approx(tb, abs=4 * truth.temp_noise_c / math.sqrt(n) + 1e-3)
    # the reported temperature is quantised to 0.01 °C
    np.testing.assert_allclose(blk.temp_c * 100, np.round(blk.temp_c * 100), atol=1e-6)
    assert blk.gyro_dps.std(axis=0) == pytest.approx([truth.gyro_noise_dps] * 3, rel=0.03)
    assert not blk.moving.any()


@pytest.mark.parametrize("rate_hz", [10.0, 400.0])
def test_noise_scales_like_a_white_noise_density(rate_hz: float) -> None:
    b = board(8, soak(40.0))
    blk = b.samples(0.0, 1.0 / rate_hz, 40_000)
    expected = b.truth.gyro_noise_dps * math.sqrt(rate_hz / 100.0)
    assert noise_scale(1.0 / rate_hz) == pytest.approx(math.sqrt(rate_hz / 100.0))
    assert blk.gyro_dps.std(axis=0) == pytest.approx([expected] * 3, rel=0.03)


def test_board_lags_a_step_with_tau() -> None:
    step = Profile(25.0, (Segment.soak(600.0), Segment("ramp", 45.0, None, 0.0),
                          Segment.soak(3600.0)))
    b = board(2, step)
    tau, heat = b.truth.thermal_tau_s, b.truth.self_heating_c
    t = np.array([0.0, 599.0, 600.0, 600.0 + tau, 600.0 + 2 * tau, 600.0 + 10 * tau])
    expected = 45.0 + heat - 20.0 * np.exp(-np.maximum(t - 600.0, 0.0) / tau)
    expected[:2] = 25.0 + heat
    np.testing.assert_allclose(b.board_temperature(t), expected, atol=1e-9)
    # the noisy reported temperature around t0 + tau tells the same story
    blk = b.samples(600.0 + tau - 0.5, 0.01, 100)
    assert blk.temp_c.mean() == pytest.approx(45.0 + heat - 20.0 / math.e, abs=0.02)


def test_board_lags_a_ramp_by_rate_times_tau() -> None:
    b = board(2)  # default profile: 2 °C/min ramp from t = 1500 s to 4650 s
    t = 3000.0
    lag = 2.0 / 60.0 * b.truth.thermal_tau_s
    expected = Profile.default().temperature(t) + b.truth.self_heating_c - lag
    assert float(b.board_temperature(t)) == pytest.approx(expected, abs=1e-3)


def test_board_started_cold_warms_towards_the_chamber() -> None:
    truth = draw_truth(np.random.default_rng(4))
    b = BoardPhysics(truth, soak(25.0), np.random.default_rng(5), start_board_c=10.0)
    tb = b.board_temperature([0.0, truth.thermal_tau_s, 20 * truth.thermal_tau_s])
    target = 25.0 + truth.self_heating_c
    np.testing.assert_allclose(tb, [10.0, target - (target - 10.0) / math.e, target], atol=1e-6)


def test_board_temperature_does_not_depend_on_block_slicing() -> None:
    a, b = board(3), board(3)
    whole = a.samples(0.0, 0.5, 2000)
    parts = [b.samples(i * 100.0, 0.5, 200) for i in range(10)]
    np.testing.assert_allclose(a.board_temperature(whole.t_s),
                               np.concatenate([b.board_temperature(p.t_s) for p in parts]))


def test_same_seed_same_samples_other_seed_other_samples() -> None:
    def run(seed: int) -> list[SampleBlock]:
        truth = draw_truth(np.random.default_rng(seed), bump_rate_per_h=60)
        b = BoardPhysics(truth, Profile.default(), np.random.default_rng(seed))
        return [b.samples(t0, 0.01, 1000) for t0 in (0.0, 10.0, 600.0)]

    one, two, other = run(11), run(11), run(12)
    for x, y in zip(one, two, strict=True):
        for name in ("t_s", "temp_c", "gyro_dps", "accel_g", "moving"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
    assert not np.array_equal(one[0].gyro_dps, other[0].gyro_dps)


def test_samples_refuse_time_going_back_and_bad_arguments() -> None:
    b = board()
    b.samples(10.0, 0.01, 10)
    b.samples(10.0, 0.01, 10)  # same t0 is fine
    with pytest.raises(UsageError):
        b.samples(9.0, 0.01, 10)
    for args in ((20.0, 0.0, 10), (20.0, -1.0, 10), (20.0, 0.01, -1), (math.nan, 0.01, 1)):
        with pytest.raises(ConfigError):
            b.samples(*args)  # type: ignore[arg-type]


def test_bumps_are_high_variance_windows_marked_moving() -> None:
    b = board(21, soak(30.0, hours=1.0), bump_rate_per_h=120.0, bump_duration_s=2.0)
    rate = 50.0
    blk = b.samples(0.0, 1.0 / rate, int(1800 * rate))
    moving = blk.moving
    starts = np.flatnonzero(np.diff(moving.astype(int)) == 1)
    assert 30 <= len(starts) <= 100  # Poisson, mean 60 in half an hour
    win = int(rate)  # 1 s windows
    g = blk.gyro_dps[: len(moving) // win * win].reshape(-1, win, 3)
    a = blk.accel_g[: len(moving) // win * win].reshape(-1, win, 3)
    m = moving[: len(moving) // win * win].reshape(-1, win)
    g_std = g.std(axis=1).max(axis=1)
    a_std = a.std(axis=1).max(axis=1)
    still, inside = ~m.any(axis=1), m.all(axis=1)
    assert inside.sum() > 10 and still.sum() > 1000
    assert np.all(g_std[still] < 0.2)
    assert np.all(g_std[inside] > 0.5)
    assert np.all(a_std[inside] > 0.005)
    # overlapping bumps add up, so only the lower end of the amplitude range is certain
    assert np.abs(blk.gyro_dps[moving]).max() > BUMP_GYRO_DPS[0]


def test_no_bumps_by_default() -> None:
    blk = board(5).samples(0.0, 0.1, 50_000)
    assert not blk.moving.any()
