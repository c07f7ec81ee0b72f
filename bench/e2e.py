"""Part 6: end to end, a simulated sweep of 64 boards (32 serial + 32 CAN) on this machine.

What runs is ``station.api.calibrate`` — the code behind ``station calibrate
--simulate 32 --simulate-can 32`` — in a fresh child process, so that its
``getrusage`` (station CPU, peak RSS) is the station's alone. The fleet is
the separate ``python -m mocks fleet`` process the API starts; it is the
child's only child, so ``RUSAGE_CHILDREN`` after the run (the API waits for
the fleet at the end) is the fleet's CPU. Peak memory is ``VmHWM`` from
``/proc`` (the child's own, and the fleet's sampled every 0.5 s), because
``ru_maxrss`` of a child also counts the parent's pages at the fork.

Settings. By default every case runs the shipped configuration: the full
87.5-minute profile, each board's stream rate from the link budget
(stream.link_share of its port or bus), and the fleet speed the station picks
for this machine (simulate.max_events_per_s): a user's first run. Cases: 32 +
32 boards (the issue's full chamber) and 64 + 64 (the stretch); ``--quick``
runs 8 + 8. ``--e2e-speed S`` forces speed S at 5 Hz on the short
``bench/e2e_profile.toml`` instead (the old form of this part).
``run_child(..., can_link=V)`` patches a variant into the child process only:
V = ``shipped`` or ``limit`` (a bench-side exchange limit on top of the shipped one),
e.g. ``python -c "from bench.e2e import run_child; print(run_child(0, 32, 32,
can_link='limit'))"``. Every variant runs the shipped ``CanLink``.

    python -m bench --only e2e [--quick] [--e2e-speed S]
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

from .common import ROOT, Figure, PartResult, table

PROFILE = ROOT / "bench" / "e2e_profile.toml"
RATE_HZ = 5
CAN_BUS_FRAMES_PER_S = 8_000.0
DEFAULT_SPEED = 10.0
QUICK_SPEED = 40.0


def _hwm_mib(pid: int | str) -> float:
    """VmHWM (peak resident set of the current address space) of a process, MiB; 0 if unknown."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return 0.0


def _children(pid: int) -> list[int]:
    """Direct child processes of ``pid`` (Linux /proc)."""
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except (OSError, ValueError):
        return []


def child_main(speed: float, n_serial: int, n_can: int, seed: int, profile: str, out: str,
               can_link: str = "shipped", request_s: float = 0.0) -> None:
    from station.api import calibrate
    from station.config import load_config, with_overrides

    if can_link == "limit":
        _limit_can_transfers(4)
    elif can_link != "shipped":
        raise ValueError(f"can_link must be shipped or limit, not {can_link!r}")

    sim: dict[str, Any] = {}
    if speed > 0:  # speed 0: the shipped settings (the station picks the speed, full sweep)
        sim = {"speed": speed, "rate_hz": RATE_HZ, "profile": profile}
    cfg = with_overrides(
        load_config(None),
        station={"output_dir": out, "plots": False},
        simulate=sim,
        timeouts={"request_s": request_s} if request_s > 0 else {},
    )
    # Peak memory from VmHWM (per address space): ru_maxrss would include the parent's RSS at fork.
    # The fleet is this process's only child (with its own children when a board has a process).
    import os
    import threading

    fleet_hwm = [0.0]
    done = threading.Event()

    def watch() -> None:
        peaks: dict[int, float] = {}
        while not done.is_set():
            pids = _children(os.getpid())
            pids += [c for p in pids for c in _children(p)]
            for pid in pids:
                peaks[pid] = max(peaks.get(pid, 0.0), _hwm_mib(pid))
            fleet_hwm[0] = sum(peaks.values())
            done.wait(0.5)

    threading.Thread(target=watch, daemon=True).start()
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    w0 = time.perf_counter()
    run = calibrate(cfg, simulate=n_serial, simulate_can=n_can, seed=seed)
    w1 = time.perf_counter()
    done.set()
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    rc = resource.getrusage(resource.RUSAGE_CHILDREN)
    station_hwm = _hwm_mib("self")
    outcomes = Counter(b.outcome.value for b in run.boards)
    per_transport: dict[str, dict[str, Any]] = {}
    for b in run.boards:
        d = per_transport.setdefault(b.transport, {"boards": 0, "pass": 0, "points": 0, "samples": 0,
                                                   "lost": 0, "incomplete": 0, "frame_errors": 0,
                                                   "reasons": []})
        d["boards"] += 1
        d["pass"] += b.outcome.value == "pass"
        d["points"] += b.points
        d["samples"] += int(b.stats.get("window_samples", 0))
        d["lost"] += int(b.stats.get("window_lost", 0))
        d["incomplete"] += int(b.stats.get("incomplete", 0))
        d["frame_errors"] += int(b.stats.get("frame_errors", 0))
        if b.outcome.value != "pass":
            d["reasons"].append(f"{b.port}: {b.outcome.value}: {'; '.join(b.reasons)[:160]}")
    print(json.dumps({
        "wall_s": w1 - w0,
        "station_cpu_s": (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime),
        "station_user_s": r1.ru_utime - r0.ru_utime,
        "station_sys_s": r1.ru_stime - r0.ru_stime,
        "station_peak_rss_mib": station_hwm,
        "fleet_cpu_s": rc.ru_utime + rc.ru_stime,
        "fleet_peak_rss_mib": fleet_hwm[0],
        "boards": len(run.boards),
        "outcomes": dict(outcomes),
        "per_transport": per_transport,
        "plan_speed": float(run.info.batch.get("plan", {}).get("speed", speed)),
        "plan_links": run.info.batch.get("plan", {}).get("links", []),
        "simulator": run.info.batch.get("simulator", {}),
    }), flush=True)


def _limit_can_transfers(n: int) -> None:
    """Recommended: at most ``n`` UDS exchanges in flight per process on CAN (bench-only patch).

    All runners start together, so 32 CAN boards would otherwise read two
    648-byte slots each inside one P2 (~6,000 frames, more than a 500 kbit/s
    bus carries in a second). A semaphore around the client's v1.0 exchange
    (``Exchange.call``) for ISO-TP connections queues them instead.
    """
    import threading

    import udsoncan.connections

    from station.transport.client import Exchange

    sem = threading.BoundedSemaphore(n)
    orig = Exchange.call

    def _call(self: Any, what: str, fn: Any, retry: bool = True) -> Any:
        if isinstance(self.client.conn, udsoncan.connections.PythonIsoTpConnection):
            with sem:
                return orig(self, what, fn, retry)
        return orig(self, what, fn, retry)

    Exchange.call = _call  # type: ignore[method-assign]


def run_child(speed: float, n_serial: int, n_can: int, seed: int = 1, can_link: str = "shipped",
              request_s: float = 0.0, timeout: float = 1800) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-e2e-") as out:
        proc = subprocess.run(
            [sys.executable, "-m", "bench.e2e", "--child", str(speed), str(n_serial), str(n_can),
             str(seed), str(PROFILE), out, can_link, str(request_s)],
            cwd=str(ROOT), capture_output=True, text=True, timeout=timeout,
        )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"e2e child failed ({proc.returncode}): {proc.stderr[-3000:]}")
    return dict(json.loads(lines[-1]))


HISTORY = """
History. Before commit 051a22a this part ran at x10 on a short profile, and did not pass: at x10
35 of 64 boards (every serial board; 29 CAN boards ERROR in `read_as_found`, P2 timeouts on the
648-byte slot reads); at x15 41 of 64; at x3 (1,440 frames/s, 18 % of the bus) still 42 of 64 —
the start-up burst of 32 simultaneous slot reads, not the streaming load. Patching in a
4-exchange limit alone gave 63 of 64 with 63,641 CAN samples lost to the ISO-TP fan-out;
part 1's `ProposedCanLink` plus the limit gave 64 of 64 with 7,107 lost. 051a22a ships the
limit (`CAN_EXCHANGES_PER_BUS = 4`) and stacks that drop other ids, and the run above is the
result. `run_child(speed, 32, 32, can_link="limit")` repeats the limit variant on the current
code; the `link` and `proposed` variants went with `ProposedCanLink` (removed from bench/, not
adopted: issue 20).
"""


def _figs(prefix: str, res: dict[str, Any], n: int, targets: bool) -> list[Figure]:
    passed = float(res["outcomes"].get("pass", 0))
    t = (lambda v: v) if targets else (lambda v: None)  # noqa: E731
    sim = res.get("simulator", {})
    return [
        Figure(f"{prefix}.boards_pass", passed, "boards", t(float(n))),
        Figure(f"{prefix}.wall_s", res["wall_s"], "s", None,
               note=f"the station picked x{res['plan_speed']:g}"),
        Figure(f"{prefix}.station_cpu_s", res["station_cpu_s"], "s", None, note="station process, user + sys"),
        Figure(f"{prefix}.station_cpu_cores", res["station_cpu_s"] / res["wall_s"], "cores", t(1.0),
               higher_is_better=False),
        Figure(f"{prefix}.station_peak_rss_mib", res["station_peak_rss_mib"], "MiB", None,
               note="VmHWM of the station process"),
        Figure(f"{prefix}.fleet_cpu_s", res["fleet_cpu_s"], "s", None, note="the mock fleet process"),
        Figure(f"{prefix}.fleet_peak_rss_mib", res["fleet_peak_rss_mib"], "MiB", None,
               note="sum over the fleet's processes of each one's peak"),
        Figure(f"{prefix}.simulator_max_lag_s", float(sim.get("max_lag_s", float("nan"))), "s", None,
               note=f"{sim.get('late_samples', 0):,} of {sim.get('samples', 0):,} samples late, "
                    f"{sim.get('skipped_samples', 0):,} skipped; the chamber waited "
                    f"{sim.get('held_s', 0.0):.1f} s for the fleet"),
    ]


def _case_md(n_serial: int, n_can: int, res: dict[str, Any], figs: list[Figure]) -> str:
    sim = res.get("simulator", {})
    rows = []
    for tr, d in sorted(res["per_transport"].items()):
        rows.append(f"| {tr} | {d['boards']} | {d['pass']} | {d['points']:,} | {d['samples']:,} | "
                    f"{d['lost']:,} | {d['incomplete']:,} | {d['frame_errors']:,} |")
    links = Counter((lk["kind"], lk["boards"], lk["rate_hz"], round(100 * lk["load"]))
                    for lk in res["plan_links"])
    plan = "; ".join(f"{c} {k} link(s) of {b} board(s) at {r} Hz = {pct}%" for (k, b, r, pct), c in
                     sorted(links.items()))
    md = (f"**{n_serial} UART + {n_can} CAN boards** (`station calibrate --simulate {n_serial} "
          f"--simulate-can {n_can}`, shipped settings): outcomes {res['outcomes']}; the station ran the "
          f"fleet at x{res['plan_speed']:g}; link plan: {plan}. Simulator: max lag "
          f"{sim.get('max_lag_s', 0):.2f} s, {sim.get('late_samples', 0):,} of {sim.get('samples', 0):,} "
          f"samples late, {sim.get('skipped_samples', 0):,} skipped, the chamber held "
          f"{sim.get('held_s', 0.0):.1f} s for it.\n\n" + table(figs)
          + "\n| transport | boards | PASS | points | samples in windows | lost | CAN incomplete | frame errors |\n"
          "|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")
    reasons = [r for d in res["per_transport"].values() for r in d["reasons"]]
    if reasons:
        steps = Counter(r.split(": ")[2] if r.count(": ") >= 2 else r for r in reasons)
        md += (f"\n{len(reasons)} boards did not pass; failing step: "
               + ", ".join(f"{k} × {v}" for k, v in steps.most_common()) + f". First: `{reasons[0]}`\n")
    return md


def run(quick: bool = False, speed: float | None = None) -> PartResult:
    """Full chambers at the shipped settings: what a user's first `station calibrate` does."""
    t0 = time.perf_counter()
    cases = [(8, 8)] if quick else [(32, 32), (64, 64)]
    if speed is None:
        speed = 0.0
    figs: list[Figure] = []
    md = ("Each case is `station.api.calibrate` — the code of `station calibrate --simulate N "
          "--simulate-can M` — in a fresh process at the shipped settings: the full -20 … 85 °C "
          "profile (87.5 simulated minutes), the stream rates the link budget gives, and the speed "
          "the station picks for this machine (`simulate.max_events_per_s`)"
          + (f"; here forced to x{speed:g} with bench/e2e_profile.toml" if speed > 0 else "")
          + ". The simulator's lag is the fleet's own account (its status lines), recorded with "
          "the run (`runs.batch.simulator`).\n\n")
    data: dict[str, Any] = {}
    for k, (n_serial, n_can) in enumerate(cases):
        res = run_child(speed, n_serial, n_can)
        prefix = "e2e" if k == 0 else f"e2e.b{n_serial + n_can}"
        f = _figs(prefix, res, n_serial + n_can, targets=k == 0)
        figs += f
        md += _case_md(n_serial, n_can, res, f) + "\n"
        data[f"{n_serial}+{n_can}"] = res
    if not quick:
        md += HISTORY
    return PartResult(part="e2e", title="6. End to end", command="python -m bench --only e2e" + (" --quick" if quick else "")
                      + (f" --e2e-speed {speed:g}" if speed else ""),
                      figures=figs, markdown=md, data=data,
                      elapsed_s=time.perf_counter() - t0, quick=quick)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args and args[0] == "--child":
        child_main(float(args[1]), int(args[2]), int(args[3]), int(args[4]), args[5], args[6], args[7],
                   float(args[8]))
        return 0
    speed = float(args[args.index("--speed") + 1]) if "--speed" in args else None
    r = run(quick="--quick" in args, speed=speed)
    for f in r.figures:
        print(f.line())
    print(r.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
