"""Retrying one board: the others are untouched, and points survive an NVM failure."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from station.api import DEMO_SECRET_HEX
from station.config import load_config
from station.model import Outcome
from station.run.engine import Engine
from station.simulate import free_udp_port, start_fleet

PROFILE = str(Path(__file__).resolve().parents[1] / "data" / "short_profile.toml")


@pytest.mark.timeout(240)
def test_retry_after_a_failed_commit_keeps_the_points_and_passes() -> None:
    cfg = load_config(None)
    cfg = dataclasses.replace(
        cfg,
        simulate=dataclasses.replace(cfg.simulate, profile=PROFILE, speed=150.0),
        can=dataclasses.replace(cfg.can, port=free_udp_port()),
        stream=dataclasses.replace(cfg.stream, rate_hz=5),
        retries=dataclasses.replace(cfg.retries, transaction=1),
        completion=dataclasses.replace(cfg.completion, min_span_high_c=35.0),
    )
    fleet = start_fleet(cfg, serial=2, can=0, seed=4, faults="1:flashfail=1")
    engine = Engine(cfg, fleet.targets, secret=lambda: bytes.fromhex(DEMO_SECRET_HEX),
                    sweep_end_s=fleet.sweep_end_s)
    try:
        engine.start()
        assert engine.wait(180)
        first = {r.index: r.result for r in engine.runners}
        assert first[0] is not None and first[0].outcome == Outcome.PASS
        assert first[1] is not None and first[1].outcome == Outcome.ERROR
        assert first[1].failed_step == "commit"
        points_before = list(engine.runners[1].points())
        assert engine.retry_board(1)
        assert engine.wait(120)
        again = engine.runners[1].result
        assert again is not None and again.outcome == Outcome.PASS, again.reasons
        assert again.nvm.verified
        # the retry reused every point; the passed board was not run again
        assert engine.runners[1].points()[: len(points_before)] == points_before
        assert engine.runners[0].result is first[0]
    finally:
        engine.close()
        fleet.stop()
