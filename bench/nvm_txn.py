"""Part 5: NVM transaction time over a pty (UART) and over CAN, against the bytes' time on the link.

One simulated board of each kind (a separate ``python -m mocks fleet``
process, as ``--simulate`` starts it), the station's own client
(``station.transport.client.BoardClient`` over ``station.transport.links.SerialLink`` /
``CanLink``), and the steps of the engine's transaction
(``BoardRunner._transaction`` / ``_prove``), each timed:

  unlock    DiagnosticSessionControl extended + SecurityAccess seed/key
  write     WriteDataByIdentifier NVM_STAGE, the 648-byte record
  commit    RoutineControl COMMIT
  readback  ReadDataByIdentifier of the written slot + RoutineControl VERIFY
  reset     ECUReset, then TesterPresent every 10 ms until the board answers
  readback  NVM_STATUS + NVM_ACTIVE after the reset

Every UDS PDU is logged at the connection, so each step's time on the wire
follows from its bytes: UART frames (COBS + CRC + delimiter) at 10 bits a
byte and 115,200 baud; CAN as ISO-TP frames (single frame, or first frame +
consecutive frames + the receiver's flow control) at 135 bits each (SPEC
§4's worst case with stuffing) at 500 kbit/s (SPEC default) and 1 Mbit/s.
Neither a pty nor udp_multicast enforces a bit rate, so the *measured* time
is the software's (station, mock, OS); a real link adds its wire time, so
*link-limited* = measured + wire is the estimate for hardware (the mock's
50 ms boot time after the reset is inside *measured*).

    python -m bench --only nvm [--quick]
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

from .common import Figure, PartResult, main_part, median, table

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


def run_transport(kind: str, reps: int, can_link: str = "shipped") -> dict[str, Any]:
    from mocks.fleet import default_secret
    from station.config import Config
    from station.simulate import start_fleet
    from station.transport.client import BoardClient
    from station.transport.links import CanBusHub, CanLink, SerialLink

    cfg = Config()
    fleet = start_fleet(cfg, 1 if kind == "serial" else 0, 1 if kind == "can" else 0, seed=3)
    hub = CanBusHub()
    try:
        t = fleet.targets[0]
        link: Any
        if kind == "serial":
            link = SerialLink(t.url)
        else:
            cls = CanLink
            if can_link == "proposed":
                from .ingest import ProposedCanLink

                cls = ProposedCanLink
            link = cls(hub, t.interface, t.channel, t.node_id, port=t.port)
        deadline = time.monotonic() + 10
        while True:
            try:
                link.open()
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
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


def run(quick: bool = False) -> PartResult:
    import logging

    # the reset step polls TesterPresent while the board reboots; udsoncan logs each GeneralReject
    logging.getLogger("UdsClient").setLevel(logging.CRITICAL)
    t0 = time.perf_counter()
    reps = 3 if quick else 7
    ser = run_transport("serial", reps)
    can = run_transport("can", reps)
    canp = run_transport("can", reps, can_link="proposed")

    def wire_uart(d: dict[str, Any]) -> float:
        return d["uart_bytes"] * 10 / UART_BAUD

    def wire_can(d: dict[str, Any], rate: int) -> float:
        return d["can_frames"] * CAN_BITS_PER_FRAME / rate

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
        Figure("nvm.can.proposed_link_measured_s", canp["total_s"], "s", None,
               note="same transaction over part 1's proposed CanLink"),
    ]
    rows = ["| step | UART B | UART wire (ms) | pty measured (ms) | CAN frames | CAN wire 500k (ms) | CAN measured (ms) |",
            "|---|---|---|---|---|---|---|"]
    for s in STEPS:
        a, c = ser["steps"][s], can["steps"][s]
        rows.append(f"| {s} | {a['uart_bytes']:,} | {wire_uart(a) * 1e3:.1f} | {a['measured_s'] * 1e3:.1f} | "
                    f"{c['can_frames']} | {wire_can(c, 500_000) * 1e3:.2f} | {c['measured_s'] * 1e3:.1f} |")
    rows.append(f"| **total** | {sum(d['uart_bytes'] for d in ser['steps'].values()):,} | {ser_wire * 1e3:.1f} | "
                f"{ser['total_s'] * 1e3:.1f} | {sum(d['can_frames'] for d in can['steps'].values())} | "
                f"{can_wire[500_000] * 1e3:.2f} | {can['total_s'] * 1e3:.1f} |")
    md = (
        f"Medians of {reps} transactions per transport, each a real write of a 648-byte record that the board "
        "commits, proves and boots from. Ptys and udp_multicast do not enforce a bit rate: *measured* is the "
        "software's time, *wire* the bytes' time on a real link, *link-limited* their sum.\n\n"
        + table(figs) + "\n" + "\n".join(rows) + "\n"
        + "\nThe engine itself adds fixed waits after the reset (`time.sleep(0.2)`, then a TesterPresent poll "
        "every 0.1 s): about 0.2–0.3 s of every transaction, more than the wire time of either link. "
        f"The same transaction over the proposed CanLink: {canp['total_s'] * 1e3:.0f} ms.\n"
    )
    return PartResult(part="nvm", title="5. NVM transaction time", command="python -m bench --only nvm" + (" --quick" if quick else ""),
                      figures=figs, markdown=md, data={"serial": ser, "can": can, "can_proposed": canp},
                      elapsed_s=time.perf_counter() - t0, quick=quick)


if __name__ == "__main__":
    main_part(run)
