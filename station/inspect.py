"""Discovery and NVM inspection: `station devices`, `station nvm read|verify`.

Discovery opens each port only long enough to ask the identity service, so it
can run next to nothing else and never writes to a board.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from firmware_protocol import nvm
from firmware_protocol.errors import NvmError
from firmware_protocol.estimator import EstimatorConfig, Model, SensorEstimator
from station.config import Config
from station.errors import ConfigError, StationError
from station.run.engine import Engine, Target
from station.transport.client import BoardClient
from station.transport.links import BoardLink, CanBusHub, CanLink, SerialLink


def _link(target: Target, hub: CanBusHub) -> BoardLink:
    if target.transport == "serial":
        return SerialLink(target.url)
    return CanLink(hub, target.interface, target.channel, target.node_id, port=target.port)


def _slot_summary(data: bytes, uid: bytes) -> dict[str, Any]:
    check = nvm.check_slot(data, uid)
    out: dict[str, Any] = {"valid": check.valid, "sequence": check.sequence}
    if not check.valid:
        out["reason"] = check.reason
        return out
    rec = nvm.decode_record(data, uid)
    out.update(cal_time=rec.cal_time, station_id=rec.station_id, crc32=f"{nvm.record_crc(data):08x}",
               t_min=rec.t_min, t_max=rec.t_max)
    return out


def probe(target: Target, config: Config, hub: CanBusHub, slots: bool = True,
          quick: bool = False) -> dict[str, Any]:
    """Identity and NVM slot states of one target; errors are reported, not raised.

    `quick` is for scanning CAN node ids nobody may be at: one short attempt.
    """
    link = _link(target, hub)
    row: dict[str, Any] = {"port": target.label, "transport": target.transport}
    client = None
    try:
        link.open()
        client = BoardClient(
            link.connection(),
            request_timeout=0.3 if quick else config.timeouts.request_s,
            retries=1 if quick else 2,
            p2_star=0.5 if quick else 5.0,
        )
        ident = client.identity()
        row.update(
            uid=ident.uid.hex(), serial=ident.serial,
            firmware=".".join(str(v) for v in ident.fw_version),
            protocol=f"{ident.protocol_version >> 8}.{ident.protocol_version & 0xFF}",
            nvm_layout=ident.nvm_layout_version, node_id=ident.node_id, model=ident.model,
        )
        if slots:
            status = client.nvm_status()
            row["active_slot"] = "AB"[status.active_slot] if status.active_slot is not None else None
            row["slots"] = {
                "A": _slot_summary(client.read_slot(0), ident.uid),
                "B": _slot_summary(client.read_slot(1), ident.uid),
            }
            row["write_count"] = status.write_count
    except (StationError, OSError) as exc:
        row["error"] = str(exc)
    finally:
        if client is not None:
            client.close()
        try:
            link.close()
        except Exception:  # noqa: BLE001
            pass
    return row


def _device_of(url: str) -> str:
    """The local device a serial URL opens (symlinks and hwgrep:// resolved), else the URL."""
    if url.lower().startswith("hwgrep://"):
        import serial
        from serial.urlhandler.protocol_hwgrep import Serial as HwgrepSerial

        try:
            url = HwgrepSerial().from_url(url)
        except (serial.SerialException, ValueError):
            return url
    return os.path.realpath(url) if url.startswith("/") else url


def discover(config: Config, targets: list[Target], include_system_ports: bool = True) -> list[dict[str, Any]]:
    urls = {t.url for t in targets if t.transport == "serial"}
    if include_system_ports:
        from serial.tools import list_ports

        # a port already given by another name (a by-id link, hwgrep://) is probed once:
        # two probes at once on one port would steal each other's replies
        given = {_device_of(u) for u in urls}
        for p in list_ports.comports():
            if p.device not in urls and _device_of(p.device) not in given:
                targets.append(Target("serial", url=p.device))
                urls.add(p.device)
    hub = CanBusHub()
    scanned = {(t.interface, t.channel, t.port) for t in targets if t.transport == "can"}
    counts: dict[tuple[str, str, int], int] = {}
    for t in targets:
        if t.transport == "can":
            key = (t.interface, t.channel, t.port)
            counts[key] = counts.get(key, 0) + 1
    scanning = {k for k in scanned if counts[k] == 63}
    try:
        with ThreadPoolExecutor(max_workers=max(1, min(16, len(targets)))) as pool:
            rows = list(pool.map(
                lambda t: probe(t, config, hub,
                                quick=(t.interface, t.channel, t.port) in scanning and t.transport == "can"),
                targets,
            ))
    finally:
        hub.shutdown()
    # a scanned bus lists only the nodes that answered
    return [r for r, t in zip(rows, targets, strict=True)
            if not (t.transport == "can" and (t.interface, t.channel, t.port) in scanning and "error" in r)]


def _print_rows(rows: list[dict[str, Any]]) -> None:
    print(f"{'port':<40} {'link':<6} {'uid':<24} {'serial':<12} {'fw':<7} {'proto':<5} {'slot A':<14} {'slot B':<14}")
    for r in rows:
        if "error" in r:
            print(f"{r['port']:<40} {r['transport']:<6} (no answer: {r['error']})")
            continue

        def slot(s: dict[str, Any]) -> str:
            return f"seq {s['sequence']}" + ("*" if s.get("active") else "") if s["valid"] else f"({s.get('reason')})"

        slots = r.get("slots", {})
        for name in ("A", "B"):
            if name in slots:
                slots[name]["active"] = r.get("active_slot") == name
        print(f"{r['port']:<40} {r['transport']:<6} {r['uid']:<24} {r['serial']:<12} {r['firmware']:<7} "
              f"{r['protocol']:<5} {slot(slots.get('A', {'valid': False})):<14} {slot(slots.get('B', {'valid': False})):<14}")
    print("(* = the slot the board boots from)")


def _cmd_devices(args: argparse.Namespace) -> int:
    from station.api import targets_from
    from station.cli.commands import config_from_args
    from station.simulate import start_fleet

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
        print(json.dumps(rows, indent=2))
    else:
        _print_rows(rows)
    return 0


def _nvm_target(args: argparse.Namespace) -> Target:
    from station.api import targets_from

    text: str = args.target
    if text.startswith(("can:", "CAN:")):
        ts = targets_from(can=[text[4:]])
    elif ":" in text and text.split(":")[0] in ("virtual", "udp_multicast", "socketcan", "pcan", "kvaser", "vector", "slcan", "ixxat"):
        ts = targets_from(can=[text])
    else:
        ts = targets_from(ports=[text])
    if len(ts) != 1:
        raise ConfigError(f"{text}: name exactly one board")
    return ts[0]


def _decode_active(data: bytes, uid: bytes) -> dict[str, Any]:
    rec = nvm.decode_record(data, uid)
    cfg = EstimatorConfig(breakpoint=rec.breakpoint, t_ref=rec.t_ref, min_dt=rec.min_dt,
                          n_cap=rec.n_cap, decay=rec.decay, min_spread=rec.min_spread)
    out: dict[str, Any] = {"sequence": rec.sequence, "station_id": rec.station_id, "cal_time": rec.cal_time,
                           "breakpoint": rec.breakpoint, "t_min": rec.t_min, "t_max": rec.t_max}
    for name, state in (("gyro", rec.gyro_state), ("accel", rec.accel_state)):
        fit = SensorEstimator.from_state(state, cfg).fit(Model(rec.model))
        out[name] = {
            p: {"n": getattr(fit, p).n, "slope": getattr(fit, p).slope, "intercept": getattr(fit, p).intercept}
            for p in ("low", "high")
        }
    return out


def _cmd_nvm(args: argparse.Namespace) -> int:
    from station.cli.commands import config_from_args

    cfg = config_from_args(args)
    target = _nvm_target(args)
    hub = CanBusHub()
    link = _link(target, hub)
    client = None
    try:
        link.open()
        client = BoardClient(link.connection(), request_timeout=cfg.timeouts.request_s,
                             retries=cfg.retries.service)
        ident = client.identity()
        status = client.nvm_status()
        slots = [client.read_slot(0), client.read_slot(1)]
        out: dict[str, Any] = {"port": target.label, "uid": ident.uid.hex(), "serial": ident.serial,
                               "active_slot": status.active_slot, "slots": {}}
        ok = True
        for i, name in enumerate("AB"):
            summary = _slot_summary(slots[i], ident.uid)
            if args.action == "verify":
                v = client.verify(i)
                mine = nvm.record_crc(slots[i])
                summary["board_verify"] = {"valid": v.valid, "crc32": f"{v.crc32:08x}", "sequence": v.sequence}
                summary["agrees"] = bool(v.valid == summary["valid"] and (not v.valid or v.crc32 == mine))
                ok &= summary["agrees"]
            out["slots"][name] = summary
        if status.active_slot is not None:
            try:
                out["active"] = _decode_active(slots[status.active_slot], ident.uid)
            except NvmError as exc:
                out["active_error"] = str(exc)
        sys.stdout.write(json.dumps(out, indent=2, default=str) + "\n")
        return 0 if ok else 1
    finally:
        if client is not None:
            client.close()
        link.close()
        hub.shutdown()


def register(sub: Any) -> None:
    from station.cli.commands import add_run_options

    p = sub.add_parser("devices", help="list ports and CAN nodes that answer the identity service")
    add_run_options(p)
    p.add_argument("--format", choices=("table", "json"), default="table")
    p.add_argument("--no-system-ports", action="store_true", help="only configured/simulated targets")
    p.set_defaults(func=_cmd_devices)

    p = sub.add_parser("nvm", help="read or verify the NVM of one board")
    p.add_argument("action", choices=("read", "verify"))
    p.add_argument("target", help="serial URL, or INTERFACE:CHANNEL:NODE[@PORT] for CAN")
    p.add_argument("--config")
    p.add_argument("--port", action="append", default=[], help=argparse.SUPPRESS)
    p.add_argument("--can", action="append", default=[], help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_nvm)


__all__ = ["discover", "probe", "register", "Engine"]
