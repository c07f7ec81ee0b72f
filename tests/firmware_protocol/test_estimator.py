"""Tests of firmware_protocol.estimator against independent references.

The references here are deliberately naive (O(N²) pairwise sums with
math.fsum, numpy.polyfit, numpy.linalg.lstsq, a scalar update loop), so that a
mistake in the closed forms or the vectorisation cannot hide behind itself.
"""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from firmware_protocol.errors import EstimatorError, ProtocolError
from firmware_protocol.estimator import (
    HIGH,
    LOW,
    PIECE_LEN,
    STATE_LEN,
    T_LAST,
    EstimatorBank,
    EstimatorConfig,
    Model,
    SensorEstimator,
    SensorFit,
    empty_state,
)

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NO_GATE = EstimatorConfig(min_dt=0.0)


# -- references -----------------------------------------------------------------


def pairwise_slope(xs: list[float], ys: list[float]) -> float:
    """Seed equation 3."""
    num = math.fsum(
        (xj - xi) ** 3 * (yj - yi)
        for (xi, yi), (xj, yj) in combinations(zip(xs, ys, strict=True), 2)
    )
    den = math.fsum((xj - xi) ** 4 for xi, xj in combinations(xs, 2))
    return num / den


def pairwise_intercept(xs: list[float], ys: list[float]) -> float:
    """Seed equation 10, with x = T so the intercept is at T = 0 °C."""
    num = math.fsum(
        (xj - xi) ** 3 * (xj * yi - xi * yj)
        for (xi, yi), (xj, yj) in combinations(zip(xs, ys, strict=True), 2)
    )
    den = math.fsum((xj - xi) ** 4 for xi, xj in combinations(xs, 2))
    return num / den


def fill(cfg: EstimatorConfig, temps, offsets, gate: bool = False) -> SensorEstimator:
    est = SensorEstimator(cfg)
    for t, y in zip(temps, offsets, strict=True):
        est.add(float(t), [float(v) for v in y], gate=gate)
    return est


def line_points(rng: np.random.Generator, temps, slope, icpt, noise=0.0) -> np.ndarray:
    t = np.asarray(temps, dtype=float)[:, None]
    return icpt + slope * t + rng.normal(0.0, noise, (t.shape[0], 3)) if noise else icpt + slope * t


# -- strategies -----------------------------------------------------------------


@st.composite
def piece_data(draw, low: bool):
    """Points inside one piece, with real spread, on noisy lines of non-zero slope."""
    lo, hi = (-40.0, 24.99) if low else (25.0, 90.0)
    temps = draw(st.lists(st.floats(lo, hi, allow_nan=False), min_size=3, max_size=30, unique=True))
    assume(max(temps) - min(temps) >= 5.0)
    slopes = [draw(st.floats(0.005, 1.0)) * draw(st.sampled_from([-1, 1])) for _ in range(3)]
    icpts = [draw(st.floats(1.0, 10.0)) * draw(st.sampled_from([-1, 1])) for _ in range(3)]
    noise = draw(st.lists(st.floats(-0.05, 0.05), min_size=len(temps) * 3, max_size=len(temps) * 3))
    ys = [
        [icpts[a] + slopes[a] * t + noise[3 * i + a] * abs(slopes[a]) for a in range(3)]
        for i, t in enumerate(temps)
    ]
    return temps, ys


point_stream = st.lists(
    st.tuples(
        st.integers(0, 3),
        st.floats(-20.0, 85.0, allow_nan=False).map(lambda v: round(v, 1)),
        st.floats(-2.0, 2.0, allow_nan=False),
    ),
    min_size=1,
    max_size=60,
)


# -- weighted fit vs the pairwise forms ------------------------------------------


@SETTINGS
@given(data=st.data(), low=st.booleans(), centred=st.booleans())
def test_weighted_fit_equals_pairwise_equations_3_and_10(data, low, centred):
    temps, ys = data.draw(piece_data(low))
    cfg = EstimatorConfig(min_dt=0.0, min_spread=0.0, centred=centred)
    fit = fill(cfg, temps, ys).fit(Model.WEIGHTED)
    piece = fit.low if low else fit.high
    other = fit.high if low else fit.low
    assert piece.solvable and not other.solvable
    assert piece.n == len(temps) and other.n == 0
    assert piece.slope is not None and piece.intercept is not None
    for a in range(3):
        col = [y[a] for y in ys]
        scale = max(abs(v) for v in col)
        assert piece.slope[a] == pytest.approx(pairwise_slope(temps, col), rel=1e-9)
        assert piece.intercept[a] == pytest.approx(
            pairwise_intercept(temps, col), rel=1e-9, abs=1e-9 * scale
        )


@SETTINGS
@given(data=st.data(), low=st.booleans())
def test_spread_is_root_mean_quartic_of_distinct_pairs(data, low):
    # SPEC §8.5 (v1.1): the mean over the N(N-1)/2 distinct pairs, not over all N² ordered ones
    temps, ys = data.draw(piece_data(low))
    fit = fill(EstimatorConfig(min_dt=0.0, min_spread=0.0), temps, ys).fit()
    piece = fit.low if low else fit.high
    n = len(temps)
    pairs = [(a, b) for i, a in enumerate(temps) for b in temps[i + 1:]]
    assert len(pairs) == n * (n - 1) // 2
    mean4 = math.fsum((a - b) ** 4 for a, b in pairs) / len(pairs)
    assert piece.spread == pytest.approx(mean4**0.25, rel=1e-9)


def test_two_points_two_degrees_apart_have_spread_two_and_are_solvable():
    # the v1.0 formula (2D/N²)^(1/4) gave 1.68 here, below its own min_spread of 2.0
    est = SensorEstimator(EstimatorConfig())
    assert est.add(21.0, [0.5, 0.0, 0.0]) and est.add(23.0, [0.7, 0.0, 0.0])
    fit = est.fit()
    assert fit.low.spread == 2.0 and fit.low.solvable
    assert fit.low.slope is not None and fit.low.slope[0] == pytest.approx(0.1)


def test_exact_line_is_recovered_in_both_pieces():
    temps = np.arange(-20.0, 86.0, 1.0)
    slope = np.array([0.005, -0.09, 0.05])
    icpt = np.array([0.3, -1.2, 2.0])
    est = fill(EstimatorConfig(), temps, line_points(np.random.default_rng(0), temps, slope, icpt))
    fit = est.fit()
    for piece in (fit.low, fit.high):
        np.testing.assert_allclose(piece.slope, slope, rtol=1e-10)
        np.testing.assert_allclose(piece.intercept, icpt, rtol=1e-10)
    assert fit.low.n == 45 and fit.high.n == 61  # -20..24 and 25..85


# -- routing, gate ----------------------------------------------------------------


def test_routing_high_piece_owns_the_breakpoint():
    bank = EstimatorBank(1, NO_GATE)
    bank.add(0, 24.999, [1, 2, 3])
    assert bank.state[0, 0] == 1 and bank.state[0, PIECE_LEN] == 0
    bank.add(0, 25.0, [1, 2, 3])
    assert bank.state[0, 0] == 1 and bank.state[0, PIECE_LEN] == 1
    # x is centred: the point at the breakpoint contributes x = 0 to the high sums
    assert bank.state[0, PIECE_LEN + 1] == 0.0
    assert bank.state[0, PIECE_LEN + 5 : PIECE_LEN + 8].tolist() == [1, 2, 3]


def test_routing_follows_a_custom_breakpoint():
    cfg = EstimatorConfig(breakpoint=40.0, t_ref=40.0, min_dt=0.0)
    bank = EstimatorBank(1, cfg)
    for t in (30.0, 39.9, 40.0, 50.0):
        bank.add(0, t, [0, 0, 0])
    assert bank.state[0, 0] == 2 and bank.state[0, PIECE_LEN] == 2
    fit = bank.fit(0)
    assert fit.breakpoint == 40.0


def test_delta_t_gate_uses_last_accepted_temperature_shared_by_pieces():
    est = SensorEstimator(EstimatorConfig(min_dt=1.0))
    assert math.isnan(est.state[T_LAST])
    assert est.add(20.0, [0, 0, 0])  # empty state accepts
    assert not est.add(20.5, [0, 0, 0])
    assert est.add(21.0, [0, 0, 0])  # exactly min_dt apart is accepted
    assert not est.add(20.2, [0, 0, 0])  # compared with 21.0, not with the rejected 20.5
    assert est.add(24.5, [0, 0, 0])
    assert not est.add(25.2, [0, 0, 0])  # other piece, same t_last
    assert est.state[T_LAST] == 24.5
    assert est.add(25.2, [0, 0, 0], gate=False)
    assert est.state[T_LAST] == 25.2
    assert est.state[0] == 3 and est.state[PIECE_LEN] == 1


def test_t_last_is_absolute_not_centred():
    est = SensorEstimator(EstimatorConfig(t_ref=25.0))
    est.add(31.5, [0, 0, 0])
    assert est.state[T_LAST] == 31.5
    assert est.state[PIECE_LEN + 1] == pytest.approx(6.5)


def test_zero_min_dt_disables_gating():
    est = SensorEstimator(EstimatorConfig(min_dt=0.0))
    assert all(est.add(30.0, [0, 0, 0]) for _ in range(5))
    assert est.state[PIECE_LEN] == 5


# -- cap and decay -------------------------------------------------------------------


def test_decay_scales_the_piece_by_exactly_decay_and_keeps_the_fit():
    rng = np.random.default_rng(3)
    temps = np.linspace(26.0, 60.0, 10)
    ys = line_points(rng, temps, np.array([0.01, 0.02, -0.03]), np.array([1.0, 0, 0]), 0.01)
    capped = fill(EstimatorConfig(min_dt=0.0, n_cap=10.0), temps, ys)
    free = fill(EstimatorConfig(min_dt=0.0, n_cap=1e9), temps, ys)
    hi = slice(PIECE_LEN, 2 * PIECE_LEN)
    assert capped.state[PIECE_LEN] == pytest.approx(9.0)
    np.testing.assert_array_equal(capped.state[hi], free.state[hi] * 0.9)
    np.testing.assert_array_equal(capped.state[:PIECE_LEN], 0.0)  # other piece untouched
    a, b = capped.fit().high, free.fit().high
    assert a.slope is not None and b.slope is not None
    assert a.intercept is not None and b.intercept is not None
    np.testing.assert_allclose(a.slope, b.slope, rtol=1e-12)
    np.testing.assert_allclose(a.intercept, b.intercept, rtol=1e-12)
    # the spread's N(N-1) is not scale-free (SPEC §8.5: exact for unit weights only), so a
    # decay moves it a little: N 10 -> 9 gives ((9·8)/(0.81·10·9))^(-1/4) - 1 = +0.3 %
    assert a.spread == pytest.approx(b.spread * (0.81 * 90 / 72) ** 0.25, rel=1e-12)


def test_n_stays_below_cap_over_a_long_run():
    rng = np.random.default_rng(4)
    est = SensorEstimator(EstimatorConfig(n_cap=50.0))
    accepted = decays = 0
    for _ in range(2000):
        t = 10.0 + 4.0 * math.sin(rng.uniform(0, 2 * math.pi))
        before = est.state[0]
        if est.add(t, [0.1, 0.2, 0.3]):
            accepted += 1
            after = est.state[0]
            assert after < 50.0
            if after < before:
                decays += 1
                assert after == pytest.approx(0.9 * (before + 1.0), rel=1e-12)
    assert accepted > 500 and decays > 50
    assert est.state[PIECE_LEN] == 0


def test_decay_matches_the_weighted_pairwise_form():
    """After decays the sums are a weighted data set: weight 0.9^k per point."""
    rng = np.random.default_rng(5)
    temps = rng.uniform(30.0, 70.0, 40)
    ys = line_points(rng, temps, np.array([0.02, -0.05, 0.07]), np.array([0.5, 1, -1]), 0.05)
    est = fill(EstimatorConfig(min_dt=0.0, n_cap=15.0), temps, ys)
    # replay the decay schedule: after each add, if N >= 15 scale everything by 0.9
    w = np.zeros(len(temps))
    n = 0.0
    for i in range(len(temps)):
        w[i] = 1.0
        n += 1.0
        if n >= 15.0:
            w *= 0.9
            n *= 0.9
    assert est.state[PIECE_LEN] == pytest.approx(n, rel=1e-12)
    x = temps - 25.0
    piece = est.fit().high
    assert piece.slope is not None
    for a in range(3):
        y = ys[:, a]
        num = sum(
            w[i] * w[j] * (x[j] - x[i]) ** 3 * (y[j] - y[i]) for i, j in combinations(range(40), 2)
        )
        den = sum(w[i] * w[j] * (x[j] - x[i]) ** 4 for i, j in combinations(range(40), 2))
        assert piece.slope[a] == pytest.approx(num / den, rel=1e-9)


# -- arithmetic type -----------------------------------------------------------------


@pytest.mark.parametrize("centred", [True, False])
def test_float32_state_rounds_every_operation_to_float32(centred):
    cfg = EstimatorConfig(dtype=np.float32, centred=centred, min_dt=0.0, n_cap=7.0)
    rng = np.random.default_rng(6)
    temps = rng.uniform(-20.0, 85.0, 25)
    ys = rng.normal(0.0, 1.0, (25, 3))
    est = fill(cfg, temps, ys)
    assert est.state.dtype == np.float32

    f = np.float32
    ref = np.zeros(STATE_LEN, dtype=np.float32)
    origin = f(25.0) if centred else f(0.0)
    for t, y in zip(temps, ys, strict=True):
        t32, y32 = f(t), y.astype(np.float32)
        x = f(t32 - origin)
        x2 = f(x * x)
        x3 = f(x2 * x)
        x4 = f(x3 * x)
        terms = [f(1), x, x2, x3, x4, *y32, *(x * y32), *(x2 * y32), *(x3 * y32)]
        base = PIECE_LEN if t32 >= f(25.0) else 0
        for i, v in enumerate(terms):
            ref[base + i] = f(ref[base + i] + f(v))
        ref[T_LAST] = t32
        if ref[base] >= f(7.0):
            for i in range(PIECE_LEN):
                ref[base + i] = f(ref[base + i] * f(0.9))
    np.testing.assert_array_equal(est.state, ref)
    # float64 accumulation of the same points is measurably different
    est64 = fill(EstimatorConfig(centred=centred, min_dt=0.0, n_cap=7.0), temps, ys)
    assert not np.array_equal(est64.state.astype(np.float32), est.state)


# -- state -----------------------------------------------------------------------


def test_state_round_trip_through_get_set_and_from_state():
    rng = np.random.default_rng(7)
    temps = np.arange(-20.0, 86.0, 1.5)
    ys = line_points(rng, temps, np.array([0.01, 0.02, 0.03]), np.array([0.1, 0.2, 0.3]), 0.01)
    est = fill(EstimatorConfig(), temps, ys, gate=True)
    saved = est.state
    assert saved.shape == (STATE_LEN,)
    assert saved[T_LAST] == temps[-1]

    bank = EstimatorBank(3)
    bank.set_state(2, saved)
    np.testing.assert_array_equal(bank.get_state(2), saved)
    assert bank.fit(2) == est.fit()
    assert math.isnan(bank.get_state(0)[T_LAST])

    again = SensorEstimator.from_state(saved, EstimatorConfig())
    assert again.fit(Model.HINGE) == est.fit(Model.HINGE)
    # the copy is independent: continuing one does not move the other
    again.add(-20.0, [0, 0, 0])
    np.testing.assert_array_equal(est.state, saved)
    saved[0] = 1e6
    assert bank.get_state(2)[0] != 1e6

    empty = SensorEstimator.from_state(empty_state())
    assert not empty.fit().low.solvable and not empty.fit().high.solvable


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros(34),
        np.zeros(36),
        np.zeros((1, 35)),
        np.r_[np.full(34, np.inf), 0.0],
        np.r_[-1.0, np.zeros(34)],
        np.r_[np.zeros(34), np.inf],
    ],
)
def test_set_state_refuses_unusable_states(bad):
    bank = EstimatorBank(1)
    with pytest.raises(EstimatorError):
        bank.set_state(0, bad)
    with pytest.raises(EstimatorError):
        SensorEstimator.from_state(bad)
    assert math.isnan(bank.get_state(0)[T_LAST])  # nothing was stored


def test_misuse_raises_estimator_error():
    assert issubclass(EstimatorError, ProtocolError)
    bank = EstimatorBank(2)
    with pytest.raises(EstimatorError):
        bank.get_state(2)
    with pytest.raises(EstimatorError):
        bank.add(-1, 25.0, [0, 0, 0])
    with pytest.raises(EstimatorError):
        bank.add(0, 25.0, [0, 0])
    with pytest.raises(EstimatorError):
        bank.add(0, float("nan"), [0, 0, 0])
    with pytest.raises(EstimatorError):
        bank.update(np.array([0, 1]), np.array([20.0]), np.zeros((1, 3)))
    with pytest.raises(EstimatorError):
        bank.update(np.array([0.0]), np.array([20.0]), np.zeros((1, 3)))
    with pytest.raises(EstimatorError):
        bank.update(np.array([0, 5]), np.array([20.0, 21.0]), np.zeros((2, 3)))
    with pytest.raises(EstimatorError):
        EstimatorBank(0)
    for kwargs in (
        {"decay": 0.0},
        {"decay": 1.5},
        {"n_cap": 0.0},
        {"min_dt": -1.0},
        {"min_spread": float("nan")},
        {"dtype": np.int32},
        {"dtype": np.float16},
    ):
        with pytest.raises(EstimatorError):
            EstimatorConfig(**kwargs)  # type: ignore[arg-type]
    # the refused calls applied nothing, not even their valid points
    assert bank.state[:, 0].tolist() == [0, 0] and bank.state[:, PIECE_LEN].tolist() == [0, 0]


def test_config_normalises_dtype_spelling():
    assert EstimatorConfig(dtype=np.dtype("float32")) == EstimatorConfig(dtype=np.float32)
    assert EstimatorBank(1, EstimatorConfig(dtype=np.float32)).state.dtype == np.float32


# -- bank vectorisation ------------------------------------------------------------


@SETTINGS
@given(stream=point_stream, cuts=st.lists(st.integers(0, 60), max_size=6), gate=st.booleans())
def test_bank_update_equals_per_point_loop_including_duplicates(stream, cuts, gate):
    boards = np.array([p[0] for p in stream])
    temps = np.array([p[1] for p in stream])
    ys = np.array([[p[2], p[2] * 0.5 - 1.0, -p[2]] for p in stream])
    cfg = EstimatorConfig(n_cap=5.0)  # small cap so decay happens inside batches

    loop = EstimatorBank(4, cfg)
    loop_acc = [
        loop.add(int(b), float(t), y, gate=gate) for b, t, y in zip(boards, temps, ys, strict=True)
    ]

    bank = EstimatorBank(4, cfg)
    edges = sorted({0, len(stream), *[c for c in cuts if c < len(stream)]})
    acc = np.concatenate(
        [
            bank.update(boards[a:b], temps[a:b], ys[a:b], gate=gate)
            for a, b in zip(edges[:-1], edges[1:], strict=True)
        ]
    )
    assert acc.tolist() == loop_acc
    np.testing.assert_array_equal(bank.state, loop.state)

    one_call = EstimatorBank(4, cfg)
    assert one_call.update(boards, temps, ys, gate=gate).tolist() == loop_acc
    np.testing.assert_array_equal(one_call.state, loop.state)


def test_duplicate_board_in_one_call_is_gated_against_the_earlier_point():
    bank = EstimatorBank(2)
    acc = bank.update(
        np.array([0, 0, 1, 0, 1]),
        np.array([20.0, 20.5, 30.0, 21.0, 30.0]),
        np.zeros((5, 3)),
    )
    assert acc.tolist() == [True, False, True, True, False]
    assert bank.state[0, T_LAST] == 21.0 and bank.state[0, 0] == 2
    assert bank.state[1, PIECE_LEN] == 1


def test_empty_update_is_a_no_op():
    bank = EstimatorBank(2)
    assert bank.update(np.array([], dtype=int), np.array([]), np.zeros((0, 3))).shape == (0,)
    assert bank.update([], [], np.zeros((0, 3))).shape == (0,)


def test_fit_all_matches_fit_per_board():
    rng = np.random.default_rng(8)
    bank = EstimatorBank(3, NO_GATE)
    temps = np.arange(-20.0, 86.0, 2.0)
    for b in range(2):  # board 2 stays empty
        ys = line_points(rng, temps, rng.uniform(-0.1, 0.1, 3), rng.uniform(-1, 1, 3), 0.01)
        bank.update(np.full(len(temps), b), temps, ys)
    for model in Model:
        res = bank.fit_all(model)
        assert res["slope"].shape == (3, 2, 3) and res["intercept0"].shape == (3, 2, 3)
        assert res["n"].shape == (3, 2) and res["spread"].shape == (3, 2)
        assert res["solvable"].dtype == bool
        assert res["solvable"].tolist() == [[True, True], [True, True], [False, False]]
        assert np.isnan(res["slope"][2]).all()
        for b in range(3):
            fit = bank.fit(b, model)
            for p, piece in ((LOW, fit.low), (HIGH, fit.high)):
                assert piece.n == res["n"][b, p]
                if piece.solvable:
                    assert piece.slope == tuple(res["slope"][b, p])
                    assert piece.intercept == tuple(res["intercept0"][b, p])


# -- other models -------------------------------------------------------------------


@pytest.mark.parametrize(
    "cfg", [EstimatorConfig(min_dt=0.0), EstimatorConfig(min_dt=0.0, centred=False)]
)
def test_ols_equals_polyfit_per_piece(cfg):
    rng = np.random.default_rng(9)
    temps = rng.uniform(-20.0, 85.0, 80)
    ys = line_points(rng, temps, np.array([0.03, -0.01, 0.08]), np.array([0.4, 1.0, -0.3]), 0.2)
    fit = fill(cfg, temps, ys).fit(Model.OLS)
    assert fit.model is Model.OLS
    for piece, mask in ((fit.low, temps < 25.0), (fit.high, temps >= 25.0)):
        assert piece.slope is not None and piece.intercept is not None
        for a in range(3):
            m, c = np.polyfit(temps[mask], ys[mask, a], 1)
            assert piece.slope[a] == pytest.approx(m, rel=1e-9)
            assert piece.intercept[a] == pytest.approx(c, rel=1e-9)
    # with noise the seed weighting is a different estimator, so it must differ
    assert fit.high.slope != fill(cfg, temps, ys).fit(Model.WEIGHTED).high.slope


def hinge_lstsq(temps: np.ndarray, ys: np.ndarray, bp: float) -> np.ndarray:
    u = temps - bp
    design = np.stack([np.ones_like(u), np.where(u < 0, u, 0.0), np.where(u >= 0, u, 0.0)], 1)
    coef, *_ = np.linalg.lstsq(design, ys, rcond=None)
    return coef  # rows: value at bp, low slope, high slope


@pytest.mark.parametrize(
    "cfg",
    [
        EstimatorConfig(min_dt=0.0),
        EstimatorConfig(min_dt=0.0, t_ref=0.0),  # sums shifted binomially to the breakpoint
        EstimatorConfig(min_dt=0.0, centred=False),
        EstimatorConfig(min_dt=0.0, breakpoint=40.0, t_ref=10.0),
    ],
)
def test_hinge_is_continuous_and_equals_direct_lstsq(cfg):
    rng = np.random.default_rng(10)
    temps = rng.uniform(-20.0, 85.0, 120)
    bp = cfg.breakpoint
    true = np.where(temps[:, None] < bp, 0.02 * (temps[:, None] - bp), 0.05 * (temps[:, None] - bp))
    ys = true + np.array([0.3, -0.2, 1.0]) + rng.normal(0, 0.1, (120, 3))
    fit = fill(cfg, temps, ys).fit(Model.HINGE)
    assert fit.model is Model.HINGE and fit.low.solvable and fit.high.solvable
    assert fit.low.slope is not None and fit.high.slope is not None
    assert fit.low.intercept is not None and fit.high.intercept is not None
    coef = hinge_lstsq(temps, ys, bp)
    for a in range(3):
        at_bp_low = fit.low.slope[a] * bp + fit.low.intercept[a]
        at_bp_high = fit.high.slope[a] * bp + fit.high.intercept[a]
        assert at_bp_low == pytest.approx(at_bp_high, rel=1e-9, abs=1e-9)
        assert at_bp_low == pytest.approx(coef[0, a], rel=1e-8)
        assert fit.low.slope[a] == pytest.approx(coef[1, a], rel=1e-8)
        assert fit.high.slope[a] == pytest.approx(coef[2, a], rel=1e-8)
    # offset() is continuous across the breakpoint
    below, above = fit.offset(bp - 1e-9), fit.offset(bp)
    assert below is not None and above is not None
    np.testing.assert_allclose(below, above, atol=1e-7)


def test_hinge_with_one_usable_piece_is_that_pieces_line():
    rng = np.random.default_rng(11)
    temps = np.linspace(30.0, 80.0, 30)
    ys = line_points(rng, temps, np.array([0.01, 0.02, 0.03]), np.array([1.0, 2.0, 3.0]), 0.05)
    est = fill(NO_GATE, temps, ys)
    est.add(10.0, [0, 0, 0])  # one low point: low piece not solvable
    hinge, ols = est.fit(Model.HINGE), est.fit(Model.OLS)
    assert not hinge.low.solvable and hinge.high == ols.high


# -- compensation ------------------------------------------------------------------


def test_fallback_to_the_other_piece_when_one_is_not_solvable():
    temps = np.linspace(30.0, 80.0, 20)
    slope, icpt = np.array([0.01, -0.02, 0.03]), np.array([0.5, 0.6, 0.7])
    est = fill(
        EstimatorConfig(min_dt=0.0),
        temps,
        line_points(np.random.default_rng(0), temps, slope, icpt),
    )
    est.add(0.0, [9.0, 9.0, 9.0])
    est.add(1.0, [9.0, 9.0, 9.0])  # spread 1 °C < min_spread 2 °C: low not solvable
    fit = est.fit()
    assert fit.low.n == 2 and not fit.low.solvable and fit.low.slope is None
    assert fit.low.spread == pytest.approx(1.0)
    assert fit.piece_for(0.5) is fit.high
    np.testing.assert_allclose(fit.offset(0.5), icpt + slope * 0.5, rtol=1e-12)
    # the same piece is solvable under a looser spread rule
    loose = SensorEstimator.from_state(est.state, EstimatorConfig(min_spread=0.5)).fit()
    assert loose.low.solvable
    np.testing.assert_allclose(loose.offset(0.5), [9.0, 9.0, 9.0], rtol=1e-12)


def test_high_falls_back_to_low_and_nothing_solvable_means_uncompensated():
    est = SensorEstimator(EstimatorConfig(min_dt=0.0))
    measured = (1.0, 2.0, 3.0)
    assert est.fit().offset(30.0) is None
    assert est.correct(30.0, measured) == measured
    for t in (0.0, 10.0, 20.0):
        est.add(t, [0.1 * t, 0.0, -0.1 * t])
    fit = est.fit()
    assert fit.piece_for(60.0) is fit.low
    assert est.correct(60.0, [6.0, 0.0, -6.0]) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


@pytest.mark.parametrize("model", list(Model))
def test_correct_subtracts_the_offset_of_the_routed_piece(model):
    rng = np.random.default_rng(12)
    bank = EstimatorBank(2, NO_GATE)
    temps = rng.uniform(-20.0, 85.0, 60)
    ys = line_points(rng, temps, np.array([0.02, 0.04, -0.06]), np.array([1.0, -1.0, 0.5]), 0.05)
    bank.update(np.ones(60, dtype=int), temps, ys)
    fit = bank.fit(1, model)
    measured = [10.0, 20.0, 30.0]
    for t, piece in ((-5.0, fit.low), (25.0, fit.high), (70.0, fit.high)):
        assert piece.slope is not None and piece.intercept is not None
        expect = [measured[a] - (piece.slope[a] * t + piece.intercept[a]) for a in range(3)]
        assert bank.correct(1, t, measured, model) == pytest.approx(expect, rel=1e-12)
    # the offset at T follows SPEC §8.6: slope*(T - t_ref) + intercept_at_t_ref
    res = bank.fit_all(model)
    intercept_at_ref = res["intercept0"][1, HIGH] + res["slope"][1, HIGH] * 25.0
    np.testing.assert_allclose(
        fit.offset(40.0), res["slope"][1, HIGH] * (40.0 - 25.0) + intercept_at_ref, rtol=1e-12
    )
    assert bank.correct(0, 40.0, measured, model) == tuple(measured)  # empty board


def test_sensor_fit_is_frozen_value():
    fit = SensorEstimator().fit()
    assert isinstance(fit, SensorFit)
    with pytest.raises(AttributeError):
        fit.model = Model.OLS  # type: ignore[misc]
