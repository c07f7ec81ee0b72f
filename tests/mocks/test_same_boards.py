"""The boards are the same boards as before the fleet was made fast and its links honest.

``data/golden_v0.json`` was recorded from commit 151760f (before this work) by
``data/make_golden_v0.py``: the identity and truth of fleet seed 3's boards, and three
boards' sample streams (plain, with bumps, compensated by an NVM record and going out
of its range) for a fixed sequence of simulated times. Today's fleet must give the
same UIDs, serials and truths, and its stream path the same samples bit for bit (the
compensated outputs within the 1 LSB that v1.1's error-feedback rounding moves them); and
a tick of many boards at once (PhysicsBank + form_blocks) the same as each board alone.
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_protocol.messages import Scales
from mocks.board import Board
from mocks.chamber import Profile, SimClock
from mocks.firmware import BoardIdentity, BoardSpec, form_blocks, python_board, raw_samples
from mocks.flash import Flash
from mocks.fleet import DEMO_SECRET, Fleet, FleetConfig
from mocks.physics import BoardPhysics, PhysicsBank, draw_truth

from .conftest import build_record

GOLDEN = json.loads((Path(__file__).parent / "data" / "golden_v0.json").read_text())
KEYS = ("index", "name", "transport", "uid", "serial", "node_id", "truth")


def _fleet_boards(tmp_path: Path, **kw: Any) -> list[dict[str, Any]]:
    cfg = FleetConfig(n_serial=2, n_can=2, seed=3, clock=SimClock(manual=True),
                      can_interface="virtual", can_channel=f"same-{uuid.uuid4().hex[:8]}",
                      rundir=tmp_path, **kw)
    fleet = Fleet(cfg).start(thread=False)
    try:
        return [{k: b.to_dict()[k] for k in KEYS} for b in fleet.boards]
    finally:
        fleet.stop()


def test_fleet_seed_gives_the_same_boards_as_before(tmp_path: Path) -> None:
    assert _fleet_boards(tmp_path / "a") == GOLDEN["fleet_seed3"]
    # link speeds and bus placement change how a board is reached, not which board it is
    again = _fleet_boards(tmp_path / "b", baud=115_200, can_bitrate=1_000_000, can_buses=2)
    strip = [{k: v for k, v in b.items() if k != "node_id"} for b in again]
    assert strip == [{k: v for k, v in b.items() if k != "node_id"}
                     for b in GOLDEN["fleet_seed3"]]


def _board(seed: int, n: int, index: int, *, bump: float = 0.0,
           comp: bool = False) -> Board:
    """Built exactly as data/make_golden_v0.py (and the fleet) builds it."""
    ss = np.random.SeedSequence(seed).spawn(n)[index]
    id_ss, truth_ss, phys_ss, fw_ss, _ = ss.spawn(5)
    ident = BoardIdentity.generate(np.random.default_rng(id_ss), f"IMU-S{index + 1:04d}", 0,
                                   scales=Scales())
    truth = draw_truth(np.random.default_rng(truth_ss), curved=False, bump_rate_per_h=bump)
    src = BoardPhysics(truth, Profile.default(), np.random.default_rng(phys_ss))
    flash = Flash()
    if comp:
        flash.program(0, build_record(ident.uid, 1, truth, t_min=-10.0, t_max=40.0))
    return python_board(BoardSpec(ident, DEMO_SECRET, src, None, np.random.default_rng(fw_ss),
                         flash=flash, truth=truth, sim_t=0.0, now=0.0))


STREAMS = {"plain": (0, {}), "bumps": (1, {"bump": 400.0}), "comp": (2, {"comp": True})}
STEPS = [0.013, 0.2, 0.05, 1.0, 0.31, 0.0, 0.7, 2.5]


@pytest.mark.parametrize("name", sorted(STREAMS))
def test_sample_streams_are_the_same_bit_for_bit(name: str) -> None:
    index, kw = STREAMS[name]
    fw = _board(7, 4, index, **kw)
    got: list[list[Any]] = []
    sim = 0.0
    fw.core.start_stream(20)
    for i, dt in enumerate(STEPS * 2):
        sim += dt
        if i == 9:
            fw.core.start_stream(100)
        got += [[s.seq, s.t_us, s.temp, list(s.gyro), list(s.accel), s.status]
                for s in fw.stream(sim, now=0.0)]
    got += [[s.seq, s.t_us, s.temp, list(s.gyro), list(s.accel), s.status]
            for s in fw.stream(1200.0, now=0.0)]  # far ahead: the backlog limit, OVERRUN
    want = GOLDEN["streams_seed7"][name]
    if name != "comp":
        assert got[:-1980] == want
    else:
        # SPEC v1.1 §8.6 carries each sample's rounding error into the next (error feedback)
        # where v0 rounded each sample alone: the same samples, each output within 1 LSB
        assert [[s[0], s[1], s[2], s[5]] for s in got[:-1980]] == [[s[0], s[1], s[2], s[5]] for s in want]
        diff = np.abs(np.array([s[3] + s[4] for s in got[:-1980]]) - np.array([s[3] + s[4] for s in want]))
        assert diff.max() == 1  # 0 everywhere would mean the v1.1 rule is not in the stream
    if name == "comp":  # what makes this one worth keeping: compensation and its clamp
        statuses = {s[5] for s in got}
        assert {1, 17} <= statuses


def test_many_boards_in_one_step_are_each_board_alone() -> None:
    """The fleet's tick (one PhysicsBank call, one form_blocks call for all boards) gives
    every board exactly what it gives streaming on its own."""
    kinds = [{}, {"bump": 400.0}, {"comp": True}, {}, {"comp": True}]
    alone = [_board(11, 5, i, **kw) for i, kw in enumerate(kinds)]
    together = [_board(11, 5, i, **kw) for i, kw in enumerate(kinds)]
    rates = [20, 50, 100, 7, 33]
    for fws in (alone, together):
        for fw, r in zip(fws, rates, strict=True):
            fw.core.start_stream(r)
    bank = PhysicsBank([fw.source for fw in together])
    assert bank.vectorised
    sim = 0.0
    for step, dt in enumerate(STEPS * 3 + [60.0, 0.4]):
        sim += dt
        expected = [fw.stream(sim, now=0.0) for fw in alone]
        plans = [fw.plan_block(sim, now=0.0) for fw in together]
        which = [i for i, p in enumerate(plans) if p is not None]
        got: list[list[Any]] = [[] for _ in together]
        if which:
            ps = [plans[i] for i in which]
            block = bank.samples(which, [p.t0 for p in ps], [p.dt for p in ps],  # type: ignore[union-attr]
                                 [p.n for p in ps])  # type: ignore[union-attr]
            rows = form_blocks([together[i] for i in which], ps, block.block,  # type: ignore[arg-type]
                               block.starts)
            for j, i in enumerate(which):
                got[i] = raw_samples(rows[block.starts[j]:block.starts[j + 1]])
        assert got == expected, step
    assert [fw.counters.samples for fw in together] == [fw.counters.samples for fw in alone]
