"""`station devices` and `station nvm read|verify`: look at boards, never write them."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from station.cli.options import add_config_option, add_target_options, config_from_args
from station.inspect import discover, read_nvm
from station.simulate import start_fleet
from station.transport import parse_target, targets_from

__all__ = ["register_devices", "register_nvm"]


def _print_rows(rows: list[dict[str, Any]]) -> None:
    out = [f"{'port':<40} {'link':<6} {'uid':<24} {'serial':<12} {'fw':<7} {'proto':<5} {'slot A':<14} {'slot B':<14}"]
    for r in rows:
        if "error" in r:
            out.append(f"{r['port']:<40} {r['transport']:<6} (no answer: {r['error']})")
            continue

        def slot(s: dict[str, Any]) -> str:
            return f"seq {s['sequence']}" + ("*" if s.get("active") else "") if s["valid"] else f"({s.get('reason')})"

        slots = r.get("slots", {})
        for name in ("A", "B"):
            if name in slots:
                slots[name]["active"] = r.get("active_slot") == name
        out.append(f"{r['port']:<40} {r['transport']:<6} {r['uid']:<24} {r['serial']:<12} {r['firmware']:<7} "
                   f"{r['protocol']:<5} {slot(slots.get('A', {'valid': False})):<14} {slot(slots.get('B', {'valid': False})):<14}")
    out.append("(* = the slot the board boots from)")
    sys.stdout.write("\n".join(out) + "\n")


def _cmd_devices(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    targets = targets_from(cfg.ports, cfg.buses, scan=True)
    fleet = None
    try:
        if args.simulate or args.simulate_can:
            fleet = start_fleet(cfg, args.simulate, args.simulate_can, seed=args.seed)
            targets += fleet.targets
        rows = discover(cfg, targets, include_system_ports=not args.no_system_ports)
    finally:
        if fleet is not None:
            fleet.stop()
    if args.format == "json":
        sys.stdout.write(json.dumps(rows, indent=2) + "\n")
    else:
        _print_rows(rows)
    return 0


def _cmd_nvm(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    report, agrees = read_nvm(parse_target(args.target), cfg, verify=args.action == "verify")
    sys.stdout.write(json.dumps(report, indent=2, default=str) + "\n")
    return 0 if agrees else 1


def register_devices(sub: Any) -> None:
    p = sub.add_parser("devices", help="list ports and CAN nodes that answer the identity service")
    add_target_options(p)
    p.add_argument("--format", choices=("table", "json"), default="table")
    p.add_argument("--no-system-ports", action="store_true", help="only configured/simulated targets")
    p.set_defaults(func=_cmd_devices)


def register_nvm(sub: Any) -> None:
    p = sub.add_parser("nvm", help="read or verify the NVM of one board")
    p.add_argument("action", choices=("read", "verify"))
    p.add_argument("target", help="serial URL, or INTERFACE:CHANNEL:NODE[@PORT] for CAN")
    add_config_option(p)
    p.set_defaults(func=_cmd_nvm)
