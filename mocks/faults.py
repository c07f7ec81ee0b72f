"""Fault injection: what can go wrong between a board and the station, as data.

A :class:`FaultConfig` lists the faults of one board; :func:`parse_faults` builds one per
board from the operator's spec string (``"corrupt=0.01,2:brownout=1"``). The byte-level
link faults (corrupt, drop, garbage) are applied here by :class:`LinkFaults`, a pure
byte transformer with its own random generator so that a seed reproduces the exact
damage. The behavioural faults (unplug, stall, slow, brownout, flashfail) need the
board's state machine and are carried out by the board (``mocks.board``: stall, slow; its core:
brownout, flashfail);
this module only holds their parameters. docs/mocks.md says, per fault, what the station
should see.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from .errors import ConfigError, FaultSpecError

__all__ = ["FaultConfig", "LinkStats", "LinkFaults", "parse_faults", "FAULT_NAMES",
           "GARBAGE_BURST_BYTES"]

#: Inclusive range of the length of one garbage burst, bytes.
GARBAGE_BURST_BYTES = (1, 64)


@dataclass(frozen=True)
class FaultConfig:
    """The faults of one board; all zero (the default) is a healthy board.

    Probabilities are in [0, 1]; counts are whole numbers; durations are **real** seconds
    (or ms for ``slow``) because they test the station's timeouts, which run on the wall
    clock, not on simulated time.
    """

    corrupt: float = 0.0
    """Per-byte probability of one flipped bit, in both directions."""
    drop: float = 0.0
    """Per-byte probability that the byte is lost, in both directions."""
    garbage: float = 0.0
    """Per-frame probability that 1-64 random bytes (0x00 possible) precede the frame."""
    unplug: int = 0
    """Times the link disappears at a random point (the port vanishes, then returns)."""
    unplug_s: float = 3.0
    """Real seconds each unplug lasts."""
    stall: float = 0.0
    """Real seconds, once, at a random point, that the board neither answers nor streams."""
    slow: float = 0.0
    """Milliseconds added before each service response; above P2 = 50 ms a 0x78 comes first."""
    brownout: int = 0
    """COMMITs during which power fails at a random byte: slot left torn, board reboots."""
    flashfail: int = 0
    """COMMITs that fail with NRC 0x72 (generalProgrammingFailure)."""
    hysteresis: float = 0.0
    """Forces the board's hysteresis (mocks/physics.py): the gap between its heating and
    cooling gyro curves, dps, on every axis (accel: x 0.025 g/dps); 0 = as drawn from its seed."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            reason = _check(f.name, value)
            if reason is not None:
                raise ConfigError(f"fault {f.name}={value!r}: {reason}")
            object.__setattr__(self, f.name, _KIND[f.name](value))

    @property
    def healthy(self) -> bool:
        """True when no fault is active (``unplug_s`` alone does nothing)."""
        return all(getattr(self, n) == 0 for n in FAULT_NAMES if n != "unplug_s")

    @property
    def link_active(self) -> bool:
        """True when :class:`LinkFaults` changes bytes (corrupt, drop or garbage set)."""
        return bool(self.corrupt or self.drop or self.garbage)

    def to_spec(self) -> str:
        """The non-default items as a spec string: ``parse_faults(to_spec(), 1)[0] == self``."""
        default = FaultConfig()
        return ",".join(f"{n}={getattr(self, n)!r}" for n in FAULT_NAMES
                        if getattr(self, n) != getattr(default, n))

    def to_dict(self) -> dict[str, Any]:
        """Every field, for the run record."""
        return {n: getattr(self, n) for n in FAULT_NAMES}


_PROBABILITIES = frozenset({"corrupt", "drop", "garbage"})
_COUNTS = frozenset({"unplug", "brownout", "flashfail"})
_DURATIONS = frozenset({"unplug_s", "stall", "slow"})
#: Every fault parameter, in declaration order.
FAULT_NAMES: tuple[str, ...] = tuple(f.name for f in fields(FaultConfig))
_KIND: dict[str, type] = {n: (int if n in _COUNTS else float) for n in FAULT_NAMES}


def _check(name: str, value: Any) -> str | None:
    """Why ``value`` cannot be fault ``name``, or None when it can."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "not a number"
    if name in _COUNTS:
        if isinstance(value, float) and not value.is_integer():
            return "must be a whole number"
        if value < 0:
            return "negative count"
        return None
    if not math.isfinite(value):
        return "not a finite number"
    if value < 0:
        return "negative rate" if name in _PROBABILITIES else "negative duration"
    if name in _PROBABILITIES and value > 1:
        return "rate > 1 (a probability is in [0, 1])"
    return None


def _parse_value(name: str, text: str) -> int | float:
    if name in _COUNTS:
        try:
            return int(text)
        except ValueError:
            pass
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"bad number {text!r}") from None


def parse_faults(spec: str, n_boards: int) -> list[FaultConfig]:
    """One FaultConfig per board from a spec like ``"corrupt=0.01,2:brownout=1"``.

    Items are comma-separated ``name=value``; an ``INDEX:`` prefix (0-based board index)
    limits an item to one board, no prefix means every board. Items apply left to right, so
    a later item overrides an earlier one for the boards it names (``"2:drop=0.1,drop=0"``
    leaves board 2 clean). Blanks around items, names and values are ignored; an empty spec
    means no faults. Every error names the exact item.
    """
    if isinstance(n_boards, bool) or not isinstance(n_boards, int) or n_boards < 0:
        raise ConfigError(f"n_boards must be an int >= 0, got {n_boards!r}")
    configs = [FaultConfig() for _ in range(n_boards)]
    if not spec.strip():
        return configs
    for pos, raw in enumerate(spec.split(",")):
        item = raw.strip()
        if not item:
            raise FaultSpecError(raw, "empty item (two commas in a row or a trailing comma)", pos)
        target: int | None = None
        body = item
        if ":" in item:
            prefix, body = (s.strip() for s in item.split(":", 1))
            try:
                target = int(prefix)
            except ValueError:
                raise FaultSpecError(item, f"board index {prefix!r} is not a whole number",
                                     pos) from None
            if not 0 <= target < n_boards:
                raise FaultSpecError(item, f"board index {target} out of range (0 … "
                                     f"{n_boards - 1} for {n_boards} boards)", pos)
        if "=" not in body:
            raise FaultSpecError(item, "expected name=value", pos)
        name, text = (s.strip() for s in body.split("=", 1))
        if name not in FAULT_NAMES:
            close = difflib.get_close_matches(name, FAULT_NAMES, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise FaultSpecError(item, f"unknown fault {name!r} (known: "
                                 f"{', '.join(FAULT_NAMES)}){hint}", pos)
        try:
            value = _parse_value(name, text)
        except ValueError as exc:
            raise FaultSpecError(item, str(exc), pos) from None
        reason = _check(name, value)
        if reason is not None:
            raise FaultSpecError(item, reason, pos)
        change: dict[str, Any] = {name: value}
        for i in range(n_boards) if target is None else (target,):
            configs[i] = replace(configs[i], **change)
    return configs


@dataclass(frozen=True)
class LinkStats:
    """What a :class:`LinkFaults` has done so far; the answer key for the station's counters."""

    bytes_out: int = 0
    """Bytes handed to :meth:`LinkFaults.outgoing` (before damage)."""
    bytes_in: int = 0
    """Bytes handed to :meth:`LinkFaults.incoming`."""
    frames_out: int = 0
    """Calls to ``outgoing`` with ``frame_boundary`` True."""
    corrupted_out: int = 0
    dropped_out: int = 0
    corrupted_in: int = 0
    dropped_in: int = 0
    garbage_bursts: int = 0
    garbage_bytes: int = 0


class LinkFaults:
    """Damages bytes on their way through the link; no I/O, no clock.

    Order per chunk: drop, then corrupt (a bit flip in a surviving byte), then, for
    board→host chunks that start a frame, maybe a garbage burst in front. Garbage is not
    itself dropped or corrupted: it is random already, and its byte count stays exact.
    """

    def __init__(self, config: FaultConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        self._c: dict[str, int] = dict.fromkeys((f.name for f in fields(LinkStats)), 0)

    @property
    def stats(self) -> LinkStats:
        """A snapshot of the counters."""
        return LinkStats(**self._c)

    def _damage(self, data: bytes, direction: str) -> bytes:
        cfg = self.config
        if not data or not (cfg.drop or cfg.corrupt):
            return bytes(data)
        rng = self._rng
        buf = np.frombuffer(data, dtype=np.uint8)
        if cfg.drop:
            keep = rng.random(buf.size) >= cfg.drop
            self._c[f"dropped_{direction}"] += int(buf.size - np.count_nonzero(keep))
            buf = buf[keep]
        if cfg.corrupt and buf.size:
            hit = np.flatnonzero(rng.random(buf.size) < cfg.corrupt)
            if hit.size:
                buf = buf.copy()
                bits = rng.integers(0, 8, hit.size, dtype=np.uint8)
                buf[hit] ^= np.left_shift(np.uint8(1), bits)
                self._c[f"corrupted_{direction}"] += int(hit.size)
        return buf.tobytes()

    def outgoing(self, data: bytes, frame_boundary: bool = True) -> bytes:
        """Board → host. ``frame_boundary`` False for the later pieces of a frame sent in parts."""
        self._c["bytes_out"] += len(data)
        out = self._damage(data, "out")
        if frame_boundary:
            self._c["frames_out"] += 1
            if self.config.garbage and self._rng.random() < self.config.garbage:
                lo, hi = GARBAGE_BURST_BYTES
                n = int(self._rng.integers(lo, hi + 1))
                burst = self._rng.integers(0, 256, n, dtype=np.uint8).tobytes()
                self._c["garbage_bursts"] += 1
                self._c["garbage_bytes"] += n
                out = burst + out
        return out

    def incoming(self, data: bytes) -> bytes:
        """Host → board: drop and corrupt (garbage is modelled on the board's side only)."""
        self._c["bytes_in"] += len(data)
        return self._damage(data, "in")
