"""Quick single-core ingest throughput: FrameDecoder.feed_payloads + decode_sample_block.

The buffer mimics a busy UART link: sample frames with a UDS response every
100 samples and a burst of line noise every 1000, read in chunks the size a
serial driver returns. The figure is samples per second through framing,
sorting (split_payloads, which calls decode_sample_block) and to_physical.

    python bench/ingest_quick.py [--samples 200000] [--chunk 4096]
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_protocol.framing import FrameDecoder, encode_frame  # noqa: E402
from firmware_protocol.messages import (  # noqa: E402
    PayloadStats,
    RawSample,
    decode_sample_block,
    sample_payload,
    split_payloads,
    to_physical,
    uds_payload,
)


def build(n: int, seed: int = 1) -> tuple[bytes, int]:
    rng = random.Random(seed)
    parts = []
    for i in range(n):
        s = RawSample(
            i & 0xFFFF,
            (i * 10_000) & 0xFFFFFFFF,
            2500 + rng.randint(-50, 50),
            (rng.randint(-300, 300), rng.randint(-300, 300), rng.randint(-300, 300)),
            (rng.randint(-200, 200), rng.randint(-200, 200), 16384 + rng.randint(-200, 200)),
            1,
        )
        parts.append(encode_frame(sample_payload(s)))
        if i % 100 == 99:
            parts.append(encode_frame(uds_payload(b"\x7e\x00")))
        if i % 1000 == 999:
            parts.append(bytes(rng.randrange(1, 256) for _ in range(40)) + b"\x00")
    return b"".join(parts), n


def run(buf: bytes, chunk: int) -> tuple[float, int, int, FrameDecoder]:
    dec = FrameDecoder()
    stats = PayloadStats()
    n_valid = 0
    t0 = time.perf_counter()
    for i in range(0, len(buf), chunk):
        payloads = dec.feed_payloads(buf[i : i + chunk])
        if payloads:
            batch = split_payloads(payloads, stats)
            n_valid += int(to_physical(batch.samples).valid.sum())
    dt = time.perf_counter() - t0
    return dt, stats.samples, n_valid, dec


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=200_000)
    ap.add_argument("--chunk", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    buf, n = build(args.samples)
    sys.stdout.write(f"buffer: {len(buf):,} bytes, {n:,} samples, chunk {args.chunk} B\n")
    for chunk in (args.chunk, len(buf)):
        best = min((run(buf, chunk) for _ in range(args.repeat)), key=lambda r: r[0])
        dt, got, valid, dec = best
        assert got == n and valid == n, (got, valid, n)
        label = "one chunk" if chunk == len(buf) else f"{chunk} B chunks"
        sys.stdout.write(
            f"{label:>16}: {n / dt:,.0f} samples/s ({len(buf) / dt / 1e6:.1f} MB/s), "
            f"frames={dec.stats.frames:,} errors={dec.stats.errors}\n"
        )
    # The two stages apart, on the one-chunk path.
    dec = FrameDecoder()
    t0 = time.perf_counter()
    payloads = dec.feed_payloads(buf)
    t1 = time.perf_counter()
    samples = [p for p in payloads if len(p) == 22]
    t2 = time.perf_counter()
    decode_sample_block(samples)
    t3 = time.perf_counter()
    sys.stdout.write(
        f"  feed_payloads {len(payloads) / (t1 - t0):,.0f} frames/s, "
        f"decode_sample_block {len(samples) / (t3 - t2):,.0f} samples/s\n"
    )


if __name__ == "__main__":
    main()
