"""Part 5: the NVM transaction over a pty (UART) and over CAN: its steps' time against the
bytes' time on the link, and (5b, 5c) v1.0 against v1.1 on a noisy link.

**5a, the steps.** One simulated board of each kind (a separate ``python -m mocks fleet``
process, as ``--simulate`` starts it), the station's own client
(``station.transport.client.BoardClient`` over ``SerialLink`` / ``CanLink``), and the
steps of the engine's transaction (``BoardRunner._transaction`` / ``_prove``), each timed:

  unlock    DiagnosticSessionControl extended + SecurityAccess seed/key
  write     the 648-byte record: v1.1 WriteMemoryByAddress segments + STAGE
            (v1.0 WriteDataByIdentifier NVM_STAGE)
  commit    RoutineControl COMMIT
  readback  the written slot (v1.1 CHECK_MEMORY + ReadMemoryByAddress segments) + VERIFY
  reset     ECUReset, then TesterPresent every 10 ms until the board answers
  readback  NVM_STATUS + the active record after the reset

Every UDS PDU is logged at the connection, so each step's time on the wire follows from its
bytes: UART frames (COBS + CRC + delimiter) at 10 bits a byte and 115,200 baud; CAN as
ISO-TP frames (single frame, or first frame + consecutive frames + the receiver's flow
control) at 135 bits each (SPEC §4's worst case with stuffing) at 500 kbit/s (SPEC default)
and 1 Mbit/s. The mocks of this branch do not pace bytes at a baud or bit rate, so the
*measured* time is the software's (station, mock, OS); *link-limited* = measured + wire is
the estimate for hardware. A mock that paces its link (branch fleet-scale) makes the
measured time the link-limited one: rerun this part there.

**5b, v1.0 against v1.1 on a noisy link.** For each transport, protocol (the mock board made
to speak v1.0 with ``--protocol 1.0``) and per-byte damage p (UART: ``--faults corrupt=p``,
a flipped bit per damaged byte; CAN: also ``--faults corrupt=p``, which on CAN is what bit
errors do to a real bus: a frame hit with 1-(1-p)^8 is destroyed by an error frame and
retransmitted by its controller, so it costs bus time and nothing is lost), a fresh fleet
and ``reps`` transactions (at most
``CELL_BUDGET_S`` = 150 s of them: a cell with fewer attempts ran out of time), each a
single attempt of the
whole sequence the engine runs for one board: read NVM status and both slots as found,
unlock, write, commit, readback + VERIFY, reset, status + active record. Reported: the
fraction that succeeded (every step answered and the proof held) and the median time of
the successful ones, the time ratio against the same protocol's clean time in the same run,
and, read from the fleet's persisted flash afterwards, how many valid slots hold a record
that is not one this run built (must be 0: "never a wrong record").

**5c, the segment size.** The v1.1 transaction with every segment size of ``SEGMENTS`` (or
``--segments``) at damage 0 and 1 % on the UART, and on CAN at 0 and 0.1 % of frames *lost
whole* (``drop``: a receiver that overflowed; 1 % does not complete within a cell's time at
any size, since can-isotp waits 1 s for a lost frame): the measurement behind SPEC §5.11's
choice.

    python -m bench --only nvm [--quick]
    python -m bench.nvm_txn [--quick] [--levels 0,0.001,0.005,0.01,0.02] [--reps N]
        [--transports serial,can] [--segments 16,32,64] [--no-sweep]
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from firmware_protocol import nvm
from firmware_protocol.estimator import empty_state
from firmware_protocol.framing import max_encoded_len
from firmware_protocol.services import DID

from .common import Figure, PartResult, median, table

UART_BAUD = 115_200
CAN_BITS_PER_FRAME = 135
CAN_BITRATES = (500_000, 1_000_000)
STEPS = ("unlock", "write", "commit", "readback", "reset", "readback_after_reset")


@dataclass
class PduLog:
    """Every PDU through one udsoncan connection: (direction, length)."""

    items: list[tuple[str, int]] = field(default_factory=list)

    def attach(self, conn: Any) -> None:
        send0, wait0 = conn.specific_send, conn.specific_wait_frame

        def specific_send(payload: bytes, timeout: float | None = None) -> None:
            self.items.append(("tx", len(payload)))
            return send0(payload, timeout)  # type: ignore[no-any-return]

        def specific_wait_frame(timeout: float | None = None) -> bytes | None:
            f = wait0(timeout)
            if f is not None:
                self.items.append(("rx", len(f)))
            return f  # type: ignore[no-any-return]

        conn.specific_send = specific_send
        conn.specific_wait_frame = specific_wait_frame

    def take(self) -> list[tuple[str, int]]:
        out, self.items = self.items, []
        return out


def uart_bytes(pdus: list[tuple[str, int]]) -> int:
    return sum(max_encoded_len(1 + n) for _, n in pdus)  # type byte + PDU, CRC, COBS, delimiter


def isotp_frames(n: int) -> int:
    """Classic CAN, 8-byte frames: SF for <= 7 bytes, else FF + CFs + one FC (BS = 0)."""
    if n <= 7:
        return 1
    return 1 + math.ceil((n - 6) / 7) + 1


def can_frames(pdus: list[tuple[str, int]]) -> int:
    return sum(isotp_frames(n) for _, n in pdus)


def one_transaction(client: Any, uid: bytes, secret: bytes, log: PduLog) -> dict[str, Any]:
    """The engine's write/commit/readback/reset/readback, step by step, timed."""
    slots = (client.read_slot(0), client.read_slot(1))
    status = client.nvm_status()
    seq = nvm.next_sequence(slots[0], slots[1], uid)
    target = 1 if status.active_slot == 0 else 0
    st = tuple(float(v) for v in empty_state())
    record = nvm.encode_record(nvm.NvmRecord(
        sequence=seq, uid=uid, model=0, flags=nvm.NvmRecord.FLAG_CENTRED, breakpoint=25.0, t_ref=25.0,
        min_dt=1.0, n_cap=3000.0, decay=0.9, t_min=-20.0, t_max=85.0, min_spread=2.0,
        cal_time=int(time.time()), station_id="BENCH", gyro_state=st, accel_state=st))
    log.take()
    out: dict[str, Any] = {}

    def step(name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        r = fn()
        out[name] = (time.perf_counter() - t0, log.take())
        return r

    def reset_and_wait() -> None:
        client.reset()
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            try:
                client.tester_present()
                return
            except Exception:  # noqa: BLE001 - the board is rebooting
                time.sleep(0.01)
        raise RuntimeError("board did not come back after reset")

    step("unlock", lambda: client.unlock(secret, uid))
    step("write", lambda: client.stage(record))
    res = step("commit", lambda: client.commit())
    if res.slot != target or res.sequence != seq:
        raise RuntimeError(f"commit went to slot {res.slot} seq {res.sequence}")

    def readback() -> None:
        if client.read_slot(target) != record:
            raise RuntimeError("readback differs")
        v = client.verify(target)
        if not v.valid or v.crc32 != nvm.record_crc(record):
            raise RuntimeError("verify failed")

    step("readback", readback)
    step("reset", reset_and_wait)

    def after() -> None:
        s = client.nvm_status()
        if s.active_slot != target or client.read(DID.NVM_ACTIVE) != record:
            raise RuntimeError("after reset the board runs another record")

    step("readback_after_reset", after)
    return out


def _open_link(kind: str, t: Any, hub: Any) -> Any:
    from station.transport.can import CanLink
    from station.transport.serial import SerialLink

    link: Any
    if kind == "serial":
        link = SerialLink(t.url)
    else:
        link = CanLink(hub, t.interface, t.channel, t.node_id, port=t.port)
    deadline = time.monotonic() + 10
    while True:
        try:
            link.open()
            return link
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _fleet(kind: str, faults: str = "", protocol: str = "1.1", rundir: str | None = None) -> Any:
    from station.config import Config
    from station.simulate import start_fleet

    extra = ["--protocol", protocol] + (["--rundir", rundir] if rundir else [])
    return start_fleet(Config(), 1 if kind == "serial" else 0, 1 if kind == "can" else 0, seed=3,
                       faults=faults, extra_args=extra)


def run_transport(kind: str, reps: int) -> dict[str, Any]:
    from mocks.fleet import default_secret
    from station.config import Config
    from station.transport.can import CanBusHub
    from station.transport.client import BoardClient

    cfg = Config()
    fleet = _fleet(kind)
    hub = CanBusHub()
    try:
        link = _open_link(kind, fleet.targets[0], hub)
        log = PduLog()
        log.attach(link.connection())
        client = BoardClient(link.connection(), request_timeout=cfg.timeouts.request_s, retries=3)
        uid = client.identity().uid
        secret = default_secret()
        runs = [one_transaction(client, uid, secret, log) for _ in range(reps)]
        client.close()
        link.close()
    finally:
        hub.shutdown()
        fleet.stop()
    steps = {}
    for s in STEPS:
        times = [r[s][0] for r in runs]
        pdus = runs[0][s][1]
        steps[s] = {"measured_s": median(times), "pdus": pdus, "uart_bytes": uart_bytes(pdus),
                    "can_frames": can_frames(pdus)}
    total = median([sum(r[s][0] for s in STEPS) for r in runs])
    return {"steps": steps, "total_s": total, "reps": reps}


# -- 5b / 5c: the whole sequence on a noisy link -----------------------------------------


def _record(uid: bytes, seq: int, tag: int) -> bytes:
    st = [0.0] * 34 + [math.nan]
    st[0] = float(tag)  # a different record every time, so a stale slot is told from a new one
    return nvm.encode_record(nvm.NvmRecord(
        sequence=seq, uid=uid, model=0, flags=nvm.NvmRecord.FLAG_CENTRED, breakpoint=25.0,
        t_ref=25.0, min_dt=1.0, n_cap=3000.0, decay=0.9, t_min=-20.0, t_max=85.0,
        min_spread=2.0, cal_time=1_767_225_600, station_id="BENCH", gyro_state=tuple(st),
        accel_state=tuple(st)))


def full_transaction(client: Any, secret: bytes, tag: int, built: list[bytes]) -> None:
    """One attempt of everything the engine does to one board's NVM; raises on any failure."""
    from station.errors import DeviceError

    ident = client.identity()
    uid = ident.uid
    status = client.nvm_status()
    slots = (client.read_slot(0), client.read_slot(1))
    seq = nvm.next_sequence(slots[0], slots[1], uid)
    # the board commits into the slot it does not run (SPEC §5.4), which after an earlier
    # attempt that committed but never reset is not the one the newest-slot rule suggests
    newest = nvm.select_boot_slot(slots[0], slots[1], uid)
    runs = status.active_slot if status.active_slot is not None else newest
    target = 0 if runs is None else 1 - runs
    record = _record(uid, seq, tag)
    built.append(record)
    client.unlock(secret, uid)
    client.stage(record)
    res = client.commit()
    if res.slot != target or res.sequence != seq:
        raise DeviceError(f"commit went to slot {res.slot} seq {res.sequence}")
    if client.read_slot(target) != record:
        raise DeviceError("readback differs")
    v = client.verify(target)
    if not v.valid or v.crc32 != nvm.record_crc(record):
        raise DeviceError("verify failed")
    client.reset()
    time.sleep(0.06)
    deadline = time.monotonic() + 3.0
    while True:
        try:
            client.tester_present()
            break
        except Exception:  # noqa: BLE001 - rebooting
            if time.monotonic() > deadline:
                raise
            time.sleep(0.01)
    s = client.nvm_status()
    if s.active_slot != target or s.slot_seq[target] != seq:
        raise DeviceError(f"after reset slot {s.active_slot} seq {s.slot_seq}")
    if client.read(DID.NVM_ACTIVE) != record:
        raise DeviceError("after reset the active record differs")


def _wrong_records(rundir: str, built: list[bytes]) -> tuple[int, int]:
    """(valid slots, valid slots holding a record this run did not build) in the persisted flash."""
    import json
    from pathlib import Path

    valid = wrong = 0
    for f in (Path(rundir) / "nvm").glob("*.json"):
        doc = json.loads(f.read_text())
        uid = bytes.fromhex(f.stem)
        for raw in doc["slots"]:
            data = bytes.fromhex(raw)
            if nvm.check_slot(data, uid).valid:
                valid += 1
                wrong += data not in built
    return valid, wrong


#: Real seconds one cell (one link, protocol, level and segment size) may take: a link
#: on which every attempt fails slowly ends its cell with fewer attempts, reported as such.
CELL_BUDGET_S = 150.0


def noisy_cell(kind: str, protocol: str, p: float, reps: int,
               segments: tuple[int | None, ...] = (None,), fault: str | None = None) -> dict[str, Any]:
    """``reps`` transactions (or :data:`CELL_BUDGET_S`) per segment size on one fresh fleet
    with damage p."""
    import tempfile

    from mocks.fleet import default_secret
    from station.config import Config
    from station.transport.can import CanBusHub
    from station.transport.client import BoardClient

    cfg = Config()
    rundir = tempfile.mkdtemp(prefix="bench-nvm-")
    # UART: flipped bits; CAN: `corrupt` is bit errors that the controllers retransmit
    # (bus time, nothing lost); the segment sweep's CAN `drop` loses frames whole
    fault = fault or "corrupt"
    fleet = _fleet(kind, f"{fault}={p!r}" if p else "", protocol, rundir)
    hub = CanBusHub()
    built: list[bytes] = []
    out: dict[str, Any] = {"kind": kind, "protocol": protocol, "p": p, "reps": reps, "by_segment": {}}
    secret = default_secret()
    try:
        link = _open_link(kind, fleet.targets[0], hub)
        log = PduLog()
        log.attach(link.connection())
        tag = 0
        for seg in segments:
            times: list[float] = []
            errors: list[str] = []
            wire: list[float] = []
            attempts = 0
            cell_t0 = time.monotonic()
            for _ in range(reps):
                if time.monotonic() - cell_t0 > CELL_BUDGET_S:
                    break
                attempts += 1
                tag += 1
                client = BoardClient(link.connection(), request_timeout=cfg.timeouts.request_s,
                                     retries=cfg.retries.service, segment=seg)
                log.take()
                t0 = time.perf_counter()
                try:
                    full_transaction(client, secret, tag, built)
                except Exception as exc:  # noqa: BLE001 - a failed attempt is a data point
                    errors.append(f"{type(exc).__name__}: {exc}"[:200])
                else:
                    times.append(time.perf_counter() - t0)
                    pdus = log.take()
                    wire.append(uart_bytes(pdus) * 10 / UART_BAUD if kind == "serial"
                                else can_frames(pdus) * CAN_BITS_PER_FRAME / 500_000)
                finally:
                    client.close()
                # whatever happened, start the next attempt from a settled board
                time.sleep(0.1)
            out["by_segment"][str(seg)] = {
                "ok": len(times), "reps": attempts, "success": len(times) / max(1, attempts),
                "median_s": median(times) if times else math.nan,
                "wire_s": median(wire) if wire else math.nan, "errors": errors[:5]}
        link.close()
    finally:
        hub.shutdown()
        fleet.stop()
    out["valid_slots"], out["wrong_records"] = _wrong_records(rundir, built)
    import shutil

    shutil.rmtree(rundir, ignore_errors=True)
    return out


LEVELS = (0.0, 0.001, 0.005, 0.01, 0.02)
#: 5c's sizes: on CAN those that fill their last ISO-TP frame (1 + size = 6 + 7k bytes)
SEGMENTS = {"serial": (16, 24, 32, 48, 64, 96, 128, 192, 256),
            "can": (33, 61, 124, 250, 648)}
#: 5c's damage levels: the goal's 1 % on the UART; on CAN 0.1 %, where a transaction of
#: this mock still completes in a cell's time (a lost ISO-TP first or flow-control frame
#: costs the sender's N_Bs, 1 s: SPEC §5.11)
SWEEP_LEVELS = {"serial": (0.0, 0.01), "can": (0.0, 0.001)}


def noisy_table(levels: tuple[float, ...], reps: int, transports: tuple[str, ...]) -> dict[str, Any]:
    cells: dict[str, Any] = {}
    for kind in transports:
        for protocol in ("1.0", "1.1"):
            for p in levels:
                cells[f"{kind}/{protocol}/{p!r}"] = noisy_cell(kind, protocol, p, reps)
    return cells


def segment_sweep(segments: dict[str, tuple[int, ...]], reps: int,
                  transports: tuple[str, ...]) -> dict[str, Any]:
    return {f"{kind}/{p!r}": noisy_cell(kind, "1.1", p, reps, segments[kind],
                                        fault="corrupt" if kind == "serial" else "drop")
            for kind in transports for p in SWEEP_LEVELS[kind]}


def _cell(d: dict[str, Any], seg: str = "None") -> dict[str, Any]:
    c: dict[str, Any] = d["by_segment"][seg]
    return c


def _ms(v: float) -> str:
    return "—" if not math.isfinite(v) else f"{v * 1e3:.0f}"


def run(quick: bool = False, levels: tuple[float, ...] = LEVELS, reps: int | None = None,
        transports: tuple[str, ...] = ("serial", "can"),
        segments: dict[str, tuple[int, ...]] | None = None, sweep: bool = True) -> PartResult:
    import logging

    # the reset step polls TesterPresent while the board reboots; udsoncan logs each GeneralReject
    logging.getLogger("UdsClient").setLevel(logging.CRITICAL)
    logging.getLogger("isotp").setLevel(logging.CRITICAL)  # a lost frame is a warning per frame
    t0 = time.perf_counter()
    step_reps = 3 if quick else 7
    noisy_reps = reps if reps is not None else (4 if quick else 20)
    ser = run_transport("serial", step_reps)
    can = run_transport("can", step_reps)
    noisy = noisy_table(levels, noisy_reps, transports)
    segments = segments or SEGMENTS
    sweep_data = (segment_sweep(segments, max(2, noisy_reps // 4), transports)
                  if sweep else {})

    def wire_uart(d: dict[str, Any]) -> float:
        return float(d["uart_bytes"]) * 10 / UART_BAUD

    def wire_can(d: dict[str, Any], rate: int) -> float:
        return float(d["can_frames"]) * CAN_BITS_PER_FRAME / rate

    ser_wire = sum(wire_uart(d) for d in ser["steps"].values())
    can_wire = {r: sum(wire_can(d, r) for d in can["steps"].values()) for r in CAN_BITRATES}
    figs = [
        Figure("nvm.serial.measured_s", ser["total_s"], "s", None, note="pty (no baud rate enforced), median"),
        Figure("nvm.serial.wire_s_115200", ser_wire, "s", None,
               note=f"{sum(d['uart_bytes'] for d in ser['steps'].values()):,} B on the wire, 10 bits/B"),
        Figure("nvm.serial.link_limited_s", ser["total_s"] + ser_wire, "s", None, note="measured + wire"),
        Figure("nvm.serial.measured_over_wire", ser["total_s"] / ser_wire, "x", None),
        Figure("nvm.can.measured_s", can["total_s"], "s", None, note="udp_multicast (no bit rate enforced), median"),
        Figure("nvm.can.wire_s_500k", can_wire[500_000], "s", None,
               note=f"{sum(d['can_frames'] for d in can['steps'].values())} ISO-TP frames x 135 bits"),
        Figure("nvm.can.link_limited_s_500k", can["total_s"] + can_wire[500_000], "s", None),
        Figure("nvm.can.wire_s_1M", can_wire[1_000_000], "s", None),
    ]
    for kind in transports:
        for protocol in ("1.0", "1.1"):
            key = f"{kind}/{protocol}/0.01"
            clean = f"{kind}/{protocol}/0.0"
            if key in noisy and clean in noisy:
                c1, c0 = _cell(noisy[key]), _cell(noisy[clean])
                tag = protocol.replace(".", "")
                figs.append(Figure(f"nvm.noisy.{kind}.v{tag}.success_at_1pct", c1["success"], "", 1.0,
                                   note=f"{c1['ok']}/{c1['reps']} single attempts"))
                if protocol == "1.1":
                    ok = c0["ok"] and c1["ok"]
                    ratio = c1["median_s"] / c0["median_s"] if ok else math.inf
                    figs.append(Figure(f"nvm.noisy.{kind}.v11.time_ratio_at_1pct", ratio, "x", 2.0,
                                       higher_is_better=False,
                                       note="measured median at 1 % / clean, same run (no "
                                            "baud or bit rate enforced)"))
                    ll = ((c1["median_s"] + c1["wire_s"]) / (c0["median_s"] + c0["wire_s"])
                          if ok else math.inf)
                    figs.append(Figure(f"nvm.noisy.{kind}.v11.link_limited_ratio_at_1pct", ll,
                                       "x", 2.0, higher_is_better=False,
                                       note="(measured + wire) at 1 % / clean: the estimate "
                                            "for a link that runs at its rate"))
        wrong = sum(d["wrong_records"] for k, d in noisy.items() if k.startswith(kind))
        figs.append(Figure(f"nvm.noisy.{kind}.wrong_records", wrong, "", 0.0, higher_is_better=False,
                           note="valid slots holding a record no transaction built"))
    rows = ["| step | UART B | UART wire (ms) | pty measured (ms) | CAN frames | CAN wire 500k (ms) | CAN measured (ms) |",
            "|---|---|---|---|---|---|---|"]
    for s in STEPS:
        a, c = ser["steps"][s], can["steps"][s]
        rows.append(f"| {s} | {a['uart_bytes']:,} | {wire_uart(a) * 1e3:.1f} | {a['measured_s'] * 1e3:.1f} | "
                    f"{c['can_frames']} | {wire_can(c, 500_000) * 1e3:.2f} | {c['measured_s'] * 1e3:.1f} |")
    rows.append(f"| **total** | {sum(d['uart_bytes'] for d in ser['steps'].values()):,} | {ser_wire * 1e3:.1f} | "
                f"{ser['total_s'] * 1e3:.1f} | {sum(d['can_frames'] for d in can['steps'].values())} | "
                f"{can_wire[500_000] * 1e3:.2f} | {can['total_s'] * 1e3:.1f} |")
    nrows = ["| link | protocol | damage / byte | success | median measured (ms) | × clean | wire (ms) | measured + wire, × clean | valid slots / wrong |",
             "|---|---|---|---|---|---|---|---|---|"]
    for key, d in noisy.items():
        kind, protocol, p = key.split("/")
        c = _cell(d)
        c0 = _cell(noisy[f"{kind}/{protocol}/0.0"]) if f"{kind}/{protocol}/0.0" in noisy else None
        both = bool(c0 and c0["ok"] and c["ok"])
        ratio = f"{c['median_s'] / c0['median_s']:.2f}" if both and c0 else "—"
        ll = (f"{_ms(c['median_s'] + c['wire_s'])} ms, "
              f"{(c['median_s'] + c['wire_s']) / (c0['median_s'] + c0['wire_s']):.2f}"
              if both and c0 else "—")
        nrows.append(f"| {'UART pty, corrupt' if kind == 'serial' else 'CAN udp_multicast, corrupt'} | "
                     f"{protocol} | {float(p) * 100:g} % | {c['ok']}/{c['reps']} | "
                     f"{_ms(c['median_s'])} | {ratio} | {_ms(c['wire_s'])} | {ll} | "
                     f"{d['valid_slots']} / {d['wrong_records']} |")
    srows: list[str] = []
    for kind in transports:
        sizes = segments[kind]
        srows += ["", f"| {kind} | damage / byte | " + " | ".join(f"{s} B" for s in sizes) + " |",
                  "|---|---|" + "---|" * len(sizes)]
        for key, d in sweep_data.items():
            k, p = key.split("/")
            if k != kind:
                continue
            cells = []
            for s in sizes:
                c = d["by_segment"][str(s)]
                cells.append(f"{_ms(c['median_s'])} + {_ms(c['wire_s'])} ({c['ok']}/{c['reps']})")
            srows.append(f"| {kind} | {float(p) * 100:g} % | " + " | ".join(cells) + " |")
    first_errors = {k: _cell(d)["errors"][:1] for k, d in noisy.items() if _cell(d)["errors"]}
    md = (
        f"**5a.** Medians of {step_reps} transactions per transport, each a real write of a 648-byte record "
        "that the board commits, proves and boots from (v1.1 transfers). Ptys and udp_multicast do not "
        "enforce a bit rate: *measured* is the software's time, *wire* the bytes' time on a real link, "
        "*link-limited* their sum.\n\n"
        + table(figs) + "\n" + "\n".join(rows) + "\n"
        + f"\n**5b. v1.0 against v1.1, same run.** {noisy_reps} single attempts per cell of the whole "
        "sequence (status and both slots as found, unlock, write, commit, readback + VERIFY, reset, status + "
        "active record); median time of the successful ones; *wire* is their median bytes' time at 115,200 "
        "baud / 500 kbit/s; *valid slots / wrong* is read from the fleet's persisted flash afterwards.\n\n"
        + "\n".join(nrows) + "\n"
        + (("\nFirst error per failing cell: " + "; ".join(f"`{k}`: {v[0]}" for k, v in first_errors.items())
            + "\n") if first_errors else "")
        + (("\n**5c. Segment size** (v1.1; median of the whole sequence: measured ms + its "
            "bytes' wire ms (115,200 baud / 500 kbit/s), successes/attempts; UART damage is "
            "`corrupt`, CAN damage `drop`, frames lost whole):\n"
            + "\n".join(srows) + "\n") if sweep_data else "")
    )
    cmd = "python -m bench --only nvm" + (" --quick" if quick else "")
    return PartResult(part="nvm", title="5. NVM transaction time, and v1.0 against v1.1 on a noisy link",
                      command=cmd, figures=figs, markdown=md,
                      data={"serial": ser, "can": can, "noisy": noisy,
                            "segments": sweep_data},
                      elapsed_s=time.perf_counter() - t0, quick=quick)


def _main() -> None:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m bench.nvm_txn", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--levels", default=",".join(repr(x) for x in LEVELS))
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--transports", default="serial,can")
    ap.add_argument("--segments", default=None,
                    help="sizes for 5c on both links (default: per link, see SEGMENTS)")
    ap.add_argument("--no-sweep", action="store_true")
    a = ap.parse_args()
    sizes = None if a.segments is None else tuple(int(x) for x in a.segments.split(","))
    r = run(a.quick, tuple(float(x) for x in a.levels.split(",")), a.reps,
            tuple(a.transports.split(",")),
            None if sizes is None else {"serial": sizes, "can": sizes}, not a.no_sweep)
    for f in r.figures:
        print(f.line())
    print(r.markdown)


if __name__ == "__main__":
    _main()
