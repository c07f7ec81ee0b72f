"""Replaying the real recording, and refusing files that cannot be replayed."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from mocks.errors import ConfigError, ReplayError
from mocks.physics import SampleSource
from mocks.replay import STANDARD_GRAVITY, ColumnMap, ReplayConfig, ReplaySource

# The real recording, vendored into the repository with its licence (data/recorded/SOURCE.md).
RECORDING = Path(__file__).resolve().parents[2] / "data/recorded/imu_raw_data.csv"

RAD = 180.0 / math.pi


@pytest.fixture(scope="module")
def rec() -> ReplaySource:
    # the recording is part of the repository: its absence is a failure, never a skip
    assert RECORDING.exists(), f"{RECORDING} missing"
    return ReplaySource(ReplayConfig(RECORDING))


@pytest.fixture(scope="module")
def rows() -> list[dict[str, str]]:
    # the recording is part of the repository: its absence is a failure, never a skip
    assert RECORDING.exists(), f"{RECORDING} missing"
    with RECORDING.open(newline="") as f:
        return list(csv.DictReader(f, delimiter="\t"))


def converted(row: dict[str, str]) -> tuple[float, np.ndarray, np.ndarray]:
    gyro = np.array([float(row[f"imu.gyro.{a}"]) for a in "xyz"]) * RAD
    accel = np.array([float(row[f"imu.acc.{a}"]) for a in "xyz"]) / STANDARD_GRAVITY
    return float(row["imu.temperature"]), gyro, accel


# -- the real recording ----------------------------------------------------------------


def test_loads_the_recording(rec: ReplaySource, rows: list[dict[str, str]]) -> None:
    assert isinstance(rec, SampleSource)
    assert rec.n_rows == len(rows) == 8400
    span_us = int(rows[-1]["timestamp"]) - int(rows[0]["timestamp"])
    assert rec.duration_s == pytest.approx(span_us * 1e-6)
    assert 70 * 60 < rec.duration_s < 72 * 60
    lo, hi = rec.recorded.temp_c.min(), rec.recorded.temp_c.max()
    assert lo < -15 and hi > 70  # the sweep SOURCE.md describes


def test_value_at_zero_is_the_first_row_in_dps_and_g(
    rec: ReplaySource, rows: list[dict[str, str]]
) -> None:
    temp, gyro, accel = converted(rows[0])
    blk = rec.samples(0.0, 0.01, 1)
    assert blk.t_s[0] == 0.0
    assert blk.temp_c[0] == pytest.approx(temp)
    np.testing.assert_allclose(blk.gyro_dps[0], gyro, rtol=1e-12)
    np.testing.assert_allclose(blk.accel_g[0], accel, rtol=1e-12)
    assert gyro[0] == pytest.approx(-2.699, abs=1e-3)  # -0.0471 rad/s
    assert not blk.moving.any()


def test_interpolates_linearly_between_rows(
    rec: ReplaySource, rows: list[dict[str, str]]
) -> None:
    i = 1000
    t_i = (int(rows[i]["timestamp"]) - int(rows[0]["timestamp"])) * 1e-6
    t_j = (int(rows[i + 1]["timestamp"]) - int(rows[0]["timestamp"])) * 1e-6
    (ti, gi, ai), (tj, gj, aj) = converted(rows[i]), converted(rows[i + 1])
    w = 0.25
    blk = rec.samples(t_i + w * (t_j - t_i), 1.0, 1)
    assert blk.temp_c[0] == pytest.approx(ti + w * (tj - ti))
    np.testing.assert_allclose(blk.gyro_dps[0], gi + w * (gj - gi), rtol=1e-9)
    np.testing.assert_allclose(blk.accel_g[0], ai + w * (aj - ai), rtol=1e-9)


def test_holds_the_last_row_past_the_end(rec: ReplaySource, rows: list[dict[str, str]]) -> None:
    temp, gyro, _ = converted(rows[-1])
    end = rec.duration_s
    blk = rec.samples(end - 1.0, 10.0, 5)
    assert blk.temp_c[-1] == pytest.approx(temp)
    np.testing.assert_allclose(blk.gyro_dps[1:], np.tile(gyro, (4, 1)), rtol=1e-12)
    assert not rec.finished(end)
    assert rec.finished(end + 0.001)
    first_temp, _, _ = converted(rows[0])
    assert rec.samples(-5.0, 1.0, 1).temp_c[0] == pytest.approx(first_temp)


def test_recommended_gravity_is_minus_z(rec: ReplaySource) -> None:
    assert rec.recommended_gravity == (0.0, 0.0, -1.0)
    mx, my, mz = rec.mean_accel_g
    assert -1.0 < mz < -0.95 and abs(mx) < 0.05 and abs(my) < 0.05


def test_loop_repeats_the_file() -> None:
    src = ReplaySource(ReplayConfig(RECORDING, loop=True))
    a = src.samples(100.0, 0.5, 10)
    b = src.samples(100.0 + src.duration_s, 0.5, 10)
    np.testing.assert_allclose(a.gyro_dps, b.gyro_dps, atol=1e-6)
    assert not src.finished(10 * src.duration_s)


def test_replay_is_noise_free_and_stateless(rec: ReplaySource) -> None:
    a = rec.samples(500.0, 0.01, 100)
    rec.samples(3000.0, 0.01, 100)
    b = rec.samples(500.0, 0.01, 100)  # going back in time is fine for a replay
    np.testing.assert_array_equal(a.gyro_dps, b.gyro_dps)


# -- other files -----------------------------------------------------------------------


def write(tmp_path: Path, text: str, name: str = "rec.csv") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


SMALL = "t,T,gx,gy,gz,ax,ay,az\n0,20,1,2,3,0,0,1\n2,22,3,4,5,0,0,1\n"
SMALL_COLUMNS = ColumnMap("t", "T", "gx", "gy", "gz", "ax", "ay", "az")


def test_comma_file_with_dps_g_seconds(tmp_path: Path) -> None:
    cfg = ReplayConfig(write(tmp_path, SMALL), columns=SMALL_COLUMNS, gyro_unit="dps",
                       accel_unit="g", time_unit="s")
    src = ReplaySource(cfg)
    assert src.duration_s == 2.0
    blk = src.samples(0.0, 0.5, 5)
    np.testing.assert_allclose(blk.temp_c, [20, 20.5, 21, 21.5, 22])
    np.testing.assert_allclose(blk.gyro_dps[2], [2, 3, 4])
    assert src.recommended_gravity == (0.0, 0.0, 1.0)


def test_headerless_file_by_index_in_ms(tmp_path: Path) -> None:
    cfg = ReplayConfig(write(tmp_path, "0\t1\t2\t3\t4\t5\t6\t7\n500\t1\t2\t3\t4\t5\t6\t7\n"),
                       columns=ColumnMap(0, 1, 2, 3, 4, 5, 6, 7), has_header=False,
                       gyro_unit="dps", accel_unit="g", time_unit="ms")
    assert ReplaySource(cfg).duration_s == pytest.approx(0.5)


def test_bad_accel_unit_shows_in_recommended_gravity(tmp_path: Path) -> None:
    cfg = ReplayConfig(write(tmp_path, SMALL), columns=SMALL_COLUMNS, gyro_unit="dps",
                       time_unit="s")  # accel says m/s2 but the file is in g
    with pytest.raises(ReplayError, match="accel_unit"):
        _ = ReplaySource(cfg).recommended_gravity


@pytest.mark.parametrize(
    ("text", "line", "column", "fragment"),
    [
        (SMALL.replace("gx,", "gyro_x,"), 1, "gx", "no column named"),
        (SMALL.replace("2,22,3", "2,hot,3"), 3, "T", "not a number"),
        (SMALL.replace("2,22,3", "2,nan,3"), 3, "T", "finite"),
        (SMALL.replace(",0,0,1\n2", ",0,0\n2"), 2, None, "expected 8 fields"),
        (SMALL.replace("\n2,", "\n0,"), 3, "t", "not after"),
        (SMALL.replace("\n2,", "\nx,"), 3, "t", "timestamp is not a number"),
        ("t,T,gx,gy,gz,ax,ay,az\n", 1, None, "no data rows"),
        ("t T gx\n1 2 3\n", 1, None, "delimiter"),
    ],
)
def test_bad_files_name_line_and_column(
    tmp_path: Path, text: str, line: int, column: str | None, fragment: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ReplayError) as info:
        ReplaySource(ReplayConfig(path, columns=SMALL_COLUMNS))
    err = info.value
    assert (err.line, err.column) == (line, column)
    assert fragment in str(err) and str(path) in str(err)


def test_empty_missing_and_binary_files(tmp_path: Path) -> None:
    with pytest.raises(ReplayError, match="empty"):
        ReplaySource(write(tmp_path, "\n\n"))
    with pytest.raises(ReplayError, match="cannot read"):
        ReplaySource(tmp_path / "nope.csv")
    p = tmp_path / "bin.csv"
    p.write_bytes(b"t,T\n\xff\xfe\n")
    with pytest.raises(ReplayError) as info:
        ReplaySource(p)
    assert info.value.line == 2


def test_bad_config_values() -> None:
    with pytest.raises(ConfigError):
        ReplayConfig(Path("x"), gyro_unit="deg")  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        ReplayConfig(Path("x"), delimiter="ab")
    with pytest.raises(ConfigError):
        ReplayConfig(Path("x"), has_header=False)  # named columns need a header
