"""``python -m mocks fleet …``: run simulated boards until SIGINT/SIGTERM.

Output (stdout, line-buffered), one line per board, then ``ready``::

    serial0  /tmp/imucal-fleet-x/serial0 (/dev/pts/5)  uid=3ec2…  serial=IMU-S0001
    can0  udp_multicast:239.74.163.2 port=43113 node=1  uid=…  serial=IMU-C0001
    ready

With ``--json`` the lines are those of firmware_protocol/fleet_contract.py, each
with its contract version ``v``: each board line is one JSON object (``BoardLine``:
index, name, transport, url, pty, interface, channel, port, node_id, uid hex,
serial, baud, bus, bitrate, max_rate, truth), then one object (``FleetLine``) without
``transport`` describing the fleet (``sweep_end_s``: simulated seconds at which
the chamber programme or the replay ends; ``speed``; ``rundir``; ``baud``;
``can_bitrate``; ``can_buses``: one object per bus; ``notes``: what the links
impose at this speed); the last line is still the bare word ``ready``, so a
reader stops at the same line in both modes. After ``ready``, ``--json`` prints
``{"status": {...}}`` every ``--status-interval`` seconds and
``{"summary": {...}}`` when the fleet stops (docs/mocks.md, "Status lines").
The notes and, at the end, the summary also go to stderr as text. Errors go to
stderr with exit code 2.

``python -m mocks bridge DEVICE [--rfc2217] [--port P]`` serves one board's
pty on a loopback TCP port (:mod:`mocks.net_bridge`) and prints its URL
(``socket://127.0.0.1:P`` or ``rfc2217://127.0.0.1:P``), then ``ready``.

``python -m mocks chamber --modbus HOST:PORT --text HOST:PORT [--speed X]`` serves a
simulated chamber (:mod:`mocks.chamber_servers`) and prints one ``modbus``/``text`` line
with each URL (one JSON object with ``--json``), then ``ready``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from types import FrameType

from firmware_protocol.demo import DEMO_SECRET_HEX
from firmware_protocol.errors import FleetContractError
from firmware_protocol.fleet_contract import (
    FIRST_NODE,
    READY,
    STATUS_INTERVAL_S,
    ErrorLine,
    FleetLine,
    FleetSpec,
    SpeedAnswer,
    StatusLine,
    parse_command,
)

from .can_link import DEFAULT_BITRATE, DEFAULT_CAN_CHANNEL, DEFAULT_CAN_PORT
from .chamber import AirSpec, SimClock
from .chamber_servers import add_chamber_parser, run_chamber_command
from .errors import MockError
from .fleet import Fleet, FleetConfig
from .procfleet import ProcessFleet
from .serial_link import DEFAULT_BAUD


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m mocks", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fleet", help="run simulated boards (serial on ptys, CAN on a bus)")
    f.add_argument("--serial", type=int, default=0, metavar="N", help="serial boards (pty)")
    f.add_argument("--can", type=int, default=0, metavar="M", help="CAN boards")
    f.add_argument("--seed", type=int, default=0, help="fleet seed (UIDs, truths, noise)")
    f.add_argument("--faults", default="", metavar="SPEC",
                   help='fault spec, e.g. "corrupt=0.01,2:brownout=1" (global board index)')
    f.add_argument("--profile", type=Path, default=None, metavar="FILE",
                   help="chamber profile (TOML); default: the reference sweep")
    f.add_argument("--replay", type=Path, default=None, metavar="FILE",
                   help="replay a recorded CSV on every board instead of simulating")
    f.add_argument("--speed", type=float, default=120.0,
                   help="simulated seconds per real second (default 120)")
    f.add_argument("--can-interface", choices=("udp_multicast", "virtual"),
                   default="udp_multicast",
                   help="python-can interface (virtual works only inside this process)")
    f.add_argument("--can-channel", default=None,
                   help=f"CAN channel (default {DEFAULT_CAN_CHANNEL} for udp_multicast)")
    f.add_argument("--can-port", type=int, default=DEFAULT_CAN_PORT,
                   help=f"udp_multicast port of bus 0; bus k uses port + k "
                        f"(default {DEFAULT_CAN_PORT})")
    f.add_argument("--can-buses", type=int, default=1, metavar="K",
                   help="spread the CAN boards over K buses (udp_multicast: one port each; "
                        "virtual: one channel each); default 1")
    f.add_argument("--can-bitrate", type=int, default=DEFAULT_BITRATE, metavar="BIT/S",
                   help=f"bitrate of each simulated CAN bus (default {DEFAULT_BITRATE})")
    f.add_argument("--baud", type=int, default=DEFAULT_BAUD,
                   help=f"UART rate of each serial board, 8N1 (default {DEFAULT_BAUD}: the "
                        "usual top rate of USB-UART bridges; SPEC §1's 115200 carries only "
                        "3 Hz of board time at x120)")
    f.add_argument("--status-interval", type=float, default=STATUS_INTERVAL_S, metavar="S",
                   help=f"with --json, seconds between status lines (default "
                        f"{STATUS_INTERVAL_S:g}; 0: none)")
    f.add_argument("--first-node", type=int, default=FIRST_NODE,
                   help=f"node id of can0 (default {FIRST_NODE})")
    f.add_argument("--rundir", type=Path, default=None, metavar="DIR",
                   help="stable pty links and NVM images (default: a temp dir, removed at exit)")
    f.add_argument("--json", action="store_true", help="one JSON object per board line")
    f.add_argument("--protocol", choices=("1.0", "1.1"), default="1.1",
                   help="SPEC version the boards speak (default 1.1)")
    f.add_argument("--exit-on-stdin-eof", action="store_true",
                   help="stop when stdin closes (a parent that dies takes its fleet with it)")
    f.add_argument("--hold-when-late", action="store_true",
                   help="hold the simulated clock while the fleet runs late (an overloaded "
                        "machine): the chamber waits, no board misses samples; the status "
                        "lines' held_s says how long")
    f.add_argument("--start-speed", type=float, default=None, metavar="X",
                   help="run the simulated clock at X until a 'speed Y' line on stdin (with "
                        "--exit-on-stdin-eof): a station brings its boards up in real time "
                        "and only then runs the chamber at --speed, as a line starts the "
                        "chamber program once the boards are checked")
    add_firmware_option(f)
    f.add_argument("--qemu", type=int, default=0, metavar="N",
                   help="N boards that are the Cortex-M4 firmware in qemu-system-arm -M "
                        "mps2-an386 (UART0 a pty for the station, the physics fed over UART1; "
                        "needs gcc-arm-none-eabi and qemu-system-arm; the demo secret)")
    f.add_argument("--qemu-machine", default="mps2-an386",
                   choices=("mps2-an386", "netduinoplus2"),
                   help="the QEMU machine of --qemu boards: mps2-an386 (default) or "
                        "netduinoplus2 (STM32F405: USART1 the link, USART2 the feed)")
    f.add_argument("--process-per-board", action="store_true",
                   help="run each serial board in a process of its own, as real boards are "
                        "independent (CAN boards stay in this one); default: all in this process")
    # a child of a process fleet: build only this board, on the supervisor's clock
    f.add_argument("--only", type=int, default=None, help=argparse.SUPPRESS)
    f.add_argument("--epoch", type=float, default=None, help=argparse.SUPPRESS)
    f.add_argument("-v", "--verbose", action="store_true", help="log to stderr")
    _add_chamber_options(f)
    b = sub.add_parser("bridge", help="serve a serial device (a fleet board's pty) on a TCP port")
    b.add_argument("device", help="the device to serve, e.g. /tmp/imucal-fleet-x/serial0")
    b.add_argument("--rfc2217", action="store_true",
                   help="speak Telnet/RFC 2217 (rfc2217:// URLs) instead of raw bytes (socket://)")
    b.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    b.add_argument("--port", type=int, default=0,
                   help="TCP port (default 0: an ephemeral one, printed)")
    b.add_argument("--exit-on-stdin-eof", action="store_true",
                   help="stop when stdin closes (a parent that dies takes its bridge with it)")
    b.add_argument("-v", "--verbose", action="store_true", help="log to stderr")
    add_chamber_parser(sub)
    return p


def add_firmware_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--firmware", choices=("python", "c"), default="python",
                   help="the boards' protocol side: the Python reference (default) or the C "
                        "firmware core (firmware/, built with cmake; IMUCAL_HOST_LIB names a "
                        "prebuilt libimucal_host.so)")


def _qemu_fleet(args: argparse.Namespace) -> int:
    """``--qemu N``: emulated Cortex-M4 boards instead of simulated ones."""
    from .qemu_fleet import QemuFleet

    if args.serial or args.can:
        print("error: --qemu runs on its own (no --serial / --can)", file=sys.stderr)
        return 2
    try:
        fleet = QemuFleet(args.qemu, seed=args.seed, speed=args.speed, profile=args.profile,
                          baud=args.baud, replay=args.replay,
                          machine=args.qemu_machine).start()
    except (MockError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        lines = [info.line().to_line() for info in fleet.boards]
        lines.append(FleetLine(sweep_end_s=fleet.sweep_end_s, speed=fleet.speed, baud=args.baud,
                               can_bitrate=args.can_bitrate,
                               demo_secret=DEMO_SECRET_HEX).to_line())
    else:
        lines = [f"{info.name} {info.serial} uid {info.uid.hex()}  (QEMU {args.qemu_machine}, "
                 f"{info.url})" for info in fleet.boards]
    return _serve(lines, args.exit_on_stdin_eof, fleet.stop)


def _fleet(args: argparse.Namespace) -> int:
    if args.qemu:
        return _qemu_fleet(args)
    if args.serial + args.can <= 0:
        print("error: nothing to run (give --serial N and/or --can M)", file=sys.stderr)
        return 2
    try:
        config = FleetConfig(
            n_serial=args.serial,
            n_can=args.can,
            seed=args.seed,
            faults=args.faults,
            profile=args.profile,
            replay=args.replay,
            speed=args.speed,
            clock=None if args.epoch is None else SimClock(
                args.speed, start_s=max(0.0, time.monotonic() - args.epoch) * args.speed),
            can_interface=args.can_interface,
            can_channel=args.can_channel,
            can_port=args.can_port,
            can_buses=args.can_buses,
            can_bitrate=args.can_bitrate,
            baud=args.baud,
            first_node_id=args.first_node,
            rundir=args.rundir,
            only=None if args.only is None else (args.only,),
            protocol=args.protocol,
            hold_when_late=args.hold_when_late,
            firmware=args.firmware,
        )
        config = _with_chamber(config, args)
        fleet: Fleet | ProcessFleet
        if args.process_per_board and args.serial > 0 and args.only is None:
            if args.start_speed is not None:
                raise ValueError("--start-speed: one process per board has one clock each")
            fleet = ProcessFleet(config, _child_spec(args)).start()
        else:
            fleet = Fleet(config).start()
            if args.start_speed is not None:
                fleet.clock.set_speed(args.start_speed)
    except (MockError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        if args.json:
            lines = [info.line().to_line() for info in fleet.boards]
            lines.append(FleetLine(
                sweep_end_s=fleet.sweep_end_s, speed=args.speed, rundir=str(fleet.rundir),
                baud=args.baud, can_bitrate=args.can_bitrate,
                can_buses=tuple(b.to_dict() for b in config.buses()), notes=tuple(fleet.notes),
                demo_secret=DEMO_SECRET_HEX, chamber=_chamber_urls(fleet)).to_line())
        else:
            lines = [f"{info.describe()}  ({info.describe_link()})" for info in fleet.boards]
            lines += _chamber_lines(fleet)
        for note in fleet.notes:
            print(f"note: {note}", file=sys.stderr, flush=True)
    except BaseException:  # any failure, an interrupt too: stop the fleet, re-raise
        fleet.stop()
        raise
    interval = args.status_interval if args.json and args.status_interval > 0 else None
    clock = getattr(fleet, "clock", None)
    rc = _serve(lines, args.exit_on_stdin_eof, fleet.stop,
                status=fleet.status, interval=interval,
                on_command=None if clock is None else partial(_clock_command, clock))
    summary = fleet.status()
    if args.json:
        print(StatusLine.of(summary, final=True).to_line(), flush=True)
    if args.only is None:
        print(f"fleet: {summary['samples']:,} samples in {summary['t_s']:.1f} s, "
              f"{summary['cpu_s']:.1f} CPU s; lag {summary['max_lag_s']:.3f} s at worst, "
              f"{summary['late_ticks']} late ticks, {summary['late_samples']:,} samples made "
              f"late, {summary['skipped_samples']:,} skipped", file=sys.stderr, flush=True)
    return rc


def _add_chamber_options(f: argparse.ArgumentParser) -> None:
    """A commanded chamber the boards sit in, served on loopback (docs/chamber.md)."""
    f.add_argument("--chamber-modbus", metavar="HOST:PORT", default=None,
                   help="the boards sit in a commanded chamber served over Modbus TCP here "
                        "(port 0: any free one); its URL is printed")
    f.add_argument("--chamber-text", metavar="HOST:PORT", default=None,
                   help="... and/or over SCPI text here")
    f.add_argument("--chamber-max-rate", type=float, default=5.0, metavar="C_PER_MIN",
                   help="the simulated chamber's fastest air rate (default 5 °C/min)")
    f.add_argument("--chamber-start-c", type=float, default=None, metavar="C",
                   help="its air at the start (default: the room, 23 °C)")


def _with_chamber(config: FleetConfig, args: argparse.Namespace) -> FleetConfig:
    """FleetConfig's chamber fields from the options; a process fleet cannot share one."""
    if args.chamber_modbus is None and args.chamber_text is None:
        return config
    if args.process_per_board:
        raise MockError("--chamber-modbus/--chamber-text and --process-per-board: the boards "
                        "of one chamber must share its model (run them in one process)")
    return dataclasses.replace(
        config, chamber=AirSpec(max_rate_c_per_min=args.chamber_max_rate,
                                start_c=args.chamber_start_c),
        chamber_modbus=args.chamber_modbus, chamber_text=args.chamber_text)


def _chamber_urls(fleet: Fleet | ProcessFleet) -> dict[str, str]:
    return fleet.chamber_urls() if isinstance(fleet, Fleet) else {}


def _chamber_lines(fleet: Fleet | ProcessFleet) -> list[str]:
    return [f"chamber {name}  {url}" for name, url in _chamber_urls(fleet).items()]


def _child_spec(args: argparse.Namespace) -> FleetSpec:
    """What a process fleet's children share, so that each is the same board it would be in
    one process: this fleet's own options (firmware_protocol/fleet_contract.py renders them),
    less what only the supervisor does (the processes, the chamber, a start speed) and, as
    before, its hold when late; mocks/procfleet.py adds each child's board, clock and rundir."""
    return dataclasses.replace(
        FleetSpec.from_options(vars(args)), process_per_board=False, hold_when_late=False,
        start_speed=None, qemu=0, chamber_modbus=None, chamber_text=None, rundir=None,
        json=False, exit_on_stdin_eof=False)


def _clock_command(clock: SimClock, words: list[str]) -> str | None:
    """``speed X`` on stdin: the simulated clock runs at X from now (no jump in time).
    The answer line says when, in simulated seconds; a bad command is answered, not fatal."""
    try:
        command = parse_command(words)
    except FleetContractError as exc:
        return ErrorLine(str(exc)).to_line()
    try:
        clock.set_speed(command.speed)
    except (ValueError, MockError) as exc:
        return ErrorLine(f"speed {words[1]!r}: {exc}").to_line()
    return SpeedAnswer(clock.speed, round(clock.now(), 3)).to_line()


def _status_line(doc: dict[str, object]) -> str:
    """A status document as the contract's line (firmware_protocol/fleet_contract.py)."""
    return StatusLine.of(doc).to_line()


def _serve(lines: list[str], exit_on_stdin_eof: bool, stop_serving: Callable[[], None], *,
           status: Callable[[], dict[str, object]] | None = None,
           interval: float | None = None,
           on_command: Callable[[list[str]], str | None] | None = None) -> int:
    """Print how to reach what was started, then ``ready``, and run until told to stop;
    with ``status`` and ``interval``, one ``{"status": …}`` line every ``interval`` s;
    with ``on_command``, each line on stdin is a command whose answer is printed."""
    stop = _stop_event(exit_on_stdin_eof, on_command)
    try:
        for line in lines:
            print(line, flush=True)
        print(READY, flush=True)
        wait = 0.5 if interval is None or status is None else min(0.5, interval)
        next_status = time.monotonic() + (interval or 0.0)
        while not stop.wait(wait):
            if status is not None and interval is not None and time.monotonic() >= next_status:
                next_status += interval
                print(_status_line(status()), flush=True)
    finally:
        stop_serving()
    return 0


def _stop_event(exit_on_stdin_eof: bool,
                on_command: Callable[[list[str]], str | None] | None = None) -> threading.Event:
    """An event set by SIGINT/SIGTERM (or by stdin closing, when asked); while stdin is
    watched, its lines are ``on_command``'s."""
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if exit_on_stdin_eof:

        def watch_stdin() -> None:
            try:
                for raw in sys.stdin.buffer:
                    words = raw.decode("utf-8", "replace").split()
                    if words and on_command is not None:
                        answer = on_command(words)
                        if answer:
                            print(answer, flush=True)
            except (OSError, ValueError):
                pass
            stop.set()

        threading.Thread(target=watch_stdin, name="stdin-eof", daemon=True).start()
    return stop


def _bridge(args: argparse.Namespace) -> int:
    from .net_bridge import TcpSerialBridge

    bridge = TcpSerialBridge(args.device, host=args.host, port=args.port,
                             protocol="rfc2217" if args.rfc2217 else "raw")
    try:
        bridge.start()
    except OSError as exc:
        print(f"error: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    return _serve([f"{bridge.url}  ->  {args.device}"], args.exit_on_stdin_eof, bridge.stop)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    if args.command == "fleet":
        return _fleet(args)
    if args.command == "bridge":
        return _bridge(args)
    if args.command == "chamber":
        return run_chamber_command(args, _serve)
    return 2  # pragma: no cover - argparse enforces the choices


if __name__ == "__main__":
    sys.exit(main())
