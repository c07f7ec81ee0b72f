"""A board's result record, put together from what its runner learnt.

Apart from the runner because it is plain data assembly (no I/O, no thread): the
record's fields, the counters under ``stats`` and, for simulated boards, the
estimate minus the mock's truth.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from firmware_protocol.services import Identity
from station.model import BoardResult, LimitCheck, NvmOutcome, Outcome, SensorResult, Target
from station.run.integrity import Integrity
from station.run.windows import WindowStats

__all__ = ["board_result", "truth_error"]


def board_result(index: int, target: Target, identity: Identity | None, outcome: Outcome,
                 reasons: Sequence[str], *, failed_step: str | None, marginal: bool,
                 results: Mapping[str, SensorResult], checks: tuple[LimitCheck, ...],
                 nvm: NvmOutcome, points: int, window_stats: WindowStats | None,
                 link_stats: Mapping[str, int], service_retries: int | None,
                 integrity: Integrity | None, attempt: int = 1) -> BoardResult:
    """The record of one board's run (``failed_step`` as it is to be recorded); `attempt`:
    1, or the retry's number (each attempt's result is kept in the record's history)."""
    ident = identity
    truth = target.truth
    wstats = window_stats
    return BoardResult(
        board=index,
        port=target.label,
        transport=target.transport.value,
        uid=ident.uid.hex() if ident else None,
        serial=ident.serial if ident else None,
        firmware=".".join(str(v) for v in ident.fw_version) if ident else None,
        outcome=outcome,
        reasons=tuple(reasons),
        failed_step=failed_step,
        marginal=marginal,
        sensors=dict(results),
        checks=checks,
        nvm=nvm,
        points=points,
        rejected_windows=wstats.rejected if wstats else 0,
        stats={
            **link_stats,
            **({f"window_{k}": v for k, v in vars(wstats).items()} if wstats else {}),
            **({"service_retries": service_retries} if service_retries is not None else {}),
            # the largest hole between two points, in milli-degrees (stats are counts)
            **({"largest_gap_mc": round(1000 * integrity.largest_gap_c),
                "simulator_lag_ms": round(1000 * integrity.simulator_lag_s)} if integrity else {}),
            "attempt": attempt,
        },
        truth=truth,
        truth_error=truth_error(results, truth) if truth and results else None,
    )


def truth_error(results: Mapping[str, SensorResult], truth: dict[str, Any]) -> dict[str, Any]:
    """Estimate minus truth, per sensor, piece and axis (simulated boards)."""
    out: dict[str, Any] = {}
    for sensor, res in results.items():
        t = truth.get(sensor)
        if not t:
            continue
        out[sensor] = {}
        for piece_name in ("low", "high"):
            piece = getattr(res, piece_name)
            tp = t.get(piece_name, {})
            if piece.slope is None or piece.intercept is None or not tp:
                continue
            out[sensor][piece_name] = {
                "slope": [float(a - b) for a, b in zip(piece.slope, tp["slope"], strict=True)],
                "intercept": [float(a - b) for a, b in zip(piece.intercept, tp["intercept"], strict=True)],
            }
    return out
