"""The run-time subcommands: calibrate, devices, nvm, report, tui.

Each `register_*` adds one subcommand; cli.py collects them from `REGISTER`.
Output rule: live progress goes to stderr, results to stdout.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from station.config import Config, load_config, with_overrides
from station.model import Outcome, RunResult
from station.run.engine import BoardProgress


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Options shared by `calibrate` and `tui`."""
    p.add_argument("--config", help="station TOML file (default: built-in defaults)")
    p.add_argument("--port", action="append", default=[], metavar="URL",
                   help="serial URL (device path, socket://, rfc2217://, hwgrep://); repeatable")
    p.add_argument("--can", action="append", default=[], metavar="IF:CH:NODES",
                   help="CAN target INTERFACE:CHANNEL:NODES[@PORT], NODES like 1,2,5-8; repeatable")
    p.add_argument("--simulate", type=int, default=0, metavar="N", help="N simulated serial boards")
    p.add_argument("--simulate-can", type=int, default=0, metavar="M", help="M simulated CAN boards")
    p.add_argument("--faults", default="", help="fault spec for simulated boards, e.g. corrupt=0.01,2:brownout=1")
    p.add_argument("--replay", default="", metavar="FILE", help="simulated boards replay this recording")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--speed", type=float, default=None, help="simulated clock speed (x real time)")
    p.add_argument("--db", default=None, help="SQLite database path")
    p.add_argument("--json", default=None, metavar="PATH")
    p.add_argument("--csv", default=None, metavar="PATH")
    p.add_argument("--report-dir", default=None, metavar="DIR")
    p.add_argument("--output-dir", default=None, metavar="DIR")
    p.add_argument("--operator", default="")
    p.add_argument("--lot", default="")
    p.add_argument("--force", action="store_true", help="write boards that failed their limits")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--resume", nargs="?", const=True, default=None, metavar="RUN_ID",
                   help="continue an interrupted run (default: the latest unfinished one)")


def config_from_args(args: argparse.Namespace) -> Config:
    cfg = load_config(args.config)
    station: dict[str, Any] = {}
    for key in ("json", "csv", "report_dir", "output_dir"):
        v = getattr(args, key, None)
        if v:
            station[key] = v
    if getattr(args, "no_plots", False):
        station["plots"] = False
    sim: dict[str, Any] = {}
    if getattr(args, "speed", None):
        sim["speed"] = args.speed
    cfg = with_overrides(cfg, station=station, simulate=sim)
    ports = list(cfg.ports) + list(args.port)
    buses = list(cfg.buses) + list(args.can)
    return with_overrides(cfg) if not (ports or buses) else _with_targets(cfg, ports, buses)


def _with_targets(cfg: Config, ports: list[str], buses: list[str]) -> Config:
    import dataclasses

    return dataclasses.replace(cfg, ports=tuple(ports), buses=tuple(buses))


_COLOURS = {Outcome.PASS: "green", Outcome.FAIL: "red", Outcome.ERROR: "magenta", Outcome.ABORTED: "yellow"}


def _bar(frac: float, width: int = 10) -> str:
    n = int(round(max(0.0, min(1.0, frac)) * width))
    return "#" * n + "." * (width - n)


class _Progress:
    """Live per-board lines on stderr: a rich Live table on a terminal, plain lines otherwise."""

    def __init__(self) -> None:
        from rich.console import Console

        self.console = Console(stderr=True)
        self.live: Any = None
        self._last_plain: dict[int, str] = {}
        if self.console.is_terminal:
            from rich.live import Live

            self.live = Live(console=self.console, refresh_per_second=4, transient=False)
            self.live.start()

    def __call__(self, boards: list[BoardProgress]) -> None:
        if self.live is not None:
            self.live.update(self._table(boards))
            return
        for b in boards:
            state = b.outcome.value.upper() if b.outcome else b.step.value
            line = (f"[{b.board}] {b.serial or b.port:<14} {state:<12} "
                    f"T={'' if b.temperature is None else f'{b.temperature:6.1f}'} "
                    f"pts {b.n_low}/{b.n_high} [{_bar(b.coverage)}] {b.reason[:60]}")
            key = line.split(" T=")[0] + (b.reason[:10])
            if self._last_plain.get(b.board) != key:
                self._last_plain[b.board] = key
                self.console.print(line, highlight=False, markup=False)

    def _table(self, boards: list[BoardProgress]) -> Any:
        from rich.table import Table

        t = Table(title="calibration", expand=False)
        for col in ("#", "port", "serial", "state", "T °C", "pts lo/hi", "coverage", "result"):
            t.add_column(col)
        for b in boards:
            res = ""
            if b.outcome:
                res = f"[{_COLOURS[b.outcome]}]{b.outcome.value.upper()}[/] {b.reason[:40]}"
            t.add_row(str(b.board), b.port[-24:], b.serial, b.step.value,
                      "" if b.temperature is None else f"{b.temperature:.1f}",
                      f"{b.n_low}/{b.n_high}", _bar(b.coverage), res)
        return t

    def stop(self) -> None:
        if self.live is not None:
            self.live.stop()


def summary_table(run: RunResult) -> str:
    lines = [f"run {run.info.run_id}  station {run.info.station_id}  operator {run.info.operator or '-'}  lot {run.info.lot or '-'}"]
    lines.append(f"{'#':>2} {'serial':<12} {'uid':<24} {'link':<6} {'result':<8} {'pts':>4} {'gyro rms':>9} {'accel rms':>10} {'nvm':<12} reason")
    for b in run.boards:
        g = b.sensors.get("gyro")
        a = b.sensors.get("accel")
        nvm = f"seq {b.nvm.sequence} ok" if b.nvm.verified else ("written" if b.nvm.written else "untouched")
        lines.append(
            f"{b.board:>2} {b.serial or '-':<12} {b.uid or '-':<24} {b.transport:<6} {b.outcome.value.upper():<8} "
            f"{b.points:>4} {_fmt(g.residual_rms if g else None):>9} {_fmt(a.residual_rms if a else None):>10} "
            f"{nvm:<12} {b.reasons[0] if b.reasons else ''}"
        )
    counts = {o: sum(1 for b in run.boards if b.outcome == o) for o in Outcome}
    lines.append("  ".join(f"{o.value}: {n}" for o, n in counts.items()))
    for k, v in run.paths.items():
        lines.append(f"{k:>6}: {v}")
    return "\n".join(lines)


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.2e}"


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from station.api import calibrate, exit_code, targets_from
    from station.errors import ConfigError

    cfg = config_from_args(args)
    targets = targets_from(cfg.ports, cfg.buses)
    if not targets and not (args.simulate or args.simulate_can):
        raise ConfigError("no boards: give --port URL, --can IF:CH:NODES or --simulate N")
    prog = _Progress()
    try:
        run = calibrate(
            cfg, targets, simulate=args.simulate, simulate_can=args.simulate_can, seed=args.seed,
            faults=args.faults, replay=args.replay, operator=args.operator, lot=args.lot,
            force=args.force, db=args.db, progress=prog, resume=args.resume,
        )
    finally:
        prog.stop()
    sys.stdout.write(summary_table(run) + "\n")
    return exit_code(run)


def register_calibrate(sub: Any) -> None:
    p = sub.add_parser("calibrate", help="calibrate a batch of boards (headless)")
    add_run_options(p)
    p.set_defaults(func=_cmd_calibrate)


def _register_report(sub: Any) -> None:
    try:
        from station.cli.report import register
    except ImportError:  # pragma: no cover
        return
    register(sub)


def _register_devices(sub: Any) -> None:
    from station.inspect import register

    register(sub)


def register_tui(sub: Any) -> None:
    """`station tui`: the options of `calibrate`; textual is imported only when it runs."""
    p = sub.add_parser("tui", help="calibrate a batch of boards with the operator's terminal UI")
    add_run_options(p)

    def run(args: argparse.Namespace) -> int:
        from station.tui import run_tui

        return run_tui(args)

    p.set_defaults(func=run)


REGISTER = [register_calibrate, _register_devices, _register_report, register_tui]
