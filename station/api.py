"""The Python API: what `station calibrate` does, callable from a script.

    from station.api import calibrate, targets_from
    from station.config import load_config
    run = calibrate(load_config("station.toml"), targets_from(ports=["/dev/ttyUSB0"]))
    print(run.boards[0].outcome)
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from firmware_protocol.demo import DEMO_SECRET_HEX  # the mocks' published demo secret, SPEC §6.1

from .config import Config
from .engine import BoardProgress, Engine, ResumeEntry, Target
from .errors import ConfigError, RecordError
from .links import parse_can_target
from .model import Outcome, RunInfo, RunResult

log = logging.getLogger(__name__)


def targets_from(ports: Sequence[str] = (), can: Sequence[str] = (), scan: bool = False) -> list[Target]:
    """Targets from configuration strings; with `scan`, a bus without node ids means all 63."""
    out = [Target("serial", url=p) for p in ports]
    for text in can:
        try:
            interface, channel, nodes, port = parse_can_target(text)
        except ValueError as exc:
            raise ConfigError(f"--can {text}: {exc}") from None
        if not nodes and scan:
            nodes = list(range(1, 64))
        if not nodes:
            raise ConfigError(f"--can {text}: give the node ids, e.g. {text}:1,2,3")
        out += [Target("can", interface=interface, channel=channel, node_id=n, port=port) for n in nodes]
    return out


@dataclass(frozen=True)
class OutputPaths:
    db: Path
    json: Path
    csv: Path
    plots: Path


def output_paths(config: Config, run_id: str, db: str | None = None) -> OutputPaths:
    s = config.station
    base = Path(s.output_dir)
    return OutputPaths(
        db=Path(db or s.db or base / "station.db"),
        json=Path(s.json or base / f"run-{run_id}.json"),
        csv=Path(s.csv or base / f"run-{run_id}.csv"),
        plots=Path(s.report_dir or base / f"plots-{run_id}"),
    )


def write_outputs(engine: Engine, run: RunResult, paths: OutputPaths, plots: bool) -> RunResult:
    """Exports and plots; a failure here never loses the database record."""
    from .exports import write_csv, write_json

    written: dict[str, str] = {"db": str(paths.db)}
    for name, fn, path in (("json", write_json, paths.json), ("csv", write_csv, paths.csv)):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fn(run, path)
            written[name] = str(path)
        except (OSError, RecordError) as exc:
            log.error("cannot write %s: %s", path, exc)
    if plots:
        try:
            from .plots import batch_summary, board_plot

            paths.plots.mkdir(parents=True, exist_ok=True)
            for b in run.boards:
                if not b.sensors:
                    continue
                name = (b.serial or f"board{b.board}").replace("/", "_")
                board_plot(b, engine.points_of(b.board), paths.plots / f"{name}.png",
                           breakpoint=engine.config.estimator.breakpoint_c, limits=engine.config.limits)
            batch_summary(run, paths.plots / "batch.png")
            written["plots"] = str(paths.plots)
        except Exception as exc:  # noqa: BLE001 - plots are a convenience, never a failure
            log.error("plots: %s", exc)
    return replace(run, paths=written)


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
    engine_ready: Callable[[Engine], None] | None = None,
    resume: str | bool | None = None,
) -> RunResult:
    """Calibrate a batch: real targets, simulated boards, or both."""
    from .records import RecordStore

    fleet: Any = None
    targets = list(targets)
    sweep_end = None
    secret = None
    if simulate or simulate_can:
        import dataclasses

        from .secret import load_secret
        from .simulate import start_fleet

        config = dataclasses.replace(
            config, stream=dataclasses.replace(config.stream, rate_hz=config.simulate.rate_hz)
        )
        fleet = start_fleet(config, simulate, simulate_can, seed=seed, faults=faults, replay=replay)
        targets += fleet.targets
        sweep_end = fleet.sweep_end_s
        demo = bytes.fromhex(DEMO_SECRET_HEX)
        secret = lambda: load_secret(fallback=demo)  # noqa: E731
    store = None
    try:
        db_path = output_paths(config, "x", db).db
        db_path.parent.mkdir(parents=True, exist_ok=True)
        store = RecordStore(db_path)
        entries, info = (None, None)
        if resume:
            entries, info = resume_entries(store, None if resume is True else str(resume))
            operator, lot = info.operator, info.lot
        engine = Engine(config, targets, operator=operator, lot=lot, force=force,
                        secret=secret, sweep_end_s=sweep_end, resume=entries, resume_info=info)
        paths = output_paths(config, engine.info.run_id, db)
        engine.store = store
        if engine_ready is not None:
            engine_ready(engine)
        run = engine.run(progress)
        return write_outputs(engine, run, paths, config.station.plots)
    finally:
        if store is not None:
            store.close()
        if fleet is not None:
            fleet.stop()


def resume_entries(store: Any, run_id: str | None) -> tuple[dict[str, ResumeEntry], RunInfo]:
    """What an interrupted run left, per board UID: journaled points, last step, a PASS."""
    from .errors import InputError

    if run_id is None:
        pending = store.unfinished_runs()
        if not pending:
            raise InputError("--resume: no interrupted run in the database")
        run_id = pending[-1]
    try:
        old = store.load_run(run_id, include_pending=True)
    except KeyError:
        raise InputError(f"--resume: no run {run_id} in the database") from None
    steps = store.load_steps(run_id)
    entries: dict[str, ResumeEntry] = {}
    for b in old.boards:
        if not b.uid:
            continue
        nvm_rec = store.load_nvm(run_id, b.board)
        done = b.outcome == Outcome.PASS and b.nvm.verified
        entries[b.uid] = ResumeEntry(
            board=b.board,
            points=tuple(store.load_points(run_id, b.board)),
            step=steps.get(b.board),
            result=b if done else None,
            as_found=dict(nvm_rec.as_found) if nvm_rec is not None else {},
        )
    return entries, replace(old.info, ended=None)


def exit_code(run: RunResult) -> int:
    if run.aborted or any(b.outcome == Outcome.ABORTED for b in run.boards):
        return 4
    if any(b.outcome == Outcome.ERROR for b in run.boards):
        return 3
    if any(b.outcome == Outcome.FAIL for b in run.boards):
        return 1
    return 0
