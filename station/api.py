"""The Python API: what `station calibrate` does, callable from a script.

    from station.api import calibrate, targets_from
    from station.config import load_config
    run = calibrate(load_config("station.toml"), targets_from(ports=["/dev/ttyUSB0"]))
    print(run.boards[0].outcome)

It is a thin call of :class:`station.batch.Batch`, the same object the CLI and
the TUI run, so a script gets exactly what an operator gets.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from firmware_protocol.demo import DEMO_SECRET_HEX
from station.batch import Batch, BatchOptions
from station.config import Config
from station.model import BoardProgress, RunResult, Target, exit_code
from station.transport import targets_from

__all__ = ["DEMO_SECRET_HEX", "calibrate", "exit_code", "targets_from"]


def calibrate(
    config: Config,
    targets: Sequence[Target] = (),
    *,
    simulate: int = 0,
    simulate_can: int = 0,
    seed: int = 1,
    faults: str = "",
    replay: str = "",
    operator: str = "",
    lot: str = "",
    force: bool = False,
    db: str | None = None,
    progress: Callable[[list[BoardProgress]], None] | None = None,
    engine_ready: Callable[[Any], None] | None = None,
    resume: str | bool | None = None,
) -> RunResult:
    """Calibrate a batch: real targets, simulated boards, or both; or resume an interrupted run."""
    options = BatchOptions(
        config=config, targets=tuple(targets), simulate=simulate, simulate_can=simulate_can,
        seed=seed, faults=faults, replay=replay, force=force, db=db, resume=resume,
    )
    return Batch(options, operator, lot).run_to_end(progress, engine_ready=engine_ready)
