"""Config: defaults validate, the sample file round-trips, bad keys name key and line."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from station.config import Config, defaults_toml, load_config
from station.errors import ConfigError


def test_defaults_toml_round_trips(tmp_path: Path) -> None:
    text = defaults_toml()
    tomllib.loads(text)
    p = tmp_path / "s.toml"
    p.write_text(text)
    assert load_config(p) == Config()


def test_shipped_sample_is_current() -> None:
    sample = Path(__file__).resolve().parents[2] / "station.sample.toml"
    assert sample.read_text() == defaults_toml()


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[estimator]\nbreakpoint = 25\n", ":2: unknown key 'estimator.breakpoint'"),
        ("[estimator]\n\nmodel = 'cubic'\n", ":3: estimator.model"),
        ("[stream]\nrate_hz = 'fast'\n", ":2: stream.rate_hz: expected an integer"),
        ("[fixture]\ngravity_g = [0, 0, 2]\n", "fixture.gravity_g: must be a unit vector"),
        ("[limits.gyro]\nslope_min = [0.1, 0.1]\n", "expected 3 values"),
        ("[nope]\n", "unknown key 'nope'"),
        ("[estimator\n", "not valid TOML"),
    ],
)
def test_bad_values_name_key_and_line(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    assert needle in str(info.value)
    assert str(p) in str(info.value)
