"""The `station` command line.

Exit codes (stable, scripts depend on them; station.model.ExitCode):
0 every board passed · 1 at least one board failed its limits · 2 usage, config or
input error · 3 station or transport error · 4 aborted.

Every command lives in a module of this package and is listed in `COMMANDS`;
options that several commands share are defined once, in station/cli/options.py.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

from station.cli import calibrate, cert, inspect, offline, report, sync, tui
from station.errors import ConfigError, InputError, StationError
from station.model import ExitCode

__all__ = ["COMMANDS", "build_parser", "main"]

COMMANDS: tuple[Callable[[Any], None], ...] = (
    calibrate.register,
    tui.register,
    inspect.register_devices,
    inspect.register_nvm,
    report.register,
    sync.register,
    cert.register,
    offline.register_fit,
    offline.register_config,
)
"""Every subcommand, in the order `station --help` lists them."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="station",
        description="Temperature calibration of IMU boards over UART and CAN.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for register in COMMANDS:
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
        return code
    except (ConfigError, InputError) as exc:
        sys.stderr.write(f"station: error: {exc}\n")
        return int(ExitCode.USAGE)
    except StationError as exc:
        sys.stderr.write(f"station: error: {exc}\n")
        return int(ExitCode.STATION)
    except KeyboardInterrupt:
        sys.stderr.write("station: aborted\n")
        return int(ExitCode.ABORTED)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
