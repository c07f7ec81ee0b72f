"""A station starved on purpose never turns a good board into a FAIL (issue 19).

The boards here are good (in limits, whole sweeps); what goes wrong is the station's own:
its pump sleeps between rounds. (The CPU hog is in test_scale.py.) Each board
must end PASS, or ERROR with a reason about the station's data, never FAIL: a FAIL
scraps a board on the line.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pytest

from station.api import calibrate
from station.config import Config
from station.model import Outcome, RunResult
from station.run.pump import Pump
from tests.station.sweep_config import short_sweep_config

#: what a board ended ERROR for may only be the station's trouble
HOST_REASONS = ("integrity:", "lost", "link", "timeout", "no valid response", "stream")


def _config(tmp_path: Path) -> Config:
    return short_sweep_config(tmp_path)


def _no_fail(run: RunResult) -> None:
    for b in run.boards:
        assert b.outcome != Outcome.FAIL, (b.board, b.reasons)
        if b.outcome == Outcome.ERROR:
            assert any(k in " ".join(b.reasons) for k in HOST_REASONS), (b.board, b.reasons)
        else:
            assert b.outcome == Outcome.PASS and b.nvm.verified, (b.board, b.outcome, b.reasons)


@pytest.mark.timeout(300)
def test_a_pump_that_sleeps_never_fails_a_good_board(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    real = Pump.pump_once
    rounds = {"n": 0}

    def sleepy(self: Pump) -> None:
        rounds["n"] += 1
        if rounds["n"] % 10 == 0:
            time.sleep(1.0)  # at x150: 2.5 simulated minutes without a pump round
        real(self)

    monkeypatch.setattr(Pump, "pump_once", sleepy)
    run = calibrate(_config(tmp_path), simulate=2, simulate_can=1, seed=7, operator="op", lot="S1")
    assert rounds["n"] > 20 and len(run.boards) == 3
    _no_fail(run)


@pytest.mark.timeout(120)
def test_a_bus_socket_with_a_tiny_receive_buffer_never_fails_a_good_board(tmp_path: Path) -> None:
    """8 KiB asked (the kernel doubles it: ~16 datagrams, under 10 ms of two boards' frames):
    the kernel drops frames whenever the bus's reader is late, the sequence numbers show the
    samples the station lost, and the boards end ERROR with that figure, never FAIL."""
    cfg = _config(tmp_path)
    cfg = dataclasses.replace(cfg, can=dataclasses.replace(cfg.can, receive_buffer=8 << 10))
    run = calibrate(cfg, simulate=0, simulate_can=2, seed=7, operator="op", lot="S2")
    assert len(run.boards) == 2
    _no_fail(run)
    lost = [b.stats["window_lost"] for b in run.boards]
    assert sum(lost) > 0, lost  # the buffer really starved the station
