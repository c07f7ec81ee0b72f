"""``python -m bench``: every benchmark and the accuracy study, one line per figure, BENCHMARKS.md.

    python -m bench                      # everything, full size (~15 min on 2 cores); writes BENCHMARKS.md
    python -m bench --quick              # everything, small; writes bench/results/quick/BENCHMARKS.md
    python -m bench --only ingest,bank   # some parts; BENCHMARKS.md keeps the other parts' last results
    python -m bench --list               # the parts
    python -m bench --render             # rewrite BENCHMARKS.md from bench/results/*.json only

Parts: ingest (1), bank (2), accuracy (3), numerics (4), nvm (5), e2e (6), factory (7),
fleet (8), chamber (9), firmware (10), suite (11: the test suite's wall time, ~45 min;
only with --only suite).
Each line printed is ``name  value unit  target T  ratio R  ok|MISS``; figures
without a target in the issue print ``-``. Benchmarks are not tests: nothing
here asserts on a time, and the exit code is 0 whether or not a target is met
(2 for a usage error, 1 if a part crashed).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from .common import RESULTS, ROOT, Figure, PartResult, fmt, machine, machine_line

PARTS: dict[str, str] = {
    "ingest": "bench.ingest",
    "bank": "bench.bank",
    "accuracy": "bench.accuracy",
    "numerics": "bench.numerics_part",
    "nvm": "bench.nvm_txn",
    "e2e": "bench.e2e",
    "factory": "bench.factory",
    "fleet": "bench.fleet",
    "chamber": "bench.chamber",
    "firmware": "bench.firmware",
    "suite": "bench.suite",
}
ORDER = list(PARTS)


def _runner(part: str) -> Callable[..., PartResult]:
    import importlib

    mod = importlib.import_module(PARTS[part])
    return mod.run  # type: ignore[no-any-return]


def results_dir(quick: bool) -> Path:
    return RESULTS / "quick" if quick else RESULTS


def load(quick: bool) -> dict[str, PartResult]:
    out = {}
    d = results_dir(quick)
    for p in ORDER:
        f = d / f"{p}.json"
        if f.exists():
            out[p] = PartResult.from_json(json.loads(f.read_text()))
    return out


def save(res: PartResult, quick: bool) -> None:
    d = results_dir(quick)
    d.mkdir(parents=True, exist_ok=True)
    (d / f"{res.part}.json").write_text(json.dumps(res.to_json(), indent=1, default=_jsonable))


def _jsonable(o: object) -> object:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def _get(parts: dict[str, PartResult], part: str, name: str) -> Figure | None:
    r = parts.get(part)
    if r is None:
        return None
    return next((f for f in r.figures if f.name == name), None)


def _v(parts: dict[str, PartResult], part: str, name: str, spec: str = "") -> str:
    f = _get(parts, part, name)
    if f is None:
        return "(not run)"
    return f"{f.value:{spec}}" if spec else fmt(f.value)


def analysis(parts: dict[str, PartResult]) -> str:
    """The prose of BENCHMARKS.md: what was optimised, what limits each figure, what to change."""
    v = lambda part, name, spec="": _v(parts, part, name, spec)  # noqa: E731
    ing = parts.get("ingest")
    stages = {row[0]: row for row in ing.data.get("stages", [])} if ing else {}
    s_cur = stages.get("current")
    acc = parts.get("accuracy")
    kept = 0.75
    if acc is not None and acc.data.get("samples_kept_median"):
        kept = acc.data["samples_kept_median"]
    lines = [
        "## What was optimised",
        "",
        "Profiling the live path (cProfile, then per-stage `thread_time`) showed no per-byte Python loop left in "
        "framing (`FrameDecoder.feed_payloads` already splits on 0x00 in C and decodes each frame with the C `cobs` "
        "extension and `binascii.crc_hqx`: "
        f"{v('ingest', 'ingest.serial.framing_frames_per_cpu_s')} frames per CPU second on its own), but a fixed "
        "numpy cost per call in every later stage, paid once per read and once per pump per board. Changed, in "
        "`firmware_protocol/messages.py` only (internal, same results: the 273 tests of `tests/firmware_protocol` "
        "pass, and a randomised equivalence check against the old bodies — kept in `bench/_v0.py` — matched on "
        "4,000 cases, including wraps, duplicates, backward steps, invalid readings and non-finite scales):",
        "",
        "- `split_payloads` / `decode_sample_block`: the all-samples case is recognised with C-level checks "
        "(`set(map(len, …))`, then every 22nd byte of one `bytearray.join`), the type bytes are removed with one "
        "`del joined[::22]` and the block is one `frombuffer` — no numpy reshaping, no enum attribute lookup "
        "(`PayloadType.SAMPLE` in a numpy comparison cost ~1.6 µs a call), no strided copy: 12 → 2.4 µs for a "
        "40-frame read.",
        "- `to_physical`: the seven int16 readings are adjacent in the §3 layout, so a contiguous block is "
        "scaled as one (k, 7) array with one multiply and one invalid-marker test; the `isfinite` passes run "
        "only when a scale could overflow or is not finite (checked once, on the scales): 2–3.5× faster.",
        "- `SeqUnwrapper.update_array` / `TimeUnwrapper.update_array`: one `subtract` into a preallocated "
        "array instead of `concatenate` + masks, a short path for the common all-forward block, no range check "
        "for u16/u32 input (it cannot be out of range): ~2× faster.",
        "",
        f"With the station's own `drain` fix (below), the one-core live path went from "
        f"{v('ingest', 'ingest.serial.v0_samples_per_cpu_s')} to {v('ingest', 'ingest.serial.samples_per_cpu_s')} "
        f"samples/s at 1 KB reads (×{v('ingest', 'ingest.serial.speedup_vs_v0', '.2f')}, same process, same bytes) "
        f"and the CAN path ×{v('ingest', 'ingest.can.speedup_vs_v0', '.2f')}. Considered and not done: "
        "vectorising COBS and CRC-16 across frames in numpy. The API returns one `bytes` per payload, so the "
        "per-frame object cost stays, and a COBS chain walk plus a 24-step table CRC is ~60 numpy calls per "
        "read: it breaks even only above ~150 frames a read, and framing is "
        + (f"{s_cur[1]:.2f} of the {s_cur[1] + s_cur[2]:.2f} µs per sample (the *read* column, which also holds "
           "split and push)" if s_cur else "a minor part of the cost")
        + ". `firmware_protocol/framing.py` is unchanged.",
        "",
        "## Findings the station has adopted (commit 051a22a, during this work)",
        "",
        "Measured on the code before that commit, on this machine, earlier the same day:",
        "",
        "- **CAN ISO-TP fan-out.** Each `CanLink` built a plain `isotp.NotifierBasedCanStack`, a listener on the "
        "bus's one notifier, so every sample frame of every node was queued into all 32 stacks and woken in "
        "each stack's two threads. With 32 nodes fed at 8,000 frames/s the station received 15–38 % of the "
        "frames (three runs) at ~0.8 cores; at 500 frames/s it already used 0.8 cores. Now each stack drops "
        "other ids in its listener before buffering (what the mock fleet's `_BoardStack` does).",
        "- **Start-up burst on CAN.** All runners start together, so 32 CAN boards read NVM_STATUS and two "
        "648-byte slots at once: a slot read is a 651-byte response = first frame + 93 consecutive frames, "
        "plus the request and the host's flow control, 96 frames; 32 × 2 × 96 = 6,144 frames, 1.7 s of a "
        "500 kbit/s bus (135 bits a frame) or 0.8 s at 1 Mbit/s, all inside one P2 of 1 s, which udsoncan "
        "applies to the whole reassembled response. End to end 35 of 64 boards passed (29 CAN boards ERROR in "
        "`read_as_found`), and lowering the load to x3 (18 % of the bus) did not help (42 of 64). Now at most "
        "`CAN_EXCHANGES_PER_BUS = 4` exchanges are in flight per bus; the end-to-end run passes "
        f"{v('e2e', 'e2e.boards_pass', '.0f')} of 64.",
        "- **`BoardLink.drain` concatenated structured arrays**: `np.concatenate` on `SAMPLE_DTYPE` promotes the "
        "dtype field by field in Python (`numpy/_core/_internal.py:_promote_fields`, ~8 µs a block, about half "
        "of the pump at 256 B reads under cProfile). Now it joins the blocks' bytes and calls `frombuffer` once "
        "(~0.1 µs a block). The `v0` build keeps the old `drain` so the ratio above covers both changes.",
        "- **`WindowBuilder.feed` did the general work for every block**: five boolean-mask copies even when "
        "every sample was valid, and the boundary search (`diff`, `flatnonzero`, two `concatenate`) although at "
        "line rate a pump's block almost always lies inside one 4 s window. A fast path for those two cases, "
        "measured here as a bench-only subclass at 1,086,484 against 796,531 samples/s with the same windows, "
        "is now the shipped `feed`; the `current` build includes it.",
        "- **`EstimatorBank._apply` added terms with a 2-D fancy index** (`st[rows, cols] += terms` with (k, 17) "
        "index arrays: gather, add and scatter element by element). Indexing a (B, 2, 17) view of the first 34 "
        "columns by (board, piece) moves whole rows and gives bit-identical states; measured here as a "
        "bench-only subclass at 4,809,604 against 2,807,631 updates/s, it is now the shipped `_apply`.",
        "",
        "## What still limits the figures, and what the station could change",
        "",
        "Each is outside this work's remit (`station/`, `firmware_protocol/estimator.py`) and is measured in "
        "the bench by a subclass or a patch that lives only in `bench/` and is checked to give the same results:",
        "",
        "1. **CAN: the ISO-TP stacks are off the notifier (adopted).** The shipped path "
        "(`station/transport/can.py` since issue 19: one listener dispatching by identifier to per-node "
        "`isotp.TransportLayer`s through their public rxfn/txfn, the bus socket's SO_RCVBUF sized) "
        f"received {v('ingest', 'ingest.can.threaded_received_fraction', '.1%')} of 8,000 frames/s at "
        f"{v('ingest', 'ingest.can.threaded_cores_at_bus_limit', '.2f')} cores, against "
        f"{v('ingest', 'ingest.can.no_isotp_cores_at_bus_limit', '.2f')} cores with no ISO-TP at all in the "
        "same run (the floor of this design: python-can's udp_multicast receive, msgpack, the dispatcher, "
        "the assembler). In part 1's run of 2026-12-13 the path of that day, one notifier calling 32 "
        "filtered listeners per frame, took 0.82 cores against a floor of 0.46 (1.78 x the floor), and a "
        "bench-only `ProposedCanLink` of today's design 0.59 (1.28 x); the NVM transaction over it took "
        "0.390 s against 0.373 s. The design was adopted in the shipped link and the bench copy deleted "
        "with its `proposed` variants (commit ca442f9); parts 1, 5 and 6 run the shipped `CanLink` only.",
        "2. **Serial ports are read by one pool thread** (`station/transport/serial_pool.py`, adopted from this bench's "
        "earlier `SelectorReader`): one `selectors` loop over every port's fd with a 10 ms batching pause. At the "
        "physical limit (64 ptys at 921,600 baud) the station needs "
        f"{v('ingest', 'ingest.serial.threaded_cores_at_line_rate', '.2f')} cores per second of line data and is "
        f"{v('ingest', 'ingest.serial.threaded_lag_at_end_s', '.2f')} s behind when the writer stops; one reader "
        "thread per port, the design before it and still used for ports without an fd (`rfc2217://`), needs "
        f"{v('ingest', 'ingest.serial.thread_per_port_cores_at_line_rate', '.2f')} cores in the same run "
        f"({v('ingest', 'ingest.serial.thread_per_port_over_pool_cores', '.2f')}×): 64 threads each waking "
        "hundreds of times a second for a few hundred bytes cost syscalls, thread switches and GIL hand-overs, "
        "not data, and sat at the edge of the one core the GIL allows.",
        "3. **The ΔT gate thins points, and what it drops decides the accuracy** (part 3). Offered one 4 s "
        "window at a time, the 1 °C gate of seed [0041] kept one window per °C and one per soak, ~10 % of the "
        f"samples: {v('accuracy', 'accuracy.pwl.gyro.weighted_1w_over_ols_rms', '.2f')}× (gyro) / "
        f"{v('accuracy', 'accuracy.pwl.accel.weighted_1w_over_ols_rms', '.2f')}× (accel) the all-samples OLS "
        "line's residual. The station now averages the still windows between gate crossings into the next "
        f"point (`station/run/binning.py`), so the points hold {kept:.0%} of the samples and the state is still "
        "exactly the seed's (one point per ΔT, N counts points): "
        f"{v('accuracy', 'accuracy.pwl.gyro.weighted_over_ols_rms', '.2f')}× (gyro), "
        f"{v('accuracy', 'accuracy.pwl.accel.weighted_over_ols_rms', '.2f')}× (accel), target 1.05×. What is "
        "left is the soaks: their many samples at the ends of each piece, where they weigh most in an OLS "
        "line, become one point each, weighted like any other. With the gate off (every still window a point) "
        f"the same estimator is {v('accuracy', 'accuracy.pwl.gyro.weighted_all_over_ols_rms', '.2f')}× (gyro) / "
        f"{v('accuracy', 'accuracy.pwl.accel.weighted_all_over_ols_rms', '.2f')}× (accel), so the target is met "
        "by the method and missed by the points the gate allows. Weighting each point by the windows in it (a "
        "change to the SPEC §8 state, prototyped by repeating each merged point once per window, 24 seeds) "
        "gives 1.15× (gyro) / 1.16× (accel): closer, still short, and not made. `min_dt` travels in the NVM header and the "
        "board applies it to its own field updates, where a board left at one temperature for hours would "
        "otherwise swamp its sums, so the station does not turn it off. OLS from the same sums is "
        f"{v('accuracy', 'accuracy.pwl.gyro.ols_state_over_ols_rms', '.2f')}× (gyro): the (xj − xi)⁴ weighting "
        "costs little. The absolute numbers are tiny "
        f"({v('accuracy', 'accuracy.pwl.gyro.weighted_rms')} dps against a 0.02 dps residual limit), "
        "and on the real recording every fit's held-out residual is about the size of the board's own "
        f"cooling/heating hysteresis ({v('accuracy', 'accuracy.recording.gyro.hysteresis_gap_rms')} dps RMS): "
        "there the hysteresis, not the choice of fit, is the limit.",
        "4. **Engine waits**: `_prove` sleeps 0.2 s after the reset and then polls every 0.1 s — more than the "
        "wire time of the whole NVM transaction on either link (part 5).",
        "",
    ]
    return "\n".join(lines)


def write_markdown(parts: dict[str, PartResult], path: Path, quick: bool) -> None:
    m = machine()
    out = [
        "# Benchmarks and the accuracy study" + (" (quick run)" if quick else ""),
        "",
        "Everything here is produced by one command from the repository root: `python -m bench` "
        "(`--quick` for a short version, `--only PART[,PART]` for some parts: "
        + ", ".join(f"`{p}`" for p in ORDER) + "). Each part's own command is given with it. Benchmarks are "
        "not tests: the suite asserts on no time. Timings are medians of repeated runs and CPU times where the "
        "figure is about one core, because the machine is shared; where it matters a baseline runs in the "
        "same process and the ratio is reported.",
        "",
        f"Written {m['date']} on: nproc {m['nproc']}, {m['cpu']}; Python {m['python']}, numpy {m['numpy']}; "
        f"{m['platform']}" + (f"; OPENBLAS_CORETYPE={m['openblas_coretype']}" if m.get("openblas_coretype") else "")
        + ". Each part below states the date, load and machine of its own run.",
        "",
        "## Summary: every figure with a target",
        "",
        "| part | figure | value | target | ratio | |",
        "|---|---|---|---|---|---|",
    ]
    for p in ORDER:
        r = parts.get(p)
        if r is None:
            out.append(f"| {p} | (not run yet: `python -m bench --only {p}`) | | | | |")
            continue
        for f in r.figures:
            if f.target is not None:
                out.append(f"| {p} " + f.row())
    out += ["", analysis(parts)]
    for p in ORDER:
        r = parts.get(p)
        if r is None:
            continue
        out += [
            f"## {r.title}",
            "",
            f"Command: `{r.command}` ({r.elapsed_s:.0f} s). Run: {machine_line(r.machine)}." if r.machine else f"Command: `{r.command}`.",
            "",
            r.markdown.rstrip(),
            "",
        ]
        import importlib

        doc = importlib.import_module(PARTS[p])
        if doc.__doc__:
            out += ["<details><summary>Method</summary>", "", "```text", doc.__doc__.strip(), "```", "", "</details>", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(out) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0] if __doc__ else "")
    ap.add_argument("--quick", action="store_true", help="small sizes (a few minutes)")
    ap.add_argument("--only", default="", help="comma-separated parts: " + ",".join(ORDER))
    ap.add_argument("--list", action="store_true", help="list the parts and exit")
    ap.add_argument("--no-write", action="store_true", help="print only; do not write results or markdown")
    ap.add_argument("--e2e-speed", type=float, default=None, help="force this fleet speed in part 6 (default: the station picks)")
    ap.add_argument("--render", action="store_true",
                    help="only rewrite the markdown from the stored results (bench/results/*.json)")
    args = ap.parse_args(argv)
    if args.list:
        for p in ORDER:
            print(f"{p:10s} {PARTS[p]}")
        return 0
    if args.render:
        md = (results_dir(True) / "BENCHMARKS.md") if args.quick else (ROOT / "BENCHMARKS.md")
        write_markdown(load(args.quick), md, args.quick)
        print(f"# wrote {md.relative_to(ROOT)}")
        return 0
    # the suite part runs the whole test suite three times: only when asked for by name
    selected = [p.strip() for p in args.only.split(",") if p.strip()] or [
        p for p in ORDER if p != "suite"]
    bad = [p for p in selected if p not in PARTS]
    if bad:
        print(f"unknown part(s): {', '.join(bad)}; choose from {', '.join(ORDER)}", file=sys.stderr)
        return 2
    m = machine()
    print(f"# bench {'quick ' if args.quick else ''}run: {machine_line(m)}", flush=True)
    t0 = time.perf_counter()
    failed = 0
    for p in selected:
        print(f"# part {p} …", flush=True)
        at_start = machine()
        try:
            run = _runner(p)
            kwargs = {"quick": args.quick}
            if p == "e2e" and args.e2e_speed is not None:
                kwargs["speed"] = args.e2e_speed
            res = run(**kwargs)
        except Exception:  # noqa: BLE001 - one part failing must not lose the others
            failed += 1
            traceback.print_exc()
            continue
        res.machine = at_start
        for f in res.figures:
            print(f.line(), flush=True)
        print(f"# part {p}: {res.elapsed_s:.0f} s", flush=True)
        if not args.no_write:
            save(res, args.quick)
    if not args.no_write:
        parts = load(args.quick)
        md = (results_dir(True) / "BENCHMARKS.md") if args.quick else (ROOT / "BENCHMARKS.md")
        write_markdown(parts, md, args.quick)
        print(f"# wrote {md.relative_to(ROOT)}", flush=True)
    print(f"# total {time.perf_counter() - t0:.0f} s", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
