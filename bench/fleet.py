"""Part 8: the simulated fleet's own cost, the largest fleet each speed sustains, CAN bus load.

Every run starts ``python -m mocks fleet`` as its own process (as ``--simulate``
does) and a *driver* in this process that stands in for the station's reading:
it writes the stream-start request to every pty (UART framing) and every CAN node
(an ISO-TP single frame on 0x600 + n), then reads every pty and every bus port
without decoding more than it must (it counts UART bytes and CAN datagrams). The
fleet's CPU is read from ``/proc/<pid>/stat`` (user + system) over a measuring
window after a warm-up, so the driver's own CPU is not in it.

Before/after. "before" is commit 151760f's ``mocks/`` and ``firmware_protocol/``
(``git archive`` into a temporary directory, run by the same interpreter in the
same session, alternating with "after", the working tree); its boards stream
as fast as their clock says, whatever the link, so the comparison is made where
both send the same samples:

- idle: 32 UART + 32 CAN boards at x120, nobody streaming: CPU per board;
- UART: 32 boards at 5 Hz x 120 (19,200 samples/s; 921,600-baud ports carry
  29 Hz at x120, so "after" sends every sample too): CPU per 1,000 samples/s,
  the idle cost taken off;
- CAN: 8 boards at 5 Hz x 30 on one bus (1,200 samples/s, 3,600 frames/s: 49 %
  of the 1 Mbit/s bus "after" simulates; "before" has no bitrate).

Largest fleet per speed. N boards, half UART at 5 Hz (921,600 baud), half CAN on
four 1 Mbit/s buses (more where 1 Hz would not fit in 70 % of four), each CAN
board at the rate a station keeping its bus at 70 % would ask (at most 5 Hz, at
least 1 Hz: the CAN load is then set by the buses, as on a real chamber); sustained means the fleet's own status
(``--json`` status lines) shows, over the window, no sample skipped and at most
0.1 % of the samples made late (later than a tick + ``mocks.fleet.LATE_S``): a
fleet that cannot keep up falls behind on every tick, while one descheduled once
by a busy neighbour catches up, and the machine is shared. The station is not running
beside it here (the driver reads instead): the end-to-end figures with the
station are part 6's.

Bus load. 32 CAN boards on one bus at the rate the fleet allows them (its equal
share, SPEC §5.3 ``max_rate``): the load the station would plan (boards x rate x
speed x 405 bits, SPEC §4) against what the simulated bus carried (its own
counters, board and station frames, from the status lines) and what the driver
received, as a share of the configured bitrate.

Every figure is a median of ``repeats`` runs (3; 1 with ``--quick``), on a
machine whose two cores other developers share: read the ratios first.

    python -m bench --only fleet [--quick]
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import selectors
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .common import ROOT, Figure, PartResult, fmt, main_part, median, table

BASE_COMMIT = "151760f"
GROUP = "239.74.163.2"
RATE_HZ = 5
CLK_TCK = os.sysconf("SC_CLK_TCK")
SAMPLE_BYTES = 26
CAN_FRAME_BITS = 135
SPEEDS = (30.0, 60.0, 120.0, 240.0)
SIZES = (16, 32, 64, 128)
#: at most this share of a window's samples may be made late for "sustained"
LATE_SHARE = 0.001
SCAN_BUSES = 4
SCAN_BITRATE = 1_000_000
BUS_SHARE = 0.7


def extract_base(commit: str, into: Path) -> Path:
    """The old fleet's code: ``git archive`` of mocks/ and firmware_protocol/ at ``commit``."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "mocks", "firmware_protocol"],
                         capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    return into


def free_ports(count: int) -> int:
    """The first of ``count`` consecutive free UDP ports (the station's own helper)."""
    from station.simulate import free_udp_ports

    return free_udp_ports(count)


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


@dataclass
class FleetProc:
    """One ``python -m mocks fleet --json`` process and what it printed."""

    proc: subprocess.Popen[str]
    boards: list[dict[str, Any]]
    info: dict[str, Any]
    statuses: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def start(cls, cwd: Path, args: list[str], timeout: float = 60.0) -> FleetProc:
        cmd = [sys.executable, "-m", "mocks", "fleet", "--json", "--exit-on-stdin-eof", *args]
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        proc = subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env)
        assert proc.stdout is not None and proc.stderr is not None
        threading.Thread(target=proc.stderr.read, daemon=True).start()
        boards: list[dict[str, Any]] = []
        info: dict[str, Any] = {}
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError(f"fleet exited: {' '.join(cmd)}")
            if line.strip() == "ready":  # (a fleet that refuses its links exits first)
                break
            obj = json.loads(line)
            if "transport" in obj:
                boards.append(obj)
            else:
                info = obj
        fp = cls(proc, boards, info)
        threading.Thread(target=fp._follow, daemon=True).start()
        return fp

    def _follow(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with contextlib.suppress(json.JSONDecodeError):
                obj = json.loads(line)
                doc = obj.get("status") or obj.get("summary")
                if doc:
                    self.statuses.append(doc)

    def stop(self) -> None:
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


class Driver:
    """Starts every board's stream and reads everything, as cheaply as a reader can."""

    def __init__(self, boards: list[dict[str, Any]]) -> None:
        self.sel = selectors.DefaultSelector()
        self.ptys: list[int] = []
        self.socks: dict[int, socket.socket] = {}
        self.uart_bytes = 0
        self.can_datagrams = 0
        self._stop = threading.Event()
        for b in boards:
            if b["transport"] == "serial":
                fd = os.open(b["url"], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
                tty.setraw(fd)
                self.ptys.append(fd)
                self.sel.register(fd, selectors.EVENT_READ, "uart")
            elif b["port"] not in self.socks:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
                s.bind(("", b["port"]))
                s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                             socket.inet_aton(GROUP) + struct.pack("@I", 0))
                s.setblocking(False)
                self.socks[b["port"]] = s
                self.sel.register(s, selectors.EVENT_READ, "can")
        self._boards = boards
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def start_streams(self, rate: int, can_rate: int | None = None) -> None:
        from firmware_protocol.framing import encode_frame
        from firmware_protocol.messages import uds_payload
        from mocks.can_link import pack_datagram

        ptys = iter(self.ptys)
        for b in self._boards:
            r = rate if b["transport"] == "serial" or can_rate is None else can_rate
            req = b"\x31\x01\x02\x00" + r.to_bytes(2, "little")
            if b["transport"] == "serial":
                os.write(next(ptys), encode_frame(uds_payload(req)))
            else:
                s = self.socks[b["port"]]
                frame = bytes([len(req)]) + req + b"\xcc" * (7 - len(req))
                s.sendto(pack_datagram(0x600 + b["node_id"], frame, time.time()),
                         (GROUP, b["port"]))

    def _read(self) -> None:
        while not self._stop.is_set():
            for key, _ in self.sel.select(0.05):
                if key.data == "uart":
                    with contextlib.suppress(BlockingIOError, OSError):
                        while data := os.read(key.fd, 1 << 16):
                            self.uart_bytes += len(data)
                else:
                    sock = key.fileobj
                    assert isinstance(sock, socket.socket)
                    with contextlib.suppress(BlockingIOError):
                        while True:
                            sock.recv(2048)
                            self.can_datagrams += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for fd in self.ptys:
            os.close(fd)
        for s in self.socks.values():
            s.close()


@dataclass
class Window:
    """What one measuring window saw."""

    wall_s: float
    cpu_s: float
    uart_bytes: int
    can_datagrams: int
    status: dict[str, Any] | None = None
    first_status: dict[str, Any] | None = None

    @property
    def cores(self) -> float:
        return self.cpu_s / self.wall_s

    @property
    def samples_per_s(self) -> float:
        return (self.uart_bytes / SAMPLE_BYTES + self.can_datagrams / 3) / self.wall_s


@contextlib.contextmanager
def running(cwd: Path, args: list[str]) -> Iterator[tuple[FleetProc, Driver]]:
    fleet = FleetProc.start(cwd, args)
    driver = Driver(fleet.boards)
    try:
        yield fleet, driver
    finally:
        driver.close()
        fleet.stop()


def measure(cwd: Path, args: list[str], rate: int | None, warm_s: float,
            window_s: float, can_rate: int | None = None) -> Window:
    with running(cwd, args) as (fleet, driver):
        if rate is not None:
            driver.start_streams(rate, can_rate)
        time.sleep(warm_s)
        c0, t0 = proc_cpu_s(fleet.proc.pid), time.monotonic()
        u0, d0, n0 = driver.uart_bytes, driver.can_datagrams, len(fleet.statuses)
        time.sleep(window_s)
        c1, t1 = proc_cpu_s(fleet.proc.pid), time.monotonic()
        w = Window(t1 - t0, c1 - c0, driver.uart_bytes - u0, driver.can_datagrams - d0)
        if len(fleet.statuses) > n0:
            w.first_status = fleet.statuses[n0 - 1] if n0 else None
            w.status = fleet.statuses[-1]
        return w


def common_args(n_serial: int, n_can: int, speed: float, port: int) -> list[str]:
    return ["--serial", str(n_serial), "--can", str(n_can), "--speed", f"{speed:g}",
            "--can-interface", "udp_multicast", "--can-port", str(port), "--seed", "3"]


def buses_for_1hz(n_can: int, speed: float, bitrate: int = SCAN_BITRATE) -> int:
    """Buses needed so that each board's 70 % share is still 1 Hz at ``speed``."""
    per_bus = max(1, math.floor(BUS_SHARE * bitrate / (CAN_FRAME_BITS * 3) / speed))
    return math.ceil(n_can / per_bus)


def can_rate_for(n_can: int, buses: int, speed: float, bitrate: int = SCAN_BITRATE) -> int:
    """The rate a station keeping each bus at 70 % would ask: at most 5 Hz, at least 1."""
    per_bus = max(1, math.ceil(n_can / max(1, buses)))
    share = BUS_SHARE * bitrate / (CAN_FRAME_BITS * 3) / per_bus / speed
    return max(1, min(RATE_HZ, math.floor(share)))


def before_after(base: Path, repeats: int, warm_s: float, window_s: float) -> dict[str, Any]:
    """Old and new fleet alternately, same boards, same session."""
    runs: dict[str, dict[str, list[Window]]] = {}
    new_can = ["--can-buses", "8", "--can-bitrate", "1000000"]
    cases: dict[str, tuple[int, int, float, int | None, dict[str, list[str]]]] = {
        "idle": (32, 32, 120.0, None, {"before": [], "after": new_can}),
        "uart": (32, 0, 120.0, RATE_HZ, {"before": [], "after": []}),
        "can": (0, 8, 30.0, RATE_HZ, {"before": [], "after": ["--can-bitrate", "1000000"]}),
    }
    for _ in range(repeats):
        for case, (ns, nc, speed, rate, extra) in cases.items():
            for which, cwd in (("before", base), ("after", ROOT)):
                port = free_ports(8)
                w = measure(cwd, common_args(ns, nc, speed, port) + extra[which], rate, warm_s,
                            window_s)
                runs.setdefault(case, {}).setdefault(which, []).append(w)
    out: dict[str, Any] = {"runs": {c: {k: [vars(w) | {"cores": w.cores,
                                                        "samples_per_s": w.samples_per_s}
                                            for w in ws] for k, ws in d.items()}
                                    for c, d in runs.items()}}
    for which in ("before", "after"):
        idle = median([w.cores for w in runs["idle"][which]]) / 64
        uart = runs["uart"][which]
        can = runs["can"][which]
        out[which] = {
            "idle_ms_per_board": 1000 * idle,
            "uart_cores": median([w.cores for w in uart]),
            "uart_samples_per_s": median([w.samples_per_s for w in uart]),
            "uart_cores_per_1k": median([(w.cores - 32 * idle) / (w.samples_per_s / 1000)
                                         for w in uart]),
            "can_cores": median([w.cores for w in can]),
            "can_samples_per_s": median([w.samples_per_s for w in can]),
            "can_cores_per_1k": median([(w.cores - 8 * idle) / (w.samples_per_s / 1000)
                                        for w in can]),
        }
    return out


def sustained(status: dict[str, Any] | None, first: dict[str, Any] | None) -> bool:
    """Within the window (status line deltas): no sample skipped, and at most
    :data:`LATE_SHARE` of the samples made late. A fleet that cannot keep up falls
    behind on every tick; one that a busy neighbour deschedules for 150 ms once makes
    a few samples late and catches up, and that is not what this figure is about."""
    if status is None:
        return False
    f = first or {}
    made = status["samples"] - f.get("samples", 0)
    late = status["late_samples"] - f.get("late_samples", 0)
    return (made > 0 and late <= LATE_SHARE * made
            and status["skipped_samples"] - f.get("skipped_samples", 0) == 0)


def transport_floor(burst: int, rate_per_s: float, seconds: float) -> dict[str, float]:
    """CPU per CAN frame of the bare transport: python-can datagrams sent by a plain
    socket in bursts, one reader process draining them; what no fleet can go below."""
    from mocks.can_link import pack_datagram

    port = free_ports(1)
    reader = subprocess.Popen([sys.executable, "-c", _READER, str(port)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    assert reader.stdout is not None and reader.stdin is not None
    reader.stdout.readline()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 1))
    data = pack_datagram(0x101, bytes(8), time.time())
    sent = 0
    t0, w0 = os.times(), time.monotonic()
    while time.monotonic() - w0 < seconds:
        for _ in range(burst):
            tx.sendto(data, (GROUP, port))
        sent += burst
        time.sleep(burst / rate_per_s)
    t1 = os.times()
    tx.close()
    reader.stdin.close()
    got = int(reader.stdout.readline() or 0)
    reader.wait(5)
    return {"user_us": (t1.user - t0.user) / sent * 1e6, "sys_us": (t1.system - t0.system) / sent * 1e6,
            "frames": sent, "received": got}


_READER = """
import select, socket, struct, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
s.bind(("", int(sys.argv[1])))
s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
             socket.inet_aton("239.74.163.2") + struct.pack("@I", 0))
s.setblocking(False)
print("ready", flush=True)
n = 0
while True:
    r, _, _ = select.select([s, sys.stdin], [], [], 1.0)
    try:
        while True:
            s.recv(2048)
            n += 1
    except BlockingIOError:
        pass
    if sys.stdin in r and not sys.stdin.read(1):
        break
print(n, flush=True)
"""


def scan(repeats: int, warm_s: float, window_s: float, speeds: tuple[float, ...],
         sizes: tuple[int, ...]) -> list[dict[str, Any]]:
    rows = []
    for speed in speeds:
        for n in sizes:
            ns, nc = n // 2, n - n // 2
            k = min(nc, max(SCAN_BUSES, buses_for_1hz(nc, speed)))
            can_rate = can_rate_for(nc, k, speed)
            oks, cores, lags, rates = [], [], [], []
            for _ in range(repeats):
                port = free_ports(k)
                args = common_args(ns, nc, speed, port) + [
                    "--can-buses", str(k), "--can-bitrate", str(SCAN_BITRATE),
                    "--status-interval", "0.5"]
                w = measure(ROOT, args, RATE_HZ, warm_s, window_s, can_rate)
                oks.append(sustained(w.status, w.first_status))
                cores.append(w.cores)
                rates.append(w.samples_per_s)
                lags.append(float((w.status or {}).get("max_lag_s", math.nan)))
            rows.append({"speed": speed, "boards": n, "buses": k, "can_rate_hz": can_rate,
                         "sustained": sum(oks) * 2 > len(oks), "runs_ok": sum(oks),
                         "runs": len(oks), "cores": median(cores), "samples_per_s": median(rates),
                         "max_lag_s": median(lags)})
            if not rows[-1]["sustained"]:
                break  # larger fleets at this speed will not do better
    return rows


def bus_load(repeats: int, warm_s: float, window_s: float) -> list[dict[str, Any]]:
    """32 CAN boards on one bus at their share: planned vs carried vs received."""
    rows = []
    for bitrate, speed in ((500_000, 30.0), (1_000_000, 30.0), (1_000_000, 60.0)):
        from mocks.wire import can_max_rate

        rate = can_max_rate(bitrate, speed, 32)
        for r in sorted({1, rate}):
            carried, received = [], []
            for _ in range(repeats):
                port = free_ports(1)
                args = common_args(0, 32, speed, port) + [
                    "--can-bitrate", str(bitrate), "--status-interval", "0.5"]
                w = measure(ROOT, args, r, warm_s, window_s)
                st, f = w.status or {}, w.first_status or {}
                b1 = (st.get("buses") or [{}])[0]
                b0 = (f.get("buses") or [{}])[0]
                dt = st.get("t_s", 0.0) - f.get("t_s", 0.0)
                bits = (b1.get("board_bits", 0) + b1.get("host_bits", 0)
                        - b0.get("board_bits", 0) - b0.get("host_bits", 0))
                carried.append(bits / dt / bitrate if dt > 0 else math.nan)
                received.append(w.can_datagrams * CAN_FRAME_BITS / w.wall_s / bitrate)
            rows.append({"bitrate": bitrate, "speed": speed, "rate_hz": r, "max_rate": rate,
                         "planned": 32 * r * speed * 3 * CAN_FRAME_BITS / bitrate,
                         "carried": median(carried), "received": median(received)})
    return rows


def run(quick: bool = False) -> PartResult:
    t0 = time.perf_counter()
    repeats = 1 if quick else 3
    warm, window = (2.0, 4.0) if quick else (3.0, 10.0)
    speeds = (30.0, 120.0) if quick else SPEEDS
    sizes = (16, 64) if quick else SIZES
    with tempfile.TemporaryDirectory(prefix="bench-fleet-base-") as tmp:
        base = extract_base(BASE_COMMIT, Path(tmp))
        ba = before_after(base, repeats, warm, window)
    largest = scan(repeats, warm, window, speeds, sizes)
    load = bus_load(repeats, warm, window)
    floor = [transport_floor(72, 3600.0, window / 2) for _ in range(repeats)]
    floor_us = median([f["user_us"] + f["sys_us"] for f in floor])
    b, a = ba["before"], ba["after"]
    figs = [
        Figure("fleet.idle_ms_per_board", a["idle_ms_per_board"], "ms CPU/s", None,
               higher_is_better=False,
               note=f"before {b['idle_ms_per_board']:.2f}; 32 UART + 32 CAN at x120, not streaming"),
        Figure("fleet.uart.cores", a["uart_cores"], "cores", None, higher_is_better=False,
               note=f"before {b['uart_cores']:.3f}; 32 UART boards, 5 Hz x 120, "
                    f"{a['uart_samples_per_s']:,.0f} samples/s (before {b['uart_samples_per_s']:,.0f})"),
        Figure("fleet.uart.cores_per_1k_samples_s", a["uart_cores_per_1k"], "cores", None,
               higher_is_better=False, note=f"before {b['uart_cores_per_1k']:.4f}"),
        Figure("fleet.uart.speedup", b["uart_cores_per_1k"] / a["uart_cores_per_1k"], "x", None,
               note="CPU per 1,000 samples/s, before / after"),
        Figure("fleet.can.cores_per_1k_samples_s", a["can_cores_per_1k"], "cores", None,
               higher_is_better=False,
               note=f"before {b['can_cores_per_1k']:.4f}; 8 CAN boards, 5 Hz x 30, one bus"),
        Figure("fleet.can.speedup", b["can_cores_per_1k"] / a["can_cores_per_1k"], "x", None,
               note="CPU per 1,000 samples/s, before / after"),
        Figure("fleet.can.us_per_frame", a["can_cores_per_1k"] / 3 * 1e3, "µs CPU", None,
               higher_is_better=False, note="after; 3 frames a sample"),
        Figure("fleet.can.transport_floor_us_per_frame", floor_us, "µs CPU", None,
               higher_is_better=False,
               note="a bare socket sending the same datagrams, 72 a burst, 3,600/s"),
    ]
    for speed in speeds:
        ok = [r for r in largest if r["speed"] == speed and r["sustained"]]
        figs.append(Figure(f"fleet.largest_sustained.x{speed:g}",
                           float(max((r["boards"] for r in ok), default=0)), "boards", None,
                           note=f"of {', '.join(map(str, sizes))}; half UART (5 Hz), half CAN "
                                "(4 buses at 70 %)"))
    md = _markdown(ba, largest, load, figs, repeats, window)
    return PartResult(part="fleet", title="8. The simulated fleet",
                      command="python -m bench --only fleet" + (" --quick" if quick else ""),
                      figures=figs, markdown=md,
                      data={"before_after": ba, "largest": largest, "bus_load": load,
                            "transport_floor": floor, "base_commit": BASE_COMMIT},
                      elapsed_s=time.perf_counter() - t0, quick=quick)


def _markdown(ba: dict[str, Any], largest: list[dict[str, Any]], load: list[dict[str, Any]],
              figs: list[Figure], repeats: int, window: float) -> str:
    b, a = ba["before"], ba["after"]
    lines = [
        f"Medians of {repeats} run(s), {window:g} s windows; \"before\" is commit {BASE_COMMIT} "
        "(extracted with `git archive`, run in the same session, alternating with \"after\").",
        "",
        table(figs),
        "| case | before: cores | before: samples/s | after: cores | after: samples/s |",
        "|---|---|---|---|---|",
        f"| 64 boards idle (x120) | {64 * b['idle_ms_per_board'] / 1000:.3f} | 0 | "
        f"{64 * a['idle_ms_per_board'] / 1000:.3f} | 0 |",
        f"| 32 UART, 5 Hz x 120 | {b['uart_cores']:.3f} | {b['uart_samples_per_s']:,.0f} | "
        f"{a['uart_cores']:.3f} | {a['uart_samples_per_s']:,.0f} |",
        f"| 8 CAN, 5 Hz x 30 | {b['can_cores']:.3f} | {b['can_samples_per_s']:,.0f} | "
        f"{a['can_cores']:.3f} | {a['can_samples_per_s']:,.0f} |",
        "",
        "Largest fleet per speed (half UART at 5 Hz, 921,600 baud; half CAN on four 1 Mbit/s "
        "buses at the rate that keeps each bus at 70 %; the driver reads, the station is not "
        "running):",
        "",
        "| speed | boards | CAN buses | CAN Hz | sustained (runs) | fleet cores | samples/s | "
        "max lag s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in largest:
        lines.append(f"| x{r['speed']:g} | {r['boards']} | {r['buses']} | {r['can_rate_hz']} | "
                     f"{'yes' if r['sustained'] else 'no'} ({r['runs_ok']}/{r['runs']}) | "
                     f"{r['cores']:.3f} | {r['samples_per_s']:,.0f} | {fmt(r['max_lag_s'])} |")
    lines += [
        "",
        "32 CAN boards on one bus (their equal share: SPEC §5.3 `max_rate`); planned = "
        "boards x rate x speed x 3 frames x 135 bits / bitrate; carried = the simulated bus's "
        "own bit count (board and station frames); received = datagrams the driver got x 135:",
        "",
        "| bitrate | speed | rate Hz (max_rate) | planned | carried | received |",
        "|---|---|---|---|---|---|",
    ]
    for r in load:
        lines.append(f"| {r['bitrate']:,} | x{r['speed']:g} | {r['rate_hz']} ({r['max_rate']}) | "
                     f"{r['planned']:.1%} | {r['carried']:.1%} | {r['received']:.1%} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main_part(run)
