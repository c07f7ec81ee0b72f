"""`station fit` and `station config`: the commands that touch no board."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from station.config import defaults_toml, load_config
from station.model import MODEL_NAMES
from station.offline_fit import fit_points, fit_to_json, fit_to_table
from station.points_csv import read_points

__all__ = ["register_config", "register_fit"]


def _cmd_fit(args: argparse.Namespace) -> int:
    table = read_points(args.points)
    result = fit_points(table, breakpoint=args.breakpoint, min_dt=args.min_dt, model=args.model)
    if args.json:
        sys.stdout.write(json.dumps(fit_to_json(result)) + "\n")
    else:
        sys.stdout.write(fit_to_table(result) + "\n")
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    if args.check:
        load_config(args.check)
        sys.stdout.write(f"{args.check}: ok\n")
    else:
        sys.stdout.write(defaults_toml())
    return 0


def register_fit(sub: Any) -> None:
    p = sub.add_parser("fit", help="fit recorded points (CSV) offline with the board's estimator")
    p.add_argument("points", help="CSV with temperature,gx,gy,gz[,ax,ay,az] (any order)")
    p.add_argument("--breakpoint", type=float, default=25.0, help="°C (default 25)")
    p.add_argument("--min-dt", type=float, default=None, help="apply the ΔT gate (°C)")
    p.add_argument("--model", choices=tuple(MODEL_NAMES), default="weighted")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=_cmd_fit)


def register_config(sub: Any) -> None:
    p = sub.add_parser("config", help="print the default config, or check a file")
    p.add_argument("--check", metavar="FILE", help="validate FILE and exit")
    p.set_defaults(func=_cmd_config)
