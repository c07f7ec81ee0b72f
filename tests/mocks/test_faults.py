"""Fault specs parse exactly or fail naming the item; link faults damage at the stated rates."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocks.errors import ConfigError, FaultSpecError, MockError
from mocks.faults import GARBAGE_BURST_BYTES, FaultConfig, LinkFaults, parse_faults

# -- parse_faults ----------------------------------------------------------------------


def test_empty_spec_is_healthy_boards() -> None:
    assert parse_faults("", 3) == [FaultConfig()] * 3
    assert parse_faults("  ", 2) == [FaultConfig()] * 2
    assert parse_faults("", 0) == []
    assert FaultConfig().healthy and not FaultConfig().link_active


def test_global_and_indexed_items() -> None:
    cfgs = parse_faults("corrupt=0.01, 2:brownout=1 ,1 : slow = 80", 3)
    assert [c.corrupt for c in cfgs] == [0.01] * 3
    assert [c.brownout for c in cfgs] == [0, 0, 1]
    assert [c.slow for c in cfgs] == [0.0, 80.0, 0.0]
    assert isinstance(cfgs[2].brownout, int)
    assert cfgs[0].link_active and not cfgs[0].healthy


def test_later_items_override_earlier() -> None:
    a = parse_faults("drop=0.1,2:drop=0.5", 3)
    assert [c.drop for c in a] == [0.1, 0.1, 0.5]
    b = parse_faults("2:drop=0.5,drop=0.1", 3)
    assert [c.drop for c in b] == [0.1, 0.1, 0.1]
    c = parse_faults("unplug=2,unplug_s=1.5,0:unplug=0", 2)
    assert (c[0].unplug, c[1].unplug, c[0].unplug_s) == (0, 2, 1.5)


def test_every_fault_name_parses() -> None:
    spec = ("corrupt=0.001,drop=0.002,garbage=0.01,unplug=1,unplug_s=2,stall=5,slow=60,"
            "brownout=1,flashfail=2")
    (c,) = parse_faults(spec, 1)
    assert c == FaultConfig(0.001, 0.002, 0.01, 1, 2.0, 5.0, 60.0, 1, 2)
    assert parse_faults(c.to_spec(), 1) == [c]
    assert c.to_dict()["flashfail"] == 2
    assert parse_faults("brownout=2.0", 1)[0].brownout == 2  # whole float is a count


@pytest.mark.parametrize(
    ("spec", "item", "fragment"),
    [
        ("corupt=0.1", "corupt=0.1", "did you mean 'corrupt'"),
        ("drop=0.1,bogus=1", "bogus=1", "unknown fault"),
        ("corrupt=abc", "corrupt=abc", "bad number"),
        ("corrupt=", "corrupt=", "bad number"),
        ("3:drop=0.1", "3:drop=0.1", "out of range"),
        ("-1:drop=0.1", "-1:drop=0.1", "out of range"),
        ("x:drop=0.1", "x:drop=0.1", "not a whole number"),
        ("drop=-0.01", "drop=-0.01", "negative rate"),
        ("garbage=1.5", "garbage=1.5", "rate > 1"),
        ("stall=-1", "stall=-1", "negative duration"),
        ("slow=inf", "slow=inf", "not a finite number"),
        ("corrupt=nan", "corrupt=nan", "not a finite number"),
        ("unplug=1.5", "unplug=1.5", "whole number"),
        ("unplug=-2", "unplug=-2", "negative count"),
        ("drop", "drop", "expected name=value"),
        ("drop=0.1,,corrupt=0.1", "", "empty item"),
    ],
)
def test_bad_items_are_named(spec: str, item: str, fragment: str) -> None:
    with pytest.raises(FaultSpecError) as info:
        parse_faults(spec, 3)
    err = info.value
    assert err.item == item
    assert repr(item) in str(err)
    assert fragment in str(err)
    assert isinstance(err, MockError) and isinstance(err, ValueError)


def test_error_gives_the_position_of_the_item() -> None:
    with pytest.raises(FaultSpecError) as info:
        parse_faults("drop=0.1, corrupt=0.1, drop=2", 1)
    assert info.value.position == 2 and "item 3" in str(info.value)


def test_direct_construction_is_validated_too() -> None:
    with pytest.raises(ConfigError):
        FaultConfig(corrupt=2.0)
    with pytest.raises(ConfigError):
        FaultConfig(unplug=-1)
    with pytest.raises(ConfigError):
        parse_faults("", -1)


_rates = st.sampled_from([0.0, 0.001, 0.25, 1.0])


@settings(max_examples=50, deadline=None)
@given(corrupt=_rates, drop=_rates, unplug=st.integers(0, 5), stall=st.floats(0, 100))
def test_to_spec_round_trips(corrupt: float, drop: float, unplug: int, stall: float) -> None:
    c = FaultConfig(corrupt=corrupt, drop=drop, unplug=unplug, stall=stall)
    assert parse_faults(c.to_spec(), 1) == [c]


# -- LinkFaults ------------------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=10))
def test_zero_config_is_identity(chunks: list[bytes]) -> None:
    lf = LinkFaults(FaultConfig(), np.random.default_rng(0))
    for c in chunks:
        assert lf.outgoing(c) == c
        assert lf.incoming(c) == c
    total = sum(len(c) for c in chunks)
    s = lf.stats
    assert (s.bytes_out, s.bytes_in, s.frames_out) == (total, total, len(chunks))
    assert s.corrupted_out == s.dropped_out == s.garbage_bursts == 0


def _bound(n: int, p: float) -> float:
    return 5 * math.sqrt(n * p * (1 - p))


BIG = bytes(np.random.default_rng(99).integers(0, 256, 1_000_000, dtype=np.uint8))


def test_corrupt_flips_one_bit_per_hit_at_the_rate() -> None:
    p = 0.01
    lf = LinkFaults(FaultConfig(corrupt=p), np.random.default_rng(1))
    out = lf.outgoing(BIG)
    assert len(out) == len(BIG)
    diff = np.frombuffer(out, np.uint8) ^ np.frombuffer(BIG, np.uint8)
    hits = np.flatnonzero(diff)
    assert abs(len(hits) - p * len(BIG)) < _bound(len(BIG), p)
    assert np.all(np.unpackbits(diff[hits][:, None], axis=1).sum(axis=1) == 1)
    assert lf.stats.corrupted_out == len(hits)
    # every bit position gets hit
    assert len(np.unique(diff[hits])) == 8


def test_drop_removes_bytes_at_the_rate_and_keeps_order() -> None:
    p = 0.05
    lf = LinkFaults(FaultConfig(drop=p), np.random.default_rng(2))
    data = bytes(range(256)) * 4000
    out = lf.incoming(data)
    dropped = len(data) - len(out)
    assert abs(dropped - p * len(data)) < _bound(len(data), p)
    assert lf.stats.dropped_in == dropped and lf.stats.dropped_out == 0
    # survivors are a subsequence: consecutive kept bytes increase mod 256 by >= 1
    steps = np.diff(np.frombuffer(out, np.uint8).astype(int)) % 256
    assert np.all(steps >= 1)


def test_garbage_bursts_precede_frames_at_the_rate() -> None:
    p, frames = 0.3, 5000
    lf = LinkFaults(FaultConfig(garbage=p), np.random.default_rng(3))
    frame = b"\x05\x01\x02\x03\x04\x00"
    lengths = []
    for _ in range(frames):
        out = lf.outgoing(frame)
        assert out.endswith(frame)
        if len(out) > len(frame):
            lengths.append(len(out) - len(frame))
    s = lf.stats
    assert s.garbage_bursts == len(lengths) and s.garbage_bytes == sum(lengths)
    assert abs(len(lengths) - p * frames) < _bound(frames, p)
    lo, hi = GARBAGE_BURST_BYTES
    assert min(lengths) >= lo and max(lengths) <= hi
    assert max(lengths) > 50  # the range is used, not just its low end
    # continuation chunks never get garbage, and incoming never does
    lf2 = LinkFaults(FaultConfig(garbage=1.0), np.random.default_rng(4))
    assert lf2.outgoing(frame, frame_boundary=False) == frame
    assert lf2.incoming(frame) == frame
    assert len(lf2.outgoing(frame)) > len(frame)


def test_garbage_can_contain_zero_bytes() -> None:
    lf = LinkFaults(FaultConfig(garbage=1.0), np.random.default_rng(5))
    junk = b"".join(lf.outgoing(b"") for _ in range(200))
    assert b"\x00" in junk


def test_same_seed_same_damage() -> None:
    cfg = FaultConfig(corrupt=0.01, drop=0.01, garbage=0.5)
    a = LinkFaults(cfg, np.random.default_rng(7))
    b = LinkFaults(cfg, np.random.default_rng(7))
    chunks = [BIG[i : i + 1000] for i in range(0, 50_000, 1000)]
    assert [a.outgoing(c) for c in chunks] == [b.outgoing(c) for c in chunks]
    assert a.stats == b.stats
