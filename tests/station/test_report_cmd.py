"""`station report` through its registered parser: table, json, csv, filters, errors."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
from pathlib import Path

import pytest

from station.cli import report as report_cmd
from station.errors import InputError
from station.model import Step
from station.store import RecordStore
from tests.station import samples as S  # noqa: E402


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="station")
    sub = parser.add_subparsers(dest="command", required=True)
    report_cmd.register(sub)
    return parser


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    args = _parser().parse_args(argv)
    code = args.func(args)
    return code, capsys.readouterr().out


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = tmp_path / "station.db"
    with RecordStore(path) as store:
        S.store_sample_run(store, S.sample_run("run-old"))
        S.store_sample_run(store, S.sample_run("run-new"))
        # a third, crashed run: one board mid-collection, no result
        info = S.sample_info("run-crashed")
        store.start_run(info)
        store.add_board(info.run_id, 0, "socket://x", "serial", "u9", "SN-9", "1.0")
        store.set_step(info.run_id, 0, Step.COLLECT.value)
    return path


def test_table_latest(db: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out = _run(["report", "--db", str(db), "--run", "run-new"], capsys)
    assert code == 0
    lines = out.splitlines()
    assert lines[0].startswith("run run-new") and "lot LOT-7" in lines[0]
    assert lines[1].split()[:5] == ["board", "serial", "uid", "transport", "outcome"]
    assert len(lines) == 4
    assert "SN-0001" in lines[2] and "pass" in lines[2] and "verified seq 4" in lines[2]
    assert "0.0011" in lines[2]  # gyro residual rms
    assert "SN-0002" in lines[3] and "fail" in lines[3] and "slope gyro.high.x" in lines[3]
    assert "not written" in lines[3]


def test_default_is_latest_run_even_unfinished(
    db: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out = _run(["report", "--db", str(db)], capsys)
    assert code == 0
    assert out.startswith("run run-crashed") and "not ended" in out
    assert "SN-9" in out and "aborted" in out and "last step: collect" in out


def test_json(db: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out = _run(["report", "--db", str(db), "--run", "run-old", "--format", "json"], capsys)
    assert code == 0
    doc = json.loads(out)
    assert doc["run_id"] == "run-old"
    assert [d["serial"] for d in doc["devices"]] == ["SN-0001", "SN-0002"]


def test_csv_with_serial_filter(db: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["report", "--db", str(db), "--run", "run-old", "--serial", "SN-0002", "--format", "csv"]
    code, out = _run(argv, capsys)
    assert code == 0
    rows = list(csv.DictReader(io.StringIO(out)))
    assert len(rows) == 38 and {r["serial"] for r in rows} == {"SN-0002"}


def test_serial_filter_table(db: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out = _run(["report", "--db", str(db), "--run", "run-new", "--serial", "SN-0001"], capsys)
    assert code == 0 and len(out.splitlines()) == 3 and "SN-0002" not in out


def test_marginal_flag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = S.sample_run("m")
    ok = dataclasses.replace(run.boards[0], marginal=True)
    with RecordStore(tmp_path / "m.db") as store:
        S.store_sample_run(store, dataclasses.replace(run, boards=(ok,)))
    _, out = _run(["report", "--db", str(tmp_path / "m.db")], capsys)
    assert "pass*" in out and "marginal" in out.splitlines()[-1]


def test_errors(db: Path, tmp_path: Path) -> None:
    parser = _parser()
    with pytest.raises(InputError, match="no run 'nope'.*run-new"):
        args = parser.parse_args(["report", "--db", str(db), "--run", "nope"])
        args.func(args)
    with pytest.raises(InputError, match="no board with serial 'SN-X'"):
        args = parser.parse_args(
            ["report", "--db", str(db), "--run", "run-new", "--serial", "SN-X"]
        )
        args.func(args)
    missing = tmp_path / "missing.db"
    with pytest.raises(InputError, match="no such database"):
        args = parser.parse_args(["report", "--db", str(missing)])
        args.func(args)
    assert not missing.exists()  # a report never creates a database
    junk = tmp_path / "junk.db"
    junk.write_text("not a database at all" * 50)
    with pytest.raises(InputError, match="station database"):
        args = parser.parse_args(["report", "--db", str(junk)])
        args.func(args)
    empty = tmp_path / "empty.db"
    RecordStore(empty).close()
    with pytest.raises(InputError, match="no runs"):
        args = parser.parse_args(["report", "--db", str(empty)])
        args.func(args)


def test_required_db_and_format_choices(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        _parser().parse_args(["report"])
    with pytest.raises(SystemExit):
        _parser().parse_args(["report", "--db", "x", "--format", "xml"])
    capsys.readouterr()
