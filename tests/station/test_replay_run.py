"""The whole station on the real recording (data/recorded/imu_raw_data.csv, vendored with its licence)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from station.api import calibrate
from station.config import load_config
from station.model import Outcome
from station.simulate import free_udp_port

ROOT = Path(__file__).resolve().parents[2]
RECORDING = ROOT / "data" / "recorded" / "imu_raw_data.csv"


@pytest.mark.timeout(240)
def test_station_calibrates_a_board_replaying_the_real_recording(tmp_path: Path) -> None:
    assert RECORDING.exists(), "the vendored recording (data/recorded) is part of the repository"
    cfg = load_config(ROOT / "examples" / "replay.toml")
    cfg = dataclasses.replace(
        cfg,
        station=dataclasses.replace(cfg.station, output_dir=str(tmp_path), plots=False),
        simulate=dataclasses.replace(cfg.simulate, speed=300.0),
        can=dataclasses.replace(cfg.can, port=free_udp_port()),
    )
    run = calibrate(cfg, simulate=1, replay=str(RECORDING))
    (b,) = run.boards
    assert b.outcome == Outcome.PASS, b.reasons
    assert b.nvm.verified and b.points >= 60
    gx_low = b.sensors["gyro"].low.slope[0]  # type: ignore[index]
    gx_high = b.sensors["gyro"].high.slope[0]  # type: ignore[index]
    # the knee of SOURCE.md: gyro x falls below ~25 °C and rises above it
    # (-0.00027 rad/s/°C = -0.0155 dps/°C below; positive above)
    assert -0.02 < gx_low < -0.008
    assert 0.0 < gx_high < 0.03
    # gravity on -z was taken out: accel offsets are small
    assert abs(b.sensors["accel"].low.intercept[2]) < 0.05  # type: ignore[index]

