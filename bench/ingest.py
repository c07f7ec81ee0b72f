"""Part 1: ingest throughput of the station's live path, serial and CAN, on one core.

Serial. 64 boards' byte streams, interleaved the way the reader hands
them over (one read of ``chunk`` bytes per board per round), go through the
station's own code: ``FrameDecoder.feed_payloads`` (COBS, CRC) →
``split_payloads`` (samples) → ``BoardLink._push_samples`` — the body of
``SerialLink._on_bytes``, mirrored in :func:`reader_step` — and, every 50 ms of
line time (the engine's pump period), ``Pump.pump_once``: ``drain`` →
``WindowBuilder.feed`` (unwrap, scale, windows on the board clock) → stillness
→ ΔT gate → ``EstimatorBank.update`` for all boards at once. One thread, so
the figure is CPU time on one core (``time.thread_time``); the streams carry
samples at the line's full rate (921,600 baud, 26-byte frames: 3,545 frames/s
per board) with a temperature that steps 1.5 °C at every 4 s window boundary,
so every window is still and every window becomes an accepted point.

The physical limit: 64 UARTs at 921,600 baud, 10 bits per byte, 26 bytes per
frame = 226,855 frames/s; the issue's target is >= 250,000 samples/s.

Two builds of the same path run in one process on the same bytes:

- ``v0``       the hot path before this work: the old ``messages`` bodies
  (``bench._v0``) and the old structured-array ``drain`` (``V0SerialLink``);
- ``current``  the code as shipped (including ``drain`` joining bytes, the
  filtered CAN stacks of 051a22a and ``WindowBuilder.feed``'s fast path for an
  all-valid block inside one window, all findings of this bench).
  The bench checks that both builds produce exactly the same points.

Serial, threaded, real code. A writer process creates 64 ptys and streams
each at the UART's full rate (ptys enforce no baud rate, so the writer paces
92,160 B/s per port in 2 ms granules); the station side is 64 opened
``SerialLink`` s (pyserial; their fds on the one reader pool thread of
station/transport/serial_pool.py, exactly as shipped) and the engine's pump thread. The
station's CPU is this process's ``getrusage`` over the interval, in cores, and
*received* counts the samples that reached the windows. The same in the same
run with one reader thread per port, the design before the pool.

CAN. (a) One thread: python-can ``Message`` objects of 32 nodes in bus
order → the hub's ``_Dispatcher`` → ``CanLink._on_frame`` (assembler) →
``drain`` → the same pump; frames per CPU second against a 1 Mbit/s bus's
~8,000 frames/s (SPEC §4). (b) Threads, as the station runs: a sender
process puts the 32 nodes' sample frames on a ``udp_multicast`` bus (the
simulated bus of ``--simulate-can``) at 8,000 frames/s; this process holds
the real ``CanBusHub`` with 32 opened ``CanLink`` s (each an ISO-TP stack on
the bus's one notifier) and the pump thread; station CPU by ``getrusage``.
The shipped stacks (since 051a22a) drop other ids in their notifier
listener; repeated with no ISO-TP stacks (the floor of the sample path).

    python -m bench --only ingest [--quick]
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import json
import os
import resource
import subprocess
import sys
import time
import tty
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

import station.run.windows as station_windows
from firmware_protocol import messages
from firmware_protocol.framing import FrameDecoder, encode_frame
from firmware_protocol.messages import (
    SAMPLE_DTYPE,
    PayloadStats,
    RawSample,
    Scales,
    encode_can_sample,
    sample_payload,
)
from station.config import Config
from station.model import Target
from station.run.collect import Mode
from station.run.engine import Engine
from station.run.windows import WindowBuilder
from station.transport.base import BoardLink
from station.transport.can import CanLink, _BusEntry, _Dispatcher
from station.transport.serial import SerialLink

from . import _v0
from .common import ROOT, CpuTimer, Figure, PartResult, median, table

BAUD = 921_600
BITS_PER_BYTE = 10
SLOTS = 64
FRAME_BYTES = len(encode_frame(sample_payload(RawSample(0, 0, 0, (0, 0, 0), (0, 0, 0), 0))))
LINE_FRAMES_PER_S = BAUD / BITS_PER_BYTE / FRAME_BYTES  # one saturated UART
PHYSICAL_FRAMES_PER_S = SLOTS * LINE_FRAMES_PER_S
TARGET_SAMPLES_PER_S = 250_000.0
PUMP_S = 0.05  # Engine._pump_loop waits 50 ms between pumps
CAN_BUS_FRAMES_PER_S = 8_000.0  # SPEC §4: the ceiling of a classic 1 Mbit/s bus
CAN_BITS_PER_FRAME = 135  # SPEC §4: worst case of an 8-byte classic frame with stuffing
WINDOW_S = 4.0

#: The station code this part mirrors or subclasses; if it changes, the mirror must be reviewed.
_MIRRORED = {
    "SerialLink._on_bytes": (SerialLink._on_bytes, "5e0751d13a6a"),
    "BoardLink.drain": (BoardLink.drain, "adc628eb013c"),
    "WindowBuilder.feed": (WindowBuilder.feed, "d1ba86a2ea7f"),
}


def mirror_warnings() -> list[str]:
    out = []
    for name, (fn, want) in _MIRRORED.items():
        if want is None:
            continue
        got = hashlib.sha256(inspect.getsource(fn).encode()).hexdigest()[:12]
        if got != want:
            out.append(f"{name} changed since bench/ingest.py was written (source hash {got} != {want}); review the mirror")
    return out


# -- synthetic boards -----------------------------------------------------------------


def synth_samples(n: int, seed: int, dt_us: int, t0_c: float) -> np.ndarray:
    """n raw samples (SAMPLE_DTYPE) of a still board whose temperature steps 1.5 °C per 4 s window."""
    rng = np.random.default_rng(seed)
    s = Scales()
    t = np.arange(n, dtype=np.int64) * dt_us
    window = t // int(WINDOW_S * 1e6)
    temp = t0_c + 1.5 * window + rng.normal(0.0, 0.02, n)
    u = (temp - 25.0)[:, None]
    gyro = rng.uniform(-1, 1, 3) + rng.uniform(-0.09, 0.09, 3) * u + rng.normal(0.0, 0.05, (n, 3))
    accel = (np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.03, 0.03, 3) + rng.uniform(-0.002, 0.002, 3) * u
             + rng.normal(0.0, 0.002, (n, 3)))
    arr = np.zeros(n, SAMPLE_DTYPE)
    arr["seq"] = np.arange(n) % 65536
    arr["t_us"] = t % (1 << 32)
    arr["temp"] = np.round(temp / s.temp_lsb)
    arr["gyro"] = np.clip(np.round(gyro / s.gyro_lsb), -32767, 32767)
    arr["accel"] = np.clip(np.round(accel / s.accel_lsb), -32767, 32767)
    arr["status"] = 0
    return arr


def serial_stream(arr: np.ndarray) -> bytes:
    """The bytes a board sends for these samples (one frame per sample, SPEC §1, §3)."""
    raw = arr.tobytes()
    n = len(arr)
    return b"".join(encode_frame(b"\x02" + raw[21 * i : 21 * i + 21]) for i in range(n))


def rows(arr: np.ndarray) -> list[RawSample]:
    return [
        RawSample(int(r["seq"]), int(r["t_us"]), int(r["temp"]), tuple(int(v) for v in r["gyro"]),  # type: ignore[arg-type]
                  tuple(int(v) for v in r["accel"]), int(r["status"]))  # type: ignore[arg-type]
        for r in arr
    ]


# -- builds of the path: v0 / current --------------------------------------------------------


class V0SerialLink(SerialLink):
    """``BoardLink.drain`` as it was before 051a22a (structured ``np.concatenate``), for the v0 build.

    ``np.concatenate`` of structured arrays promotes the dtype field by field
    in Python (numpy ``_promote_fields``), ~8 µs per block; the station now
    joins the blocks' bytes (this bench's finding, adopted in 051a22a).
    """

    def drain(self) -> np.ndarray:
        with self._lock:
            blocks, self._samples, self._pending = self._samples, [], 0
        if not blocks:
            return np.empty(0, dtype=SAMPLE_DTYPE)
        return blocks[0] if len(blocks) == 1 else np.concatenate(blocks)


@contextlib.contextmanager
def build(variant: str) -> Iterator[Callable[..., Any]]:
    """Patch the station's imports for ``v0``; yield the split_payloads the reader uses."""
    if variant != "v0":
        yield messages.split_payloads
        return
    saved = (station_windows.to_physical, station_windows.TimeUnwrapper, station_windows.SeqUnwrapper)
    station_windows.to_physical = _v0.to_physical  # type: ignore[assignment]
    station_windows.TimeUnwrapper = _v0.TimeUnwrapperV0  # type: ignore[misc]
    station_windows.SeqUnwrapper = _v0.SeqUnwrapperV0  # type: ignore[misc]
    try:
        yield _v0.split_payloads
    finally:
        station_windows.to_physical, station_windows.TimeUnwrapper, station_windows.SeqUnwrapper = saved


def make_engine(targets: list[Target], variant: str) -> Engine:
    cfg = Config()
    eng = Engine(cfg, targets)
    for r in eng.runners:
        r.collector.configure(Scales(), windows=WindowBuilder(cfg, Scales()))
        r.collector.set_mode(Mode.COLLECT)
        if variant == "v0" and isinstance(r.link, SerialLink):
            r.link = V0SerialLink(r.link.url)
        r.collector.attach(r.link)
    return eng


def reader_step(link: SerialLink, decoder: FrameDecoder, pstats: PayloadStats, data: bytes,
                split: Callable[..., Any]) -> None:
    """``SerialLink._on_bytes`` (station/transport/serial.py), verbatim, on a given decoder."""
    link.stats.bytes_in += len(data)
    payloads = decoder.feed_payloads(data)
    d = decoder.stats
    link.stats.frames = d.frames
    link.stats.crc = d.crc
    link.stats.frame_errors = d.errors
    if not payloads:
        return
    batch = split(payloads, pstats)
    link.stats.unknown_type = pstats.unknown_type
    link.stats.bad_length = pstats.bad_length
    link._push_samples(batch.samples)
    for u in batch.uds:
        link.stats.uds += 1
        if not link._conn.put(u.data):
            link.stats.unsolicited += 1


@dataclass
class SerialRun:
    variant: str
    chunk: int
    samples: int
    cpu_s: float
    wall_s: float
    points: int
    windows: int
    stages: dict[str, float] | None = None
    state: np.ndarray | None = None

    @property
    def rate(self) -> float:
        return self.samples / self.cpu_s


def run_serial(streams: Sequence[bytes], n_boards: int, chunk: int, variant: str,
               stages: bool = False) -> SerialRun:
    """Feed every board's stream through the live path, round-robin, ``chunk`` bytes a read."""
    pump_bytes = max(1, round(PUMP_S * BAUD / BITS_PER_BYTE))
    with build(variant) as split:
        eng = make_engine([Target("serial", url=f"bench://{i}") for i in range(n_boards)], variant)
        links = [r.link for r in eng.runners]
        decs = [FrameDecoder() for _ in range(n_boards)]
        pst = [PayloadStats() for _ in range(n_boards)]
        data = [streams[i % len(streams)] for i in range(n_boards)]
        length = min(len(d) for d in data)
        acc = {"read": 0.0, "pump": 0.0}
        tt = time.thread_time
        with CpuTimer() as timer:
            pos = 0
            since = 0
            while pos < length:
                t0 = tt() if stages else 0.0
                for i in range(n_boards):
                    reader_step(links[i], decs[i], pst[i], data[i][pos : pos + chunk], split)  # type: ignore[arg-type]
                pos += chunk
                since += chunk
                if stages:
                    t1 = tt()
                    acc["read"] += t1 - t0
                if since >= pump_bytes or pos >= length:
                    eng.pump.pump_once()
                    since = 0
                    if stages:
                        acc["pump"] += tt() - t1
        n = sum(r.collector.window_stats.samples for r in eng.runners if r.collector.window_stats)
        expected = sum(len(d) // FRAME_BYTES for d in data)
        if n != expected:
            raise RuntimeError(f"{variant}: {n} samples reached the windows, {expected} were sent")
        return SerialRun(
            variant, chunk, n, timer.cpu, timer.wall,
            points=sum(len(r.points()) for r in eng.runners),
            windows=sum(r.collector.window_stats.windows for r in eng.runners if r.collector.window_stats),
            stages={k: v / n * 1e6 for k, v in acc.items()} if stages else None,
            state=np.concatenate([eng.pump.banks["gyro"].state, eng.pump.banks["accel"].state]),
        )


# -- CAN ------------------------------------------------------------------------------


def can_messages(per_node: Sequence[np.ndarray], first_node: int = 1) -> list[Any]:
    """python-can Messages of all nodes in bus order: sample k of every node, then k + 1."""
    import can

    frames: list[list[tuple[int, bytes]]] = []
    for j, arr in enumerate(per_node):
        node = first_node + j
        node_frames: list[tuple[int, bytes]] = []
        for s in rows(arr):
            node_frames.extend(encode_can_sample(s, node))
        frames.append(node_frames)
    out = []
    for k in range(len(frames[0])):
        for nf in frames:
            if k < len(nf):
                a, d = nf[k]
                out.append(can.Message(arbitration_id=a, data=d, is_extended_id=False))
    return out


def run_can_dispatch(msgs: Sequence[Any], n_nodes: int, variant: str) -> tuple[float, float, int]:
    """One thread: Messages → dispatcher → CanLink._on_frame → pump. (cpu_s, wall_s, samples)."""
    pump_every = max(1, int(CAN_BUS_FRAMES_PER_S * PUMP_S))
    with build(variant):
        eng = make_engine(
            [Target("can", interface="virtual", channel="bench", node_id=1 + k) for k in range(n_nodes)],
            variant)
        entry = _BusEntry(bus=None, notifier=None)
        for r in eng.runners:
            assert isinstance(r.link, CanLink)
            entry.nodes[r.link.node_id] = r.link
        disp = _Dispatcher(entry)
        with CpuTimer() as timer:
            for k, m in enumerate(msgs):
                disp.on_message_received(m)
                if k % pump_every == pump_every - 1:
                    eng.pump.pump_once()
            eng.pump.pump_once()
        n = sum(r.collector.window_stats.samples for r in eng.runners if r.collector.window_stats)
    return timer.cpu, timer.wall, n


def _rusage_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _child(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "bench.ingest", *args], cwd=str(ROOT), text=True,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )


def _read_json(proc: subprocess.Popen[str], timeout: float = 120.0) -> dict[str, Any]:
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            err = proc.stderr.read() if proc.stderr else ""
            raise RuntimeError(f"bench child ended: {err[-2000:]}")
        line = line.strip()
        if line.startswith("{"):
            return dict(json.loads(line))
    raise RuntimeError("bench child did not answer")


def _settle(count: Callable[[], int], quiet_s: float = 0.5, limit_s: float = 10.0) -> int:
    """Wait until ``count()`` stops growing (the station catching up), then return it."""
    last, since = count(), time.monotonic()
    deadline = since + limit_s
    while time.monotonic() < deadline:
        time.sleep(0.1)
        now = count()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            break
    return last


def _idle_then_go(eng: Engine, proc: subprocess.Popen[str], seconds: float) -> tuple[float, float, dict[str, Any]]:
    """Measure the station idle for 1 s, start the pump, tell the writer to go, wait for it.

    Returns (idle cores, CPU seconds at the go, the writer's final report).
    """
    time.sleep(0.5)
    c0, w0 = _rusage_cpu(), time.perf_counter()
    time.sleep(1.0)
    c1, w1 = _rusage_cpu(), time.perf_counter()
    eng.pump.start()
    assert proc.stdin is not None
    proc.stdin.write("go\n")
    proc.stdin.flush()
    done = _read_json(proc, timeout=seconds + 60)
    return (c1 - c0) / (w1 - w0), c1, done


def run_serial_threaded(n_boards: int, seconds: float, variant: str = "current") -> dict[str, float]:
    """The real thing on ptys: 64 opened SerialLinks (pyserial), the pump thread.

    ``current``: as shipped, every port's fd on the one reader pool thread
    (station/transport/serial_pool.py). ``threads``: the design before it, one reader
    thread per port (``SerialLink._reader``, which the station still uses for
    ports without an fd), the baseline of the same run.

    A separate writer process streams every pty at the line's full rate
    (921,600 baud worth of bytes, in 2 ms granules; ptys do not enforce a baud
    rate, so the writer paces). The station's CPU is this process's
    ``getrusage`` over the streaming interval, in cores.
    """
    import station.transport.serial as station_links

    proc = _child(["--pty-writer", str(n_boards), str(seconds)])
    links: list[SerialLink] = []
    eng: Engine | None = None
    try:
        hello = _read_json(proc)
        eng = make_engine([Target("serial", url=p) for p in hello["paths"]], "current")
        for r in eng.runners:
            assert isinstance(r.link, SerialLink)
            links.append(r.link)
        saved = station_links._pollable_fd
        if variant == "threads":
            station_links._pollable_fd = lambda ser: None  # type: ignore[assignment]
        try:
            for lk in links:
                lk.open()
        finally:
            station_links._pollable_fd = saved  # type: ignore[assignment]
        idle_cores, c1, done = _idle_then_go(eng, proc, seconds)
        count = lambda: sum(r.collector.window_stats.samples for r in eng.runners if r.collector.window_stats)  # noqa: E731
        at_end = count()
        received = _settle(count)
        c2 = _rusage_cpu()
        lost = sum(r.collector.window_stats.lost for r in eng.runners if r.collector.window_stats)
        errors = sum(lk.stats.frame_errors for lk in links)
    finally:
        if eng is not None:
            eng.pump.stop()
        for lk in links:
            lk.close()
        if proc.stdin:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        proc.wait(timeout=10)
    # CPU per second of line-rate data, catch-up after the writer stopped included.
    busy = (c2 - c1) / float(done["seconds"])
    rate = float(done["frames"]) / float(done["seconds"])
    return {
        "idle_cores": idle_cores,
        "busy_cores": busy,
        "lag_s": max(0.0, (float(done["frames"]) - at_end) / rate),
        "sent_frames": float(done["frames"]),
        "dropped_frames": float(done["dropped_frames"]),
        "received_samples": float(received),
        "lost_samples": float(lost),
        "frame_errors": float(errors),
        "rate_fps": float(done["frames"]) / float(done["seconds"]),
        "writer_cpu_cores": float(done["cpu_s"]) / float(done["seconds"]),
    }


def pty_writer_main(n_boards: int, seconds: float) -> None:
    """Child process: n ptys, each streamed at the UART's full rate once told to go."""
    dt_us = round(1e6 / LINE_FRAMES_PER_S)
    n = int(LINE_FRAMES_PER_S * seconds) + 10
    streams = [serial_stream(synth_samples(n, 100 + k, dt_us, -20.0 + 9.0 * k)) for k in range(8)]
    fds, paths, slaves = [], [], []
    for _ in range(n_boards):
        m, sl = os.openpty()
        tty.setraw(sl)
        os.set_blocking(m, False)
        fds.append(m)
        slaves.append(sl)
        paths.append(os.ttyname(sl))
    print(json.dumps({"paths": paths}), flush=True)
    sys.stdin.readline()
    bps = BAUD / BITS_PER_BYTE
    sent = [0] * n_boards
    backlog = [b""] * n_boards
    dropped = 0
    limit = 64 * 1024
    c0 = time.process_time()
    t0 = time.perf_counter()
    while True:
        now = time.perf_counter() - t0
        if now >= seconds:
            break
        due = int(now * bps)
        for i, fd in enumerate(fds):
            s = streams[i % len(streams)]
            chunk = backlog[i] + s[sent[i] : due]
            sent[i] = max(sent[i], due)
            if not chunk:
                continue
            try:
                w = os.write(fd, chunk)
            except BlockingIOError:
                w = 0
            rest = chunk[w:]
            if len(rest) > limit:
                dropped += (len(rest) - limit) // FRAME_BYTES
                rest = rest[-limit:]
            backlog[i] = rest
        time.sleep(max(0.0, 0.002 - (time.perf_counter() - t0 - now)))
    elapsed = time.perf_counter() - t0
    frames = sum(sent) // FRAME_BYTES
    print(json.dumps({"frames": frames, "dropped_frames": dropped, "seconds": elapsed,
                      "cpu_s": time.process_time() - c0,
                      "backlog_frames": sum(len(b) for b in backlog) // FRAME_BYTES}), flush=True)
    sys.stdin.readline()
    for fd in fds + slaves:
        with contextlib.suppress(OSError):
            os.close(fd)


def run_can_threaded(n_nodes: int, per_node: int, rate_fps: float, seconds: float,
                     isotp: bool = True, variant: str = "current") -> dict[str, float]:
    """The station's CAN stack as it runs against a separate fleet process.

    A sender process puts 32 nodes' sample frames on a ``udp_multicast`` bus
    (the simulated bus of ``--simulate-can``) at ``rate_fps``; this process
    holds the real ``CanBusHub`` with 32 opened ``CanLink`` s (each an ISO-TP
    stack listening on the bus's one notifier) and the engine's pump thread.
    The station's CPU is this process's ``getrusage`` over the interval.
    """
    from station.simulate import free_udp_port

    port = free_udp_port()
    channel = "239.74.163.2"
    targets = [Target("can", interface="udp_multicast", channel=channel, node_id=1 + k, port=port)
               for k in range(n_nodes)]
    eng = make_engine(targets, variant)
    links = [r.link for r in eng.runners]
    proc = _child(["--can-sender", str(port), str(rate_fps), str(seconds), str(n_nodes), str(per_node)])
    try:
        _read_json(proc)
        for lk in links:
            assert isinstance(lk, CanLink)
            if isotp:
                lk.open()
            else:
                lk._entry = eng.hub.attach(lk)
        idle_cores, c1, done = _idle_then_go(eng, proc, seconds)
        seen = _settle(lambda: sum(lk.stats.frames for lk in links))
        c2 = _rusage_cpu()
        samples = sum(r.collector.window_stats.samples for r in eng.runners if r.collector.window_stats)
    finally:
        eng.pump.stop()
        for lk in links:
            lk.close()
        eng.hub.shutdown()
        if proc.stdin:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        proc.wait(timeout=10)
    return {
        "idle_cores": idle_cores,
        "busy_cores": (c2 - c1) / float(done["seconds"]),
        "sent": float(done["frames"]),
        "seen": float(seen),
        "samples": float(samples),
        "rate_fps": float(done["frames"]) / float(done["seconds"]),
        "sender_cpu_cores": float(done["cpu_s"]) / float(done["seconds"]),
    }


def can_sender_main(port: int, rate_fps: float, seconds: float, n_nodes: int, per_node: int) -> None:
    """Child process: pace 32 nodes' sample frames onto a udp_multicast bus."""
    import can

    arrays = [synth_samples(per_node, 300 + k, 4000, -10.0 + 3.0 * k) for k in range(n_nodes)]
    msgs = can_messages(arrays)
    bus = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port, receive_own_messages=False)
    print(json.dumps({"ready": True, "frames": len(msgs)}), flush=True)
    sys.stdin.readline()
    c0 = time.process_time()
    t0 = time.perf_counter()
    i = 0
    burst = max(1, int(rate_fps * 0.002))
    while i < len(msgs):
        now = time.perf_counter() - t0
        if now >= seconds:
            break
        due = min(len(msgs), int(now * rate_fps) + 1)
        while i < due:
            bus.send(msgs[i])
            i += 1
        time.sleep(0.002 if due - i < burst else 0)
    elapsed = time.perf_counter() - t0
    print(json.dumps({"frames": i, "seconds": elapsed, "cpu_s": time.process_time() - c0}), flush=True)
    bus.shutdown()


# -- the part -----------------------------------------------------------------------------


def run(quick: bool = False) -> PartResult:
    t_start = time.perf_counter()
    reps = 3 if quick else 5
    n_boards = SLOTS
    per_board = 12_000 if quick else 40_000
    dt_us = round(1e6 / LINE_FRAMES_PER_S)
    arrays = [synth_samples(per_board, 100 + k, dt_us, -20.0 + 9.0 * k) for k in range(8)]
    streams = [serial_stream(a) for a in arrays]
    figs: list[Figure] = []
    info: list[Figure] = []
    notes: list[str] = mirror_warnings()

    # 1. One thread, the three builds, interleaved repeats at the headline read size.
    head_chunk = 1024
    runs: dict[str, list[SerialRun]] = {"v0": [], "current": []}
    for _ in range(reps):
        for v in runs:
            runs[v].append(run_serial(streams, n_boards, head_chunk, v))
    cur = runs["current"][0]
    for v, rs in runs.items():
        if rs[0].points != cur.points or not np.array_equal(rs[0].state, cur.state, equal_nan=True):
            raise RuntimeError(f"{v} build does not reproduce the current build's points")
    rate = {v: median([r.rate for r in rs]) for v, rs in runs.items()}
    wall_rate = {v: median([r.samples / r.wall_s for r in rs]) for v, rs in runs.items()}
    speed = {v: median([a.cpu_s / b.cpu_s for a, b in zip(runs["v0"], rs, strict=True)]) for v, rs in runs.items()}
    figs.append(Figure("ingest.serial.samples_per_cpu_s", rate["current"], "samples/s", TARGET_SAMPLES_PER_S,
                       note=f"one core, 64 boards, {head_chunk} B reads, shipped code"))
    figs.append(Figure("ingest.serial.over_physical_limit", rate["current"] / PHYSICAL_FRAMES_PER_S, "x", 1.0,
                       note="samples/s over what 64 saturated 921,600-baud UARTs can deliver"))
    info.append(Figure("ingest.serial.v0_samples_per_cpu_s", rate["v0"], "samples/s",
                       note="baseline: the hot path before this work, same process, same bytes"))
    info.append(Figure("ingest.serial.speedup_vs_v0", speed["current"], "x",
                       note="median over repeats of v0 CPU / current CPU"))

    # Framing alone (COBS + CRC, FrameDecoder.feed_payloads), the floor of the per-frame work.
    fr = []
    for _ in range(reps):
        dec = FrameDecoder()
        with CpuTimer() as tmr:
            n_fr = 0
            for st in streams:
                for i in range(0, len(st), 16384):
                    n_fr += len(dec.feed_payloads(st[i : i + 16384]))
        fr.append(n_fr / tmr.cpu)
    info.append(Figure("ingest.serial.framing_frames_per_cpu_s", median(fr), "frames/s",
                       note="FrameDecoder.feed_payloads alone, 16 KB reads: the per-frame floor (~0.3 µs)"))

    stage_rows = []
    for v in runs:
        r = run_serial(streams, n_boards, head_chunk, v, stages=True)
        assert r.stages is not None
        stage_rows.append((v, r.stages["read"], r.stages["pump"]))

    # 2. Read size.
    chunks = [128, 256, 512, 1024, 4096, 16384]
    sweep_streams = [s[: 10_000 * FRAME_BYTES] for s in streams] if not quick else [s[: 5_000 * FRAME_BYTES] for s in streams]
    sweep: dict[str, dict[int, float]] = {"v0": {}, "current": {}}
    for c in chunks:
        for v in sweep:
            sweep[v][c] = median([run_serial(sweep_streams, n_boards, c, v).rate for _ in range(1 if quick else 2)])
    smallest = next((c for c in chunks if sweep["current"][c] >= TARGET_SAMPLES_PER_S), None)
    info.append(Figure("ingest.serial.smallest_read_meeting_target", float(smallest or 0), "B",
                       note="smallest read of the sweep at which the shipped path holds 250k samples/s"))

    # 3. Threads, real ptys, full line rate on all 64 ports.
    secs = 3.0 if quick else 6.0
    sthr = {v: run_serial_threaded(n_boards, secs, v) for v in ("current", "threads")}
    for d in sthr.values():
        d["kept_up"] = d["received_samples"] / max(1.0, d["sent_frames"])
    figs.append(Figure("ingest.serial.threaded_cores_at_line_rate", sthr["current"]["busy_cores"], "cores", 1.0,
                       higher_is_better=False,
                       note="64 SerialLinks on ptys at 921,600 baud each (226,855 frames/s), reader pool + pump"))
    figs.append(Figure("ingest.serial.threaded_received_fraction", sthr["current"]["kept_up"], "", 0.99,
                       note="samples that reached the windows / frames sent (after catch-up)"))
    info.append(Figure("ingest.serial.threaded_lag_at_end_s", sthr["current"]["lag_s"], "s",
                       note="how far behind the line the station was when the writer stopped"))
    info.append(Figure("ingest.serial.thread_per_port_cores_at_line_rate", sthr["threads"]["busy_cores"], "cores",
                       note="same load, same run, one reader thread per port (the design before serial_pool)"))
    info.append(Figure("ingest.serial.thread_per_port_over_pool_cores",
                       sthr["threads"]["busy_cores"] / max(1e-9, sthr["current"]["busy_cores"]), "x",
                       note="CPU of one thread per port / CPU of the pool, same load"))
    info.append(Figure("ingest.serial.thread_per_port_received_fraction", sthr["threads"]["kept_up"], ""))

    # 4. CAN, one thread.
    n_nodes = 32
    can_per_node = 600 if quick else 2000
    can_arrays = [synth_samples(can_per_node, 300 + k, 4000, -10.0 + 3.0 * k) for k in range(n_nodes)]
    msgs = can_messages(can_arrays)
    can_runs: dict[str, list[float]] = {"v0": [], "current": []}
    for _ in range(reps):
        for v in can_runs:
            c, _, n = run_can_dispatch(msgs, n_nodes, v)
            can_runs[v].append(c)
    can_rates = {v: len(msgs) / median(cs) for v, cs in can_runs.items()}
    figs.append(Figure("ingest.can.frames_per_cpu_s", can_rates["current"], "frames/s", CAN_BUS_FRAMES_PER_S,
                       note="one core, 32 nodes: dispatcher, assembler, windows, estimator (no bus, no ISO-TP)"))
    info.append(Figure("ingest.can.speedup_vs_v0", can_rates["current"] / can_rates["v0"], "x"))

    # 5. CAN, threads, a sender process at the bus limit.
    cthr = {
        "current": run_can_threaded(n_nodes, can_per_node, CAN_BUS_FRAMES_PER_S, secs, isotp=True),
        "no_isotp": run_can_threaded(n_nodes, can_per_node, CAN_BUS_FRAMES_PER_S, secs, isotp=False),
    }
    for d in cthr.values():
        d["kept_up"] = d["seen"] / max(1.0, d["sent"])
    figs.append(Figure("ingest.can.threaded_received_fraction", cthr["current"]["kept_up"], "", 0.99,
                       note="32 shipped CanLinks (ISO-TP stack each) on one udp_multicast bus at 8,000 frames/s"))
    figs.append(Figure("ingest.can.threaded_cores_at_bus_limit", cthr["current"]["busy_cores"], "cores", 1.0,
                       higher_is_better=False))
    info.append(Figure("ingest.can.no_isotp_cores_at_bus_limit", cthr["no_isotp"]["busy_cores"], "cores",
                       note="sample path only, no ISO-TP stacks: the floor of this design"))

    md: list[str] = []
    md.append(
        f"64 boards, each stream {per_board:,} samples at the line's full rate ({LINE_FRAMES_PER_S:,.0f} frames/s "
        f"per board, {FRAME_BYTES}-byte frames; the 64-slot station's physical limit is "
        f"{PHYSICAL_FRAMES_PER_S:,.0f} frames/s); reads of {head_chunk} B round-robin; pump every "
        f"{PUMP_S * 1000:.0f} ms of line time; medians of {reps} interleaved repeats; CPU time of the one "
        "thread. Every build is checked to produce bit-identical estimator states.\n\n"
    )
    md.append(table(figs))
    md.append("\nFor information (no target):\n\n")
    md.append(table(info))
    md.append("\nWall-clock rates of the one-thread runs (shared machine, indicative only): "
              + ", ".join(f"{v} {wall_rate[v]:,.0f}/s" for v in wall_rate) + ".\n")
    md.append("\n**Where the time goes**, µs of CPU per sample at 1 KB reads (*read* = the reader body: COBS, "
              "CRC, split, push; *pump* = drain, unwrap, scale, windows, stillness, gate, estimator):\n\n"
              "| build | read | pump | total | samples/s |\n|---|---|---|---|---|\n")
    for v, rd, pm in stage_rows:
        md.append(f"| {v} | {rd:.3f} | {pm:.3f} | {rd + pm:.3f} | {1e6 / (rd + pm):,.0f} |\n")
    md.append("\n**Read size**, samples per CPU second (one thread; the per-read cost decides small reads; "
              f"{'one run' if quick else 'medians of 2 runs'} on 10,000 samples a board, so expect ±15 % from row to "
              "row on this shared machine):\n\n"
              "| read (B) | frames/read | v0 | current | current / target |\n|---|---|---|---|---|\n")
    for c in chunks:
        md.append(f"| {c:,} | {c / FRAME_BYTES:.1f} | {sweep['v0'][c]:,.0f} | {sweep['current'][c]:,.0f} | "
                  f"{sweep['current'][c] / TARGET_SAMPLES_PER_S:.2f} |\n")
    md.append("\n**Threaded, real code**, a writer or sender process at the physical rate for "
              f"{secs:g} s; station CPU = this process's `getrusage`, in cores:\n\n"
              "| path | frames/s offered | received | behind at the end | station cores | idle cores |\n"
              "|---|---|---|---|---|---|\n")
    for v, d in sthr.items():
        label = "serial, one reader pool thread (shipped)" if v == "current" else "serial, 64 reader threads (before)"
        md.append(f"| {label} | {d['rate_fps']:,.0f} | {d['kept_up']:.1%} | {d['lag_s']:.2f} s | "
                  f"{d['busy_cores']:.2f} | {d['idle_cores']:.3f} |\n")
    labels = {"current": "CAN, 32 nodes, filtered NotifierBasedCanStack each (shipped)",
              "no_isotp": "CAN, 32 nodes, no ISO-TP (floor)"}
    for v, d in cthr.items():
        md.append(f"| {labels[v]} | {d['rate_fps']:,.0f} | {d['kept_up']:.1%} | | {d['busy_cores']:.2f} | "
                  f"{d['idle_cores']:.3f} |\n")
    md.append("\n*received*: after the writer stops, the bench waits until the counts stop growing, so a station "
              "that lags but catches up still receives everything; *behind at the end* is how far it lagged when "
              "the writer stopped; *station cores* is the CPU it needed per second of line-rate data, catch-up "
              "included. Ptys do not enforce a baud rate: the writer paces the bytes at 92,160 B/s per port in 2 ms "
              "granules. One-thread CAN frames per CPU second: " + ", ".join(f"{v} {can_rates[v]:,.0f}" for v in can_rates)
              + f"; a 1 Mbit/s bus carries about {CAN_BUS_FRAMES_PER_S:,.0f}.\n")
    if notes:
        md.append("\n" + "\n".join(f"- note: {n}" for n in notes) + "\n")
    return PartResult(
        part="ingest", title="1. Ingest throughput",
        command="python -m bench --only ingest" + (" --quick" if quick else ""),
        figures=figs + info, markdown="".join(md),
        data={"rate": rate, "wall_rate": wall_rate, "speedup": speed,
              "sweep": {v: {str(k): x for k, x in d.items()} for v, d in sweep.items()},
              "stages": stage_rows, "can_rates": can_rates, "can_threaded": cthr, "serial_threaded": sthr},
        elapsed_s=time.perf_counter() - t_start, quick=quick,
    )


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args and args[0] == "--pty-writer":
        pty_writer_main(int(args[1]), float(args[2]))
        return 0
    if args and args[0] == "--can-sender":
        can_sender_main(int(args[1]), float(args[2]), float(args[3]), int(args[4]), int(args[5]))
        return 0
    res = run(quick="--quick" in args)
    for f in res.figures:
        print(f.line())
    print(res.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
