"""The chamber profile is the shared truth of every simulated run; SimClock paces it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocks.chamber import Profile, Segment, SimClock
from mocks.errors import ConfigError, MockError, ProfileError, UsageError

DEFAULT_TOML = """\
# the station's reference sweep
start_c = 25

[[segment]]
ramp = -20
rate = 3

[[segment]]
soak = 600

[[segment]]
ramp = 85
rate = 2

[[segment]]
soak = 600
"""


# -- Profile ---------------------------------------------------------------------------


def test_default_profile_covers_the_design_range_in_about_90_minutes() -> None:
    p = Profile.default()
    assert p.temperature_range == (-20.0, 85.0)
    assert p.duration_s == pytest.approx(87.5 * 60)
    times, temps = p.knots
    assert list(times) == [0.0, 900.0, 1500.0, 4650.0, 5250.0]
    assert list(temps) == [25.0, -20.0, -20.0, 85.0, 85.0]


@pytest.mark.parametrize(
    ("t", "expected"),
    [
        (-100.0, 25.0),  # before start: held at start_c
        (0.0, 25.0),
        (450.0, 2.5),  # halfway down the 3 °C/min ramp
        (900.0, -20.0),
        (1200.0, -20.0),  # soak
        (1500.0 + 30 * 60, 40.0),  # 30 min into the 2 °C/min ramp
        (4650.0, 85.0),
        (5000.0, 85.0),
        (1e7, 85.0),  # after the end: held
    ],
)
def test_default_profile_values(t: float, expected: float) -> None:
    assert Profile.default().temperature(t) == pytest.approx(expected, abs=1e-9)


def test_temperature_is_vectorised_and_keeps_shape() -> None:
    p = Profile.default()
    t = np.array([[0.0, 450.0], [900.0, 4650.0]])
    out = p.temperature(t)
    assert isinstance(out, np.ndarray) and out.shape == (2, 2)
    np.testing.assert_allclose(out, [[25.0, 2.5], [-20.0, 85.0]])
    scalar = p.temperature(450.0)
    assert isinstance(scalar, float)
    np.testing.assert_allclose(p.temperature([0.0, 450.0]), [25.0, 2.5])


@settings(max_examples=50, deadline=None)
@given(st.floats(-1e4, 1e4), st.floats(0.01, 100.0))
def test_profile_never_leaves_its_range_nor_exceeds_its_rate(t: float, dt: float) -> None:
    p = Profile.default()
    lo, hi = p.temperature_range
    a, b = p.temperature(t), p.temperature(t + dt)
    assert lo <= a <= hi
    assert abs(b - a) <= 3.0 / 60.0 * dt + 1e-9  # the steepest segment is 3 °C/min


def test_ramp_by_duration_and_a_step() -> None:
    p = Profile(10.0, (Segment("ramp", 30.0, None, 100.0), Segment.soak(50.0),
                       Segment("ramp", 0.0, None, 0.0), Segment.soak(10.0)))
    assert p.temperature(50.0) == pytest.approx(20.0)
    assert p.temperature(120.0) == pytest.approx(30.0)
    assert p.temperature(149.999) == pytest.approx(30.0)
    assert p.temperature(150.0) == pytest.approx(0.0)  # the value after the step
    assert p.duration_s == pytest.approx(160.0)


def test_ramp_length_follows_the_temperature_it_starts_from() -> None:
    p = Profile(20.0, (Segment.ramp(20.0, 1.0), Segment.ramp(26.0, 2.0)))
    assert p.duration_s == pytest.approx(180.0)  # first ramp has nothing to do


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kind": "ramp", "target": 10.0},  # no rate, no duration
        {"kind": "ramp", "target": 10.0, "rate_c_per_min": 1.0, "duration_s": 5.0},
        {"kind": "ramp", "target": 10.0, "rate_c_per_min": -1.0},
        {"kind": "ramp", "target": 10.0, "rate_c_per_min": 0.0},
        {"kind": "ramp", "target": float("nan"), "rate_c_per_min": 1.0},
        {"kind": "soak", "duration_s": -1.0},
        {"kind": "soak", "target": 5.0, "duration_s": 1.0},
        {"kind": "hold", "duration_s": 1.0},
    ],
)
def test_bad_segments_are_refused(kwargs: dict[str, object]) -> None:
    with pytest.raises(ProfileError):
        Segment(**kwargs)  # type: ignore[arg-type]


def test_profile_error_is_a_mock_error_and_a_value_error() -> None:
    with pytest.raises(MockError):
        Profile(float("inf"), ())
    with pytest.raises(ValueError):
        Profile(float("inf"), ())


def test_from_file_reads_the_default_profile(tmp_path: Path) -> None:
    f = tmp_path / "sweep.toml"
    f.write_text(DEFAULT_TOML, encoding="utf-8")
    assert Profile.from_file(f) == Profile.default()


def test_from_file_accepts_ramp_by_duration(tmp_path: Path) -> None:
    f = tmp_path / "p.toml"
    f.write_text("start_c = 0\n[[segment]]\nramp = 10\nduration = 60\n", encoding="utf-8")
    assert Profile.from_file(f).temperature(30.0) == pytest.approx(5.0)


@pytest.mark.parametrize(
    ("text", "key", "line", "fragment"),
    [
        (DEFAULT_TOML.replace("rate = 2", 'rate = "fast"'), "segment[3].rate", 13, "number"),
        (DEFAULT_TOML.replace("rate = 2", "rat = 2"), "segment[3].rat", 13, "unknown key"),
        (DEFAULT_TOML.replace("rate = 2", "rate = -2"), "segment[3].rate", 13, "> 0"),
        (DEFAULT_TOML.replace("rate = 3\n", ""), "segment[1].rate", 4, "exactly one"),
        (DEFAULT_TOML.replace("soak = 600", "soak = 600\nrate = 1", 1), "segment[2].rate",
         10, "soak takes no"),
        (DEFAULT_TOML.replace("soak = 600", "hold = 600", 1), "segment[2].hold", 9,
         "unknown key"),
        (DEFAULT_TOML.replace("start_c = 25", "start = 25"), "start", 2, "unknown top-level"),
        (DEFAULT_TOML.replace("start_c = 25", "start_c = true"), "start_c", 2, "number"),
        ("start_c = 25\n", "segment", None, "at least one"),
    ],
)
def test_from_file_errors_name_key_and_line(
    tmp_path: Path, text: str, key: str, line: int | None, fragment: str
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(ProfileError) as info:
        Profile.from_file(f)
    err = info.value
    assert err.key == key
    assert err.line == line
    assert key in str(err) and fragment in str(err) and str(f) in str(err)


def test_from_file_reports_toml_syntax_errors_with_line(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("start_c = 25\n[[segment\nramp = 1\n", encoding="utf-8")
    with pytest.raises(ProfileError) as info:
        Profile.from_file(f)
    assert info.value.line == 2


def test_from_file_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="cannot read"):
        Profile.from_file(tmp_path / "nope.toml")


# -- SimClock --------------------------------------------------------------------------


def test_manual_clock_moves_only_on_advance() -> None:
    clock = SimClock(manual=True)
    assert clock.now() == 0.0
    assert clock.advance(1.5) == 1.5
    assert clock.advance(0.25) == 1.75
    assert clock.now() == 1.75
    assert clock.real_seconds(1.0) == float("inf")


def test_manual_clock_refuses_bad_use() -> None:
    clock = SimClock(manual=True, start_s=10.0)
    with pytest.raises(ConfigError):
        clock.advance(-1.0)
    clock.pause()
    with pytest.raises(UsageError):
        clock.advance(1.0)
    clock.resume()
    assert clock.advance(1.0) == 11.0
    with pytest.raises(UsageError):
        SimClock().advance(1.0)
    with pytest.raises(ConfigError):
        SimClock(speed=0.0)


class FakeMonotonic:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_real_clock_runs_speed_times_faster_and_pauses() -> None:
    real = FakeMonotonic()
    clock = SimClock(speed=60.0, real_clock=real)
    real.t += 2.0
    assert clock.now() == pytest.approx(120.0)
    clock.pause()
    real.t += 100.0
    assert clock.now() == pytest.approx(120.0)
    assert clock.paused
    clock.resume()
    real.t += 1.0
    assert clock.now() == pytest.approx(180.0)
    clock.set_speed(1.0)
    assert clock.now() == pytest.approx(180.0)  # no jump
    real.t += 5.0
    assert clock.now() == pytest.approx(185.0)
    assert clock.real_seconds(10.0) == pytest.approx(10.0)
