"""The `station` command line.

Exit codes (stable, scripts depend on them):
0 every board passed · 1 at least one board failed its limits · 2 usage, config or
input error · 3 station or transport error · 4 aborted.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence

from station.errors import ConfigError, InputError, StationError

EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_STATION, EXIT_ABORTED = 0, 1, 2, 3, 4


def _cmd_fit(args: argparse.Namespace) -> int:
    from station.offline_fit import fit_points, fit_to_json, fit_to_table
    from station.points_csv import read_points

    table = read_points(args.points)
    result = fit_points(table, breakpoint=args.breakpoint, min_dt=args.min_dt, model=args.model)
    if args.json:
        sys.stdout.write(json.dumps(fit_to_json(result)) + "\n")
    else:
        sys.stdout.write(fit_to_table(result) + "\n")
    return EXIT_OK


def _cmd_config(args: argparse.Namespace) -> int:
    from station.config import defaults_toml, load_config

    if args.check:
        load_config(args.check)
        sys.stdout.write(f"{args.check}: ok\n")
    else:
        sys.stdout.write(defaults_toml())
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="station",
        description="Temperature calibration of IMU boards over UART and CAN.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("fit", help="fit recorded points (CSV) offline with the board's estimator")
    p.add_argument("points", help="CSV with temperature,gx,gy,gz[,ax,ay,az] (any order)")
    p.add_argument("--breakpoint", type=float, default=25.0, help="°C (default 25)")
    p.add_argument("--min-dt", type=float, default=None, help="apply the ΔT gate (°C)")
    p.add_argument("--model", choices=("weighted", "ols", "hinge"), default="weighted")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=_cmd_fit)

    p = sub.add_parser("config", help="print the default config, or check a file")
    p.add_argument("--check", metavar="FILE", help="validate FILE and exit")
    p.set_defaults(func=_cmd_config)

    for register in _EXTRA_COMMANDS:
        register(sub)
    return parser


# Commands that live in their own modules register here (calibrate, devices, ...).
_EXTRA_COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = []  # type: ignore[type-arg]


def _load_extras() -> None:
    try:
        from station.cli import commands
    except ImportError:  # pragma: no cover - during bootstrap
        return
    _EXTRA_COMMANDS[:] = commands.REGISTER  # type: ignore[attr-defined]


def main(argv: Sequence[str] | None = None) -> int:
    _load_extras()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
        return code
    except (ConfigError, InputError) as exc:
        sys.stderr.write(f"station: error: {exc}\n")
        return EXIT_USAGE
    except StationError as exc:
        sys.stderr.write(f"station: error: {exc}\n")
        return EXIT_STATION
    except KeyboardInterrupt:
        sys.stderr.write("station: aborted\n")
        return EXIT_ABORTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
