"""A board the station's own trouble spoilt is retried on its own; aborts say who stopped them.

In process, through the engine's link factory (tests/station/test_run.py's fake boards):
the simulator's lag is a function the test turns, so the first attempt's data is not
proven whole (`integrity.max_simulator_lag_s`) and the board ends ERROR with the figure;
the engine then runs it again while the sweep still has room, and the record keeps both
attempts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_protocol.demo import DEMO_SECRET
from station.config import Config
from station.model import BoardResult, Outcome, Step, Target, Transport
from station.run.engine import Engine
from station.run.stop import signal_reason
from tests.station.test_run import FakeBoard, FakeLink, FakeRun, RampSource, fast_config, run_board

#: one leg of the triangle sweep, board s (-20 -> 85 °C at 1/30 °C/s)
LEG_S = 105 * 30.0


class TriangleSource(RampSource):
    """A chamber that sweeps up and down again and again (a retry finds a sweep to collect)."""

    def temperature(self, t: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        phase = np.mod(t, 2 * LEG_S)
        up = np.minimum(phase, 2 * LEG_S - phase)
        return self.t_start + self.rate * up


class Sink:
    """A record store that keeps every result it is given (each attempt's)."""

    def __init__(self) -> None:
        self.results: list[BoardResult] = []

    def __getattr__(self, name: str) -> Any:
        if name == "save_result":
            return lambda run_id, result: self.results.append(result)
        return lambda *a, **k: None


def _config(retries: int = 1) -> Config:
    cfg = fast_config()
    return dataclasses.replace(cfg, integrity=dataclasses.replace(cfg.integrity, retries=retries))


def _engine(cfg: Config, sweep_end_s: float | None, lag: Callable[[Engine], float],
            sink: Sink) -> tuple[Engine, list[str]]:
    board = FakeBoard(source=TriangleSource())
    events: list[str] = []
    eng = Engine(cfg, [Target(Transport.SERIAL, url="fake://board0")], secret=lambda: DEMO_SECRET,
                 store=sink, link_factory=lambda t: FakeLink(board), sweep_end_s=sweep_end_s,
                 lag_s=lambda: lag(eng), on_event=lambda b, level, msg: events.append(msg))
    eng.pump.interval_s = 0.001
    return eng, events


def test_a_board_whose_data_the_simulator_spoilt_is_retried_and_both_attempts_are_kept() -> None:
    sink = Sink()
    # the fleet runs 5 s late while the first attempt collects; the retry's data is whole
    eng, events = _engine(_config(), 4 * LEG_S, lambda e: 5.0 if e.runners[0].attempt == 1 else 0.0,
                          sink)
    eng.start()
    try:
        assert eng.wait(60)
    finally:
        eng.close()
    first, last = sink.results
    assert first.outcome == Outcome.ERROR and first.failed_step == "judge"
    assert first.reasons[0].startswith("integrity: the simulator ran up to 5.00 s behind"), first.reasons
    assert first.stats["attempt"] == 1 and first.stats["simulator_lag_ms"] == 5000
    assert last.outcome == Outcome.PASS and last.nvm.verified, last.reasons
    assert last.stats["attempt"] == 2 and last.stats["simulator_lag_ms"] == 0
    assert eng.result().boards == (last,) and eng.runners[0].attempt == 2
    assert any(e.startswith("automatic retry 1 of 1 (integrity.retries): the station's data was"
                            " not whole: integrity: the simulator ran") for e in events), events


def test_no_automatic_retry_when_none_is_left_or_the_sweep_cannot_be_seen() -> None:
    for cfg, sweep_end, why in (
        (_config(retries=1), None, "no automatic retry: no programmed sweep and no driven chamber"),
        (_config(retries=0), 4 * LEG_S, None),
        (_config(retries=1), LEG_S, "no automatic retry: the chamber sweep has "),
    ):
        sink = Sink()
        eng, events = _engine(cfg, sweep_end, lambda e: 5.0, sink)
        eng.start()
        try:
            assert eng.wait(60)
        finally:
            eng.close()
        (only,) = sink.results
        assert only.outcome == Outcome.ERROR and only.reasons[0].startswith("integrity: the simulator")
        assert eng.runners[0].attempt == 1 and not any("automatic retry" in e for e in events[:-1])
        if why is not None:
            assert any(e.startswith(why) for e in events), events


def test_a_board_stopped_by_a_signal_says_which() -> None:
    ctx = FakeRun(fast_config(), FakeBoard())
    ctx.abort_at = Step.COLLECT
    ctx.abort_why = signal_reason(15)
    res = run_board(ctx)
    assert res.outcome == Outcome.ABORTED and res.reasons == ("aborted: SIGTERM received",)


def test_the_engine_keeps_the_first_reason_it_was_aborted_for() -> None:
    eng, _ = _engine(_config(), None, lambda e: 0.0, Sink())
    eng.abort(signal_reason(1))
    eng.abort()  # the finish that follows a signal aborts again, as the operator's default
    assert eng.abort_reason == "aborted: SIGHUP received"
