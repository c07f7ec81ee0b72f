"""Part 1: ingest throughput of the station's live path, serial and CAN, on one core.

Serial. 64 boards' byte streams, interleaved the way 64 reader threads hand
them over (one read of ``chunk`` bytes per board per round), go through the
station's own code: ``FrameDecoder.feed_payloads`` (COBS, CRC) →
``split_payloads`` (samples) → ``BoardLink._push_samples`` — the body of
``SerialLink._reader``, mirrored in :func:`reader_step` — and, every 50 ms of
line time (the engine's pump period), ``Engine.pump_once``: ``drain`` →
``WindowBuilder.feed`` (unwrap, scale, windows on the board clock) → stillness
→ ΔT gate → ``EstimatorBank.update`` for all boards at once. One thread, so
the figure is CPU time on one core (``time.thread_time``); the streams carry
samples at the line's full rate (921,600 baud, 26-byte frames: 3,545 frames/s
per board) with a temperature that steps 1.5 °C at every 4 s window boundary,
so every window is still and every window becomes an accepted point.

The physical limit: 64 UARTs at 921,600 baud, 10 bits per byte, 26 bytes per
frame = 226,855 frames/s; the issue's target is >= 250,000 samples/s.

Three builds of the same path run in one process on the same bytes:

- ``v0``       the hot path before this work (``bench._v0``), the baseline;
- ``current``  the code as shipped;
- ``proposed`` ``current`` plus two station changes this part recommends
  (``ProposedSerialLink.drain`` joins bytes instead of concatenating
  structured arrays; ``ProposedWindowBuilder.feed`` skips the masking and
  splitting work when a block is all valid and inside one window). The bench
  checks that ``proposed`` produces exactly the points ``current`` does.

CAN. (a) One thread: python-can ``Message`` objects of 32 nodes in bus
order → the hub's ``_Dispatcher`` → ``CanLink._on_frame`` (assembler) →
``drain`` → the same pump; frames per CPU second against a 1 Mbit/s bus's
~8,000 frames/s (SPEC §4). (b) Threads, as the station runs: a python-can
``virtual`` bus, the real ``CanBusHub`` with 32 opened ``CanLink`` s (each an
ISO-TP stack on the bus's one notifier), frames paced at 8,000/s for a few
seconds; the station's CPU in cores (process CPU minus the sender thread's).

    python -m bench --only ingest [--quick]
"""

from __future__ import annotations

import contextlib
import inspect
import hashlib
import resource
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

import station.windows as station_windows
from firmware_protocol import messages
from firmware_protocol.framing import FrameDecoder, encode_frame
from firmware_protocol.messages import (
    SAMPLE_DTYPE,
    PayloadStats,
    RawSample,
    Scales,
    Status,
    encode_can_sample,
    sample_payload,
)
from station.config import Config
from station.engine import Engine, Target
from station.links import BoardLink, CanLink, SerialLink, _BusEntry, _Dispatcher
from station.windows import Window, WindowBuilder

from . import _v0
from .common import CpuTimer, Figure, PartResult, median, table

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
    "SerialLink._reader": (SerialLink._reader, "9111e769044f"),
    "BoardLink.drain": (BoardLink.drain, "a550fbd37093"),
    "WindowBuilder.feed": (WindowBuilder.feed, None),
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


# -- builds of the path: v0 / current / proposed ----------------------------------------


class ProposedSerialLink(SerialLink):
    """Recommended change to ``BoardLink.drain``: join the blocks' bytes.

    ``np.concatenate`` of structured arrays promotes the dtype field by field
    in Python (numpy ``_promote_fields``), ~8 µs per block; joining the bytes
    and one ``frombuffer`` gives the same array in ~0.1 µs per block.
    """

    def drain(self) -> np.ndarray:
        with self._lock:
            blocks, self._samples, self._pending = self._samples, [], 0
        if not blocks:
            return np.empty(0, dtype=SAMPLE_DTYPE)
        if len(blocks) == 1:
            return blocks[0]
        return np.frombuffer(b"".join([b.tobytes() for b in blocks]), dtype=SAMPLE_DTYPE)


class ProposedWindowBuilder(WindowBuilder):
    """Recommended change to ``WindowBuilder.feed``: a fast path for the common block.

    A block that is all valid skips five boolean-mask copies, and a block that
    lies inside one window (every pump at line rate: 177 samples of a 4 s
    window) skips the boundary search. Same windows, same statistics.
    """

    def feed(self, block: np.ndarray) -> list[Window]:
        if block.size == 0:
            return []
        phys = station_windows.to_physical(block, self.scales)
        t = self._time.update_array(block["t_us"])
        lost_before = self._seq.stats.lost
        _, keep = self._seq.update_array(block["seq"])
        self.stats.lost += self._seq.stats.lost - lost_before
        n = int(block.size)
        self.stats.samples += n
        valid = phys.valid & keep
        n_valid = int(np.count_nonzero(valid))
        self.stats.invalid += n - n_valid
        if n_valid == 0:
            return []
        temp, gyro, accel, status = phys.temp_c, phys.gyro_dps, phys.accel_g, phys.status
        if n_valid != n:
            t, temp, gyro, accel, status = t[valid], temp[valid], gyro[valid], accel[valid], status[valid]
        self.last_t_us = int(t[-1])
        self.last_temp = float(temp[-1])
        d = self.duration_us
        w0, w1 = int(t[0]) // d, int(t[-1]) // d  # t never decreases (TimeUnwrapper)
        if w0 == w1:
            bounds: Sequence[tuple[int, int, int]] = ((w0, 0, int(t.size)),)
        else:
            idx = t // d
            cuts = np.flatnonzero(np.diff(idx)) + 1
            starts = np.concatenate(([0], cuts))
            ends = np.concatenate((cuts, [idx.size]))
            bounds = [(int(idx[a]), int(a), int(b)) for a, b in zip(starts, ends, strict=True)]
        out: list[Window] = []
        for w, a, b in bounds:
            if self._index is not None and w != self._index:
                closed = self._close()
                if closed is not None:
                    out.append(closed)
            self._index = w
            self._buf_t.append(t[a:b])
            self._buf_temp.append(temp[a:b])
            self._buf_g.append(gyro[a:b])
            self._buf_a.append(accel[a:b])
            self._buf_s.append(status[a:b])
        return out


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
        wb = ProposedWindowBuilder if variant == "proposed" else WindowBuilder
        r.windows = wb(cfg, Scales())
        r.collecting = True
        if variant == "proposed" and isinstance(r.link, SerialLink):
            r.link = ProposedSerialLink(r.link.url)
    return eng


def reader_step(link: SerialLink, decoder: FrameDecoder, pstats: PayloadStats, data: bytes,
                split: Callable[..., Any]) -> None:
    """One pass of the loop body of ``SerialLink._reader`` (station/links.py), verbatim."""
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
                    eng.pump_once()
                    since = 0
                    if stages:
                        acc["pump"] += tt() - t1
        n = sum(r.windows.stats.samples for r in eng.runners if r.windows)
        expected = sum(len(d) // FRAME_BYTES for d in data)
        if n != expected:
            raise RuntimeError(f"{variant}: {n} samples reached the windows, {expected} were sent")
        return SerialRun(
            variant, chunk, n, timer.cpu, timer.wall,
            points=sum(len(r.points) for r in eng.runners),
            windows=sum(r.windows.stats.windows for r in eng.runners if r.windows),
            stages={k: v / n * 1e6 for k, v in acc.items()} if stages else None,
            state=np.concatenate([eng.banks["gyro"].state, eng.banks["accel"].state]),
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
                    eng.pump_once()
            eng.pump_once()
        n = sum(r.windows.stats.samples for r in eng.runners if r.windows)
    return timer.cpu, timer.wall, n


def run_can_threaded(msgs: Sequence[Any], n_nodes: int, rate_fps: float, seconds: float,
                     isotp: bool = True) -> dict[str, float]:
    """The station's CAN stack as it runs: a virtual bus, its notifier, 32 ISO-TP stacks.

    A sender thread paces ``msgs`` at ``rate_fps`` for ``seconds``; the engine's
    pump runs in its own thread as in a run. Returns the station's CPU (process
    CPU minus the sender thread's) per wall second, and the frames seen.
    """
    import can

    channel = f"bench-{time.monotonic_ns()}"
    targets = [Target("can", interface="virtual", channel=channel, node_id=1 + k) for k in range(n_nodes)]
    eng = make_engine(targets, "current")
    links = [r.link for r in eng.runners]
    if isotp:
        for lk in links:
            lk.open()
    else:
        for lk in links:
            assert isinstance(lk, CanLink)
            lk._entry = eng.hub.attach(lk)
    sender = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    stop = threading.Event()
    pump = threading.Thread(target=lambda: [eng.pump_once() for _ in iter(lambda: stop.wait(PUMP_S), True)],
                            daemon=True)
    sent = 0
    send_cpu = 0.0

    def send() -> None:
        nonlocal sent, send_cpu
        c0 = time.thread_time()
        t0 = time.perf_counter()
        burst = max(1, int(rate_fps * 0.005))
        i = 0
        while not stop.is_set() and i < len(msgs):
            due = t0 + i / rate_fps
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            for m in msgs[i : i + burst]:
                sender.send(m)
            i += burst
            if time.perf_counter() - t0 >= seconds:
                break
        sent = i
        send_cpu = time.thread_time() - c0

    try:
        time.sleep(0.3)  # let the ISO-TP threads settle
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        w0 = time.perf_counter()
        idle_s = min(2.0, seconds / 2)
        time.sleep(idle_s)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        w1 = time.perf_counter()
        pump.start()
        tx = threading.Thread(target=send, daemon=True)
        tx.start()
        tx.join(seconds + 30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and sum(lk.stats.frames for lk in links) < min(sent, len(msgs)):
            time.sleep(0.05)
        time.sleep(2 * PUMP_S)
        r2 = resource.getrusage(resource.RUSAGE_SELF)
        w2 = time.perf_counter()
    finally:
        stop.set()
        sender.shutdown()
        for lk in links:
            lk.close()
        eng.hub.shutdown()
    cpu = lambda a, b: (b.ru_utime + b.ru_stime) - (a.ru_utime + a.ru_stime)  # noqa: E731
    seen = sum(lk.stats.frames for lk in links)
    busy_cores = (cpu(r1, r2) - send_cpu) / (w2 - w1)
    return {
        "idle_cores": cpu(r0, r1) / (w1 - w0),
        "busy_cores": busy_cores,
        "sent": float(sent),
        "seen": float(seen),
        "rate_fps": sent / max(1e-9, w2 - w1),
        "samples": float(sum(r.windows.stats.samples for r in eng.runners if r.windows)),
    }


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
    notes: list[str] = mirror_warnings()

    # Same-process comparison at the headline read size, medians of interleaved repeats.
    head_chunk = 1024
    runs: dict[str, list[SerialRun]] = {"v0": [], "current": [], "proposed": []}
    for _ in range(reps):
        for v in runs:
            runs[v].append(run_serial(streams, n_boards, head_chunk, v))
    cur = runs["current"][0]
    for v, rs in runs.items():
        if rs[0].points != cur.points or not np.array_equal(rs[0].state, cur.state, equal_nan=True):
            raise RuntimeError(f"{v} build does not reproduce the current build's points")
    rate = {v: median([r.rate for r in rs]) for v, rs in runs.items()}
    wall_rate = {v: median([r.samples / r.wall_s for r in rs]) for v, rs in runs.items()}
    figs.append(Figure("ingest.serial.samples_per_cpu_s", rate["current"], "samples/s",
                       TARGET_SAMPLES_PER_S, note=f"64 boards, {head_chunk} B reads, shipped code"))
    figs.append(Figure("ingest.serial.vs_physical_limit", rate["current"] / PHYSICAL_FRAMES_PER_S, "x",
                       TARGET_SAMPLES_PER_S / PHYSICAL_FRAMES_PER_S,
                       note="samples/s over 64 x 921,600 baud of 26-byte frames (226,855/s)"))
    figs.append(Figure("ingest.serial.v0_samples_per_cpu_s", rate["v0"], "samples/s", None,
                       note="baseline: the hot path before this work, same process"))
    figs.append(Figure("ingest.serial.speedup_vs_v0", rate["current"] / rate["v0"], "x", None))
    figs.append(Figure("ingest.serial.proposed_samples_per_cpu_s", rate["proposed"], "samples/s",
                       TARGET_SAMPLES_PER_S, note="with the two recommended station changes"))
    figs.append(Figure("ingest.serial.proposed_speedup_vs_current", rate["proposed"] / rate["current"], "x", None))

    # Where the time goes (one instrumented run per build).
    stage_rows = []
    for v in runs:
        r = run_serial(streams, n_boards, head_chunk, v, stages=True)
        assert r.stages is not None
        stage_rows.append((v, r.stages["read"], r.stages["pump"]))

    # Read size: the per-read cost decides small reads.
    chunks = [128, 256, 512, 1024, 4096, 16384]
    sweep: dict[str, dict[int, float]] = {"current": {}, "proposed": {}, "v0": {}}
    for c in chunks:
        for v in sweep:
            sweep[v][c] = median([run_serial(streams, n_boards, c, v).rate for _ in range(max(1, reps - 2))])
    smallest = next((c for c in chunks if sweep["current"][c] >= TARGET_SAMPLES_PER_S), None)
    figs.append(Figure("ingest.serial.smallest_read_meeting_target", float(smallest or 0), "B", None,
                       note="smallest read size (of the sweep) at which the shipped path holds 250k/s"))

    # CAN (a): one thread.
    n_nodes = 32
    can_per_node = 600 if quick else 2000
    can_arrays = [synth_samples(can_per_node, 300 + k, 4000, -10.0 + 3.0 * k) for k in range(n_nodes)]
    msgs = can_messages(can_arrays)
    can_rates = {}
    for v in ("v0", "current", "proposed"):
        res = [run_can_dispatch(msgs, n_nodes, v) for _ in range(reps)]
        can_rates[v] = median([len(msgs) / c for c, _, _ in res])
    figs.append(Figure("ingest.can.frames_per_cpu_s", can_rates["current"], "frames/s", CAN_BUS_FRAMES_PER_S,
                       note="32 nodes, dispatcher → assembler → windows → estimator, one thread"))
    figs.append(Figure("ingest.can.samples_per_cpu_s", can_rates["current"] / 3, "samples/s",
                       CAN_BUS_FRAMES_PER_S / 3))
    figs.append(Figure("ingest.can.speedup_vs_v0", can_rates["current"] / can_rates["v0"], "x", None))

    # CAN (b): the threaded stack with ISO-TP listeners, paced at the bus limit.
    secs = 3.0 if quick else 6.0
    thr = run_can_threaded(msgs, n_nodes, CAN_BUS_FRAMES_PER_S, secs, isotp=True)
    thr_plain = run_can_threaded(msgs, n_nodes, CAN_BUS_FRAMES_PER_S, secs, isotp=False)
    figs.append(Figure("ingest.can.threaded_cores_at_bus_limit", thr["busy_cores"], "cores", 1.0,
                       higher_is_better=False,
                       note="station CPU at 8,000 frames/s: 32 CanLinks with ISO-TP stacks on one notifier"))
    figs.append(Figure("ingest.can.threaded_frames_per_cpu_s", thr["rate_fps"] / max(1e-9, thr["busy_cores"]),
                       "frames/s", CAN_BUS_FRAMES_PER_S))
    figs.append(Figure("ingest.can.threaded_cores_without_isotp", thr_plain["busy_cores"], "cores", None,
                       note="same, sample path only (no ISO-TP stacks attached)"))
    figs.append(Figure("ingest.can.idle_cores_32_isotp_stacks", thr["idle_cores"], "cores", None,
                       note="no traffic: the 64 ISO-TP threads polling"))

    # Markdown.
    md = []
    md.append(
        f"64 boards, each stream {per_board:,} samples at the line's full rate "
        f"({LINE_FRAMES_PER_S:,.0f} frames/s per board, {FRAME_BYTES}-byte frames; physical limit of the "
        f"64-slot station {PHYSICAL_FRAMES_PER_S:,.0f} frames/s); reads of {head_chunk} B round-robin; "
        f"pump every {PUMP_S * 1000:.0f} ms of line time; medians of {reps} interleaved repeats; CPU time of "
        "the one thread (`time.thread_time`).\n"
    )
    md.append(table(figs))
    md.append("\nWall-clock rates of the same runs (shared machine, so only indicative): "
              + ", ".join(f"{v} {wall_rate[v]:,.0f}/s" for v in wall_rate) + ".\n")
    md.append("\n**Where the time goes** (µs of CPU per sample, 1 KB reads; *read* = the reader body: "
              "framing, CRC, split, push; *pump* = drain, windows, stillness, gate, estimator):\n\n"
              "| build | read | pump | total | samples/s |\n|---|---|---|---|---|\n")
    for v, rd, pm in stage_rows:
        md.append(f"| {v} | {rd:.3f} | {pm:.3f} | {rd + pm:.3f} | {1e6 / (rd + pm):,.0f} |\n")
    md.append("\n**Read size** (samples per CPU second, medians; the station's reader takes whatever the "
              "port holds, so under load its reads grow and the per-read cost is amortised):\n\n")
    md.append("| read (B) | frames/read | v0 | current | proposed | current / target |\n|---|---|---|---|---|---|\n")
    for c in chunks:
        md.append(f"| {c:,} | {c / FRAME_BYTES:.1f} | {sweep['v0'][c]:,.0f} | {sweep['current'][c]:,.0f} | "
                  f"{sweep['proposed'][c]:,.0f} | {sweep['current'][c] / TARGET_SAMPLES_PER_S:.2f} |\n")
    md.append(
        f"\nCAN, threaded run at {thr['rate_fps']:,.0f} frames/s for {secs:g} s: {thr['seen']:,.0f} of "
        f"{thr['sent']:,.0f} frames reached the links; station CPU {thr['busy_cores']:.2f} cores with the "
        f"ISO-TP stacks, {thr_plain['busy_cores']:.2f} without; idle {thr['idle_cores']:.3f} cores "
        f"(ISO-TP) vs {thr_plain['idle_cores']:.3f}. One-thread CAN frames/s: "
        + ", ".join(f"{v} {can_rates[v]:,.0f}" for v in can_rates) + ".\n"
    )
    if notes:
        md.append("\n" + "\n".join(f"- note: {n}" for n in notes) + "\n")
    return PartResult(
        part="ingest", title="1. Ingest throughput",
        command="python -m bench --only ingest" + (" --quick" if quick else ""),
        figures=figs, markdown="".join(md),
        data={"rate": rate, "wall_rate": wall_rate, "sweep": {v: {str(k): x for k, x in d.items()} for v, d in sweep.items()},
              "stages": stage_rows, "can_rates": can_rates, "can_threaded": thr, "can_threaded_plain": thr_plain},
        elapsed_s=time.perf_counter() - t_start, quick=quick,
    )


if __name__ == "__main__":
    res = run(quick=True)
    for f in res.figures:
        print(f.line())
    print(res.markdown)
