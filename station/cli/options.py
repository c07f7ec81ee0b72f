"""Options the commands share, defined once: targets, the run, outputs.

Why groups and not one list: each command takes only the options it uses
(`station devices` has no `--force` or `--resume` to ignore), and an option that
means the same thing is spelt, parsed and turned into configuration in one place.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from station.batch import BatchOptions
from station.chamber.session import SIMULATED_KINDS
from station.config import Config, load_config, with_overrides
from station.errors import ConfigError
from station.transport import targets_from

__all__ = [
    "add_config_option",
    "add_output_options",
    "add_run_options",
    "add_target_options",
    "batch_options",
    "config_from_args",
]


def add_config_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="station TOML file (default: built-in defaults)")


def add_target_options(p: argparse.ArgumentParser) -> None:
    """Where the boards are: real targets and simulated ones."""
    add_config_option(p)
    p.add_argument("--port", action="append", default=[], metavar="URL",
                   help="serial URL (device path, socket://, rfc2217://, hwgrep://); repeatable")
    p.add_argument("--can", action="append", default=[], metavar="IF:CH:NODES",
                   help="CAN target INTERFACE:CHANNEL:NODES[@PORT], NODES like 1,2,5-8; repeatable")
    p.add_argument("--simulate", type=int, default=0, metavar="N", help="N simulated serial boards")
    p.add_argument("--simulate-can", type=int, default=0, metavar="M", help="M simulated CAN boards")
    p.add_argument("--seed", type=int, default=1, help="seed of the simulated boards (default 1)")
    p.add_argument("--speed", type=float, default=None, help="simulated clock speed (x real time)")
    add_firmware_option(p)


def add_firmware_option(p: argparse.ArgumentParser) -> None:
    """Whose protocol side the simulated boards run (mocks fleet --firmware)."""
    p.add_argument("--firmware", choices=("python", "c"), default="python",
                   help="simulated boards run the Python reference (default) or the C "
                        "firmware core (firmware/; IMUCAL_HOST_LIB names a prebuilt library)")
    p.add_argument("--simulate-qemu", type=int, default=0, metavar="N",
                   help="N emulated Cortex-M4 boards: the C firmware image in qemu-system-arm "
                        "(mps2-an386), mock physics on its sensor UART; the demo secret")
    p.add_argument("--qemu-machine", "--machine", dest="qemu_machine", default="mps2-an386",
                   choices=("mps2-an386", "netduinoplus2"),
                   help="the QEMU machine of --simulate-qemu boards: mps2-an386 (default) or "
                        "netduinoplus2 (the STM32F405 port)")


def add_output_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--db", default=None, help="SQLite database path")
    p.add_argument("--json", default=None, metavar="PATH")
    p.add_argument("--csv", default=None, metavar="PATH")
    p.add_argument("--report-dir", default=None, metavar="DIR")
    p.add_argument("--output-dir", default=None, metavar="DIR")
    p.add_argument("--no-plots", action="store_true")


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Everything `calibrate` and `tui` take: targets, the batch, outputs, resume."""
    add_target_options(p)
    p.add_argument("--faults", default="", help="fault spec for simulated boards, e.g. corrupt=0.01,2:brownout=1")
    p.add_argument("--replay", default="", metavar="FILE", help="simulated boards replay this recording")
    add_output_options(p)
    add_chamber_options(p)
    p.add_argument("--operator", default="")
    p.add_argument("--lot", default="")
    p.add_argument("--station", default=None, metavar="ID",
                   help="this station's id in every record (default: station.id of the config)")
    p.add_argument("--force", action="store_true", help="write boards that failed their limits")
    p.add_argument("--resume", nargs="?", const=True, default=None, metavar="RUN_ID",
                   help="continue an interrupted run (default: the latest unfinished one);"
                        " without targets, the run's recorded targets and simulated fleet")


def config_from_args(args: argparse.Namespace) -> Config:
    """The configuration file with the command line's overrides applied (and validated)."""
    cfg = load_config(getattr(args, "config", None))
    station: dict[str, Any] = {}
    for key in ("json", "csv", "report_dir", "output_dir"):
        v = getattr(args, key, None)
        if v:
            station[key] = v
    if getattr(args, "station", None):
        station["id"] = args.station
    if getattr(args, "no_plots", False):
        station["plots"] = False
    sim: dict[str, Any] = {}
    if getattr(args, "speed", None):
        sim["speed"] = args.speed
    cfg = with_overrides(cfg, station=station, simulate=sim)
    ports = list(cfg.ports) + list(getattr(args, "port", []))
    buses = list(cfg.buses) + list(getattr(args, "can", []))
    return dataclasses.replace(cfg, ports=tuple(ports), buses=tuple(buses))


def batch_options(args: argparse.Namespace, ui: bool = False) -> BatchOptions:
    """What `calibrate` and `tui` were asked to run; refuses a batch with no boards. `ui`:
    a TUI shows it (the host budget counts the UI's cost)."""
    cfg = config_from_args(args)
    targets = targets_from(cfg.ports, cfg.buses)
    qemu = getattr(args, "simulate_qemu", 0)
    if not targets and not (args.simulate or args.simulate_can or qemu) and not args.resume:
        raise ConfigError("no boards: give --port URL, --can IF:CH:NODES, --simulate N or --resume")
    return BatchOptions(
        config=cfg, targets=tuple(targets), simulate=args.simulate, simulate_can=args.simulate_can,
        seed=args.seed, faults=args.faults, replay=args.replay, force=args.force, db=args.db,
        resume=args.resume, config_file=args.config, **chamber_options(args),
        firmware=getattr(args, "firmware", "python"), simulate_qemu=qemu,
        qemu_machine=getattr(args, "qemu_machine", "mps2-an386"), ui=ui,
    )


def add_chamber_options(p: argparse.ArgumentParser) -> None:
    """The chamber the run drives (docs/chamber.md)."""
    p.add_argument("--chamber", default="", metavar="URL",
                   help="drive this chamber with the adaptive plan: modbus-tcp://HOST[:502], "
                        "scpi-tcp://HOST[:5025] or manual:// (default: [chamber] url)")
    p.add_argument("--simulate-chamber", default="", choices=("", *SIMULATED_KINDS),
                   metavar="modbus|text",
                   help="the simulated fleet serves a chamber and the station drives it "
                        "through this protocol (the boards follow its air)")


def chamber_options(args: argparse.Namespace) -> dict[str, str]:
    """BatchOptions' chamber fields; --simulate-chamber needs simulated boards."""
    kind = getattr(args, "simulate_chamber", "") or ""
    url = getattr(args, "chamber", "") or ""
    if kind and not (args.simulate or args.simulate_can):
        raise ConfigError("--simulate-chamber needs simulated boards (--simulate N or "
                          "--simulate-can M)")
    if kind and url:
        raise ConfigError("--simulate-chamber and --chamber: drive one chamber, not both")
    if url:
        from station.chamber_url import parse_url

        parse_url(url)  # a bad URL is a clear error before anything starts
    return {"chamber": url, "simulate_chamber": kind}
