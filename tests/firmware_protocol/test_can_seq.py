"""SPEC §4 (v1.1): CAN's 8-bit seq unwrapped with t_us and the stream rate.

The gaps of issue 11 (2,335 and 3,752 samples, seen as 8-bit steps of 31 and 168) must
come out as what they were; a gap of exactly 256 samples (8-bit step 0) is a gap, not a
duplicate; a real duplicate is dropped.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_protocol.errors import MessageError
from firmware_protocol.messages import CanSeqUnwrapper

RATE = 100.0


def stream(steps: list[int], start: int = 17, jitter_us: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices advancing by ``steps``, as (seq8, t_us) the board would send."""
    idx = np.cumsum([start, *steps])
    rng = np.random.default_rng(1)
    t = idx * int(1e6 / RATE) + rng.integers(-jitter_us, jitter_us + 1, idx.size)
    return (idx & 0xFF).astype(np.uint8), t.astype(np.int64)


@pytest.mark.parametrize("gap", [2335, 3752])
def test_the_gaps_of_the_issue(gap: int) -> None:
    assert gap % 256 in (31, 168)  # what an 8-bit counter shows
    seq8, t = stream([1, 1, gap, 1])
    u = CanSeqUnwrapper(RATE)
    idx, keep = u.update_array(seq8, t)
    assert keep.all()
    assert np.diff(idx).tolist() == [1, 1, gap, 1]
    assert u.stats.lost == gap - 1


def test_a_gap_of_exactly_256_is_a_gap_and_a_repeat_is_a_duplicate() -> None:
    seq8, t = stream([256, 1])
    seq8 = np.append(seq8, seq8[-1])  # the last sample again, same time
    t = np.append(t, t[-1])
    u = CanSeqUnwrapper(RATE)
    idx, keep = u.update_array(seq8, t)
    assert keep.tolist() == [True, True, True, False]
    assert np.diff(idx[keep]).tolist() == [256, 1]
    assert (u.stats.lost, u.stats.duplicates) == (255, 1)


@given(st.lists(st.integers(1, 5000), min_size=1, max_size=40), st.integers(0, 255),
       st.integers(1, 8))
def test_blocks_and_jitter_give_the_true_index(steps: list[int], start: int, cut: int) -> None:
    seq8, t = stream(steps, start, jitter_us=2000)  # ±0.2 sample of clock jitter at 100 Hz
    u = CanSeqUnwrapper(RATE)
    a, ka = u.update_array(seq8[:cut], t[:cut])
    b, kb = u.update_array(seq8[cut:], t[cut:])
    idx = np.concatenate([a, b])
    assert np.concatenate([ka, kb]).all()
    assert np.diff(idx).tolist() == steps
    assert u.stats.lost == sum(s - 1 for s in steps)


def test_restart_and_bad_input() -> None:
    u = CanSeqUnwrapper(RATE)
    u.update_array(*stream([1, 1]))
    u.reset()
    idx, keep = u.update_array(np.array([5], np.uint8), np.array([0]))
    assert idx.tolist() == [5] and keep.tolist() == [True]
    with pytest.raises(MessageError):
        CanSeqUnwrapper(0.0)
    with pytest.raises(MessageError):
        u.update_array(np.array([1, 2]), np.array([1]))
