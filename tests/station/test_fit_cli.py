"""`station fit`: the offline re-fit, its JSON contract and its input errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from station.cli import main


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def _csv(tmp_path: Path, accel: bool = True, order: str = "temperature,gx,gy,gz") -> Path:
    rng = np.random.default_rng(3)
    cols = order.split(",") + (["az", "ax", "ay"] if accel else [])
    rows = [",".join(cols)]
    for t in np.arange(-20.0, 86.0, 1.0):
        slope = 0.02 if t < 25 else 0.04
        vals = {
            "temperature": t,
            "gx": 0.3 + slope * (t - 25) + rng.normal(0, 1e-4),
            "gy": -0.1 + 0.5 * slope * (t - 25),
            "gz": 0.05,
            "ax": 0.001 * (t - 25),
            "ay": 0.0,
            "az": 0.002,
        }
        rows.append(",".join(f"{vals[c]:.8f}" for c in cols))
    return _write(tmp_path / "p.csv", "\n".join(rows) + "\n")


def test_json_contract(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _csv(tmp_path, order="gz,temperature,gy,gx")
    assert main(["fit", str(path), "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    doc = json.loads(out)
    assert set(doc) == {"gyro", "accel", "state"}
    low, high = doc["gyro"]["low"], doc["gyro"]["high"]
    assert low["n"] == 45 and high["n"] == 61
    assert low["slope"][0] == pytest.approx(0.02, abs=1e-4)
    assert high["slope"][0] == pytest.approx(0.04, abs=1e-4)
    # intercept is the offset at T = 0 °C of each piece, whatever the state centring
    assert low["intercept"][0] == pytest.approx(0.3 - 0.02 * 25, abs=2e-3)
    assert high["intercept"][0] == pytest.approx(0.3 - 0.04 * 25, abs=2e-3)
    assert doc["accel"]["high"]["slope"][0] == pytest.approx(0.001, abs=1e-9)
    assert len(doc["state"]["gyro"]) == 35 and len(doc["state"]["accel"]) == 35
    assert doc["state"]["gyro"][0] == 45  # N of the low piece leads the layout
    assert doc["state"]["gyro"][34] == 85.0  # t_last


def test_no_accel_columns_and_gate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _csv(tmp_path, accel=False)
    assert main(["fit", str(path), "--json", "--min-dt", "2"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert "accel" not in doc and "accel" not in doc["state"]
    assert doc["gyro"]["low"]["n"] == 23  # -20, -18, ... 24


def test_piece_without_points_is_null(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path / "p.csv", "temperature,gx,gy,gz\n30,1,2,3\n40,2,3,4\n50,3,4,5\n")
    assert main(["fit", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["gyro"]["low"] == {"n": 0, "slope": None, "intercept": None}
    assert doc["gyro"]["high"]["slope"] == pytest.approx([0.1, 0.1, 0.1])


def test_breakpoint_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _csv(tmp_path)
    assert main(["fit", str(path), "--json", "--breakpoint", "0"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["gyro"]["low"]["n"] == 20


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("", ":1: empty file"),
        ("temperature,gx,gy\n1,2,3\n", "missing column 'gz'"),
        ("temperature,gx,gy,gz\n1,2,x,3\n", ":2: column 'gy': not a number"),
        ("temperature,gx,gy,gz\n1,2,3,4\n5,nan,3,4\n", ":3: column 'gx': not finite"),
        ("temperature,gx,gy,gz\n", "no data rows"),
        ("temperature,gx,gy,gz,ax,ay\n1,2,3,4,5,6\n", "column 'az' missing"),
        ("temperature,gx,gy,gz\n1,2,3\n", ":2: column 'gz' is missing"),
    ],
)
def test_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, needle: str
) -> None:
    path = _write(tmp_path / "bad.csv", text)
    assert main(["fit", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert str(path) in err and needle in err


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fit", str(tmp_path / "nope.csv")]) == 2
    assert "cannot open" in capsys.readouterr().err


def test_table_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fit", str(_csv(tmp_path))]) == 0
    out = capsys.readouterr().out
    assert "gyro" in out and "accel" in out and "slope" in out
