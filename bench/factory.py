"""Part 7: many stations syncing into one PostgreSQL: boards/s, commit-to-central latency, CPU, counts.

A throwaway PostgreSQL 15 cluster on this machine (tests/factory/pg_cluster.py,
``fsync=on`` and ``synchronous_commit=on``: durable, as a factory server runs),
and *station processes*: each a separate ``python -m bench.factory worker``
that writes one batch of 64 boards through the real ``RecordStore`` (SQLite,
WAL, ``synchronous=FULL``, one transaction per operation, the outbox filled in
the same transaction) the way the engine writes it -- every board's two
add_board calls, 15 steps, 24 points journaled with the other boards' in 6
rounds, the NVM as found, a log line and the result (tests/factory/lot.py) --
while the real background ``SyncWorker`` (``records.sync_interval_s`` = 1 s,
500 operations per central transaction) sends its outbox. No calibration runs:
the figures are about the records' way to the factory.

1. **Live**: 16 processes x 64 boards start together and pace their writes over
   ``--pace`` seconds (a batch's records trickle in; a real batch takes an hour).
   Latency of a board = the time its result is central (the worker's commit of
   the batch that holds the result's outbox row) minus the time its local
   commit returned, both ``time.time()`` in the same process. Counted in
   PostgreSQL afterwards: 1,024 results, 1,024 x 24 points, and one applied
   operation per queued one (none lost, none doubled).
2. **Backlog**: the same 16 x 64 written with no sync (the factory away), then
   every station syncs at once: boards/s = 1,024 / (last station done - start).
3. **Throughput vs one INSERT per row**: one station's outbox (64 boards) sent by
   ``sync_once`` (a transaction of 500 operations through libpq's pipeline), and
   the same statements sent one INSERT per row, each its own autocommitted
   transaction, into a fresh database of the same cluster: rows/s of each.

CPU: the station processes' own ``getrusage`` (user + system, from the moment
they start writing or syncing, Python's start-up left out) and the server's
(the postmaster's own and its reaped children's times from ``/proc``, plus its
live children's) over the phase, as cores = CPU seconds / wall seconds.
Repeated ``--reps`` times (3, ``--quick`` 1 with 4 x 16 boards); the medians
are the figures.

    python -m bench --only factory [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from .common import ROOT, Figure, PartResult, median, table

N_POINTS = 24


# --------------------------------------------------------------------------- the station process


def worker_main(argv: list[str]) -> int:
    """One synthetic station: write a batch through RecordStore, sync it, report as JSON."""
    ap = argparse.ArgumentParser(prog="bench.factory worker")
    ap.add_argument("--db", required=True)
    ap.add_argument("--url", required=True)
    ap.add_argument("--index", type=int, required=True)
    ap.add_argument("--boards", type=int, default=64)
    ap.add_argument("--pace", type=float, default=0.0, help="seconds over which the batch is written")
    ap.add_argument("--mode", choices=("live", "offline", "drain"), default="live")
    ap.add_argument("--start-at", type=float, default=0.0, help="time.time() to begin (all together)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from station.factory.sync import SyncWorker, sync_once
    from station.store import RecordStore
    from station.store.central import CentralStore
    from station.store.outbox import Outbox
    from tests.factory import lot

    out: dict[str, Any] = {"index": a.index}

    def cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return ru.ru_utime + ru.ru_stime

    cpu0 = 0.0
    if a.mode in ("live", "offline"):
        store = RecordStore(a.db)
        commits: dict[int, tuple[int, float]] = {}
        central_at: list[tuple[int, float]] = []
        lock = threading.Lock()

        def on_batch(seq: int, at: float) -> None:
            with lock:
                central_at.append((seq, at))

        worker = None
        if a.mode == "live":
            worker = SyncWorker(a.db, a.url, interval_s=1.0, retry_max_s=5.0, on_batch=on_batch)
        calls = a.boards + N_POINTS // 4
        gap = a.pace / calls if a.pace else 0.0
        while time.time() < a.start_at:
            time.sleep(0.01)
        cpu0 = cpu()  # from here: the station's work, not Python's start-up
        if worker is not None:
            worker.start()
        t0 = time.time()
        nxt = [t0]

        def pace() -> None:
            nxt[0] += gap
            delay = nxt[0] - time.time()
            if delay > 0:
                time.sleep(delay)

        def on_result(board: int) -> None:
            commits[board] = (store.outbox_last_seq(), time.time())

        lot.write_batch(store, f"R{a.index:02d}", "LOAD", a.boards, station=f"ST-{a.index:02d}",
                        uid_base=a.index * 10_000, n_points=N_POINTS, seed=a.index, on_result=on_result,
                        pace=pace if gap else None)
        written = time.time()
        queued = store.outbox_last_seq()
        store.close()
        if worker is not None:
            with Outbox(a.db) as ob:
                while time.time() < written + 120:
                    with lock:
                        done = central_at[-1][0] if central_at else 0
                    if done >= queued:
                        break
                    time.sleep(0.05)
            worker.stop(10.0)
        lat = []
        for _board, (seq, at) in sorted(commits.items()):
            when = next((t for s, t in central_at if s >= seq), None)
            lat.append(None if when is None else when - at)
        out.update(t0=t0, written=written, queued=queued, latencies=lat,
                   central_done=central_at[-1][1] if central_at else None)
    else:
        while time.time() < a.start_at:
            time.sleep(0.005)
        cpu0 = cpu()
        t0 = time.time()
        with Outbox(a.db) as ob, CentralStore(a.url) as central:
            report = sync_once(ob, central)
        out.update(t0=t0, done=time.time(), sent=report.sent, left=report.left)
    out["cpu_s"] = cpu() - cpu0
    Path(a.out).write_text(json.dumps(out))
    return 0


# --------------------------------------------------------------------------- the runner


def _server_cpu(cluster: Any) -> float:
    """CPU seconds of the server so far: the postmaster, its reaped children and its live ones."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for i, pid in enumerate(cluster.server_pids()):
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        # fields[11..14] = utime, stime, cutime, cstime (proc(5) numbering minus the first two)
        total += (int(fields[11]) + int(fields[12])) / tick
        if i == 0:
            total += (int(fields[13]) + int(fields[14])) / tick
    return total


def _stations(cluster: Any, url: str, work: Path, n: int, boards: int, mode: str, pace: float,
              tag: str) -> list[dict[str, Any]]:
    start_at = time.time() + 2.0
    procs = []
    for i in range(n):
        out = work / f"{tag}-{i}.json"
        cmd = [sys.executable, "-m", "bench.factory", "worker", "--db", str(work / f"{tag}-{i}.db"),
               "--url", url, "--index", str(i), "--boards", str(boards), "--pace", str(pace),
               "--mode", mode, "--start-at", str(start_at), "--out", str(out)]
        procs.append((subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ)), out))
    for p, _ in procs:
        if p.wait(timeout=600) != 0:
            raise RuntimeError(f"station process failed ({p.returncode})")
    return [json.loads(out.read_text()) for _, out in procs]


def _count(url: str, sql: str) -> int:
    import psycopg

    with psycopg.connect(url) as conn:
        row = conn.execute(sql).fetchone()
        return int(row[0]) if row else 0


def _check(url: str, queued: int, boards: int) -> dict[str, int]:
    applied = _count(url, "SELECT count(*) FROM applied_ops")
    distinct = _count(url, "SELECT count(DISTINCT op_id) FROM applied_ops")
    return {
        "queued": queued, "applied": applied, "duplicated": applied - distinct,
        "missing": queued - distinct,
        "results": _count(url, "SELECT count(*) FROM results"),
        "points": _count(url, "SELECT count(*) FROM points"),
        "boards_expected": boards,
    }


def live(cluster: Any, work: Path, n: int, boards: int, pace: float, rep: int) -> dict[str, Any]:
    url = cluster.create_database(f"live{rep}")
    cpu0, w0 = _server_cpu(cluster), time.time()
    res = _stations(cluster, url, work, n, boards, "live", pace, f"live{rep}")
    wall = time.time() - w0 - 2.0
    server = _server_cpu(cluster) - cpu0
    lat = sorted(x for r in res for x in r["latencies"] if x is not None)
    missing_lat = sum(1 for r in res for x in r["latencies"] if x is None)
    first = min(r["t0"] for r in res)
    last = max(r["central_done"] or r["written"] for r in res)
    counts = _check(url, sum(r["queued"] for r in res), n * boards)
    return {"latencies": lat, "no_latency": missing_lat, "p50": _pct(lat, 50), "p99": _pct(lat, 99),
            "max": lat[-1] if lat else float("nan"), "wall": wall, "span": last - first,
            "station_cores": sum(r["cpu_s"] for r in res) / wall, "server_cores": server / wall,
            **counts}


def backlog(cluster: Any, work: Path, n: int, boards: int, rep: int) -> dict[str, Any]:
    url = cluster.create_database(f"backlog{rep}")
    _stations(cluster, url, work, n, boards, "offline", 0.0, f"bl{rep}")
    # the offline databases are the drain's input: rename them to the drain's names
    for i in range(n):
        os.replace(work / f"bl{rep}-{i}.db", work / f"dr{rep}-{i}.db")
        for ext in ("-wal", "-shm"):
            src = work / f"bl{rep}-{i}.db{ext}"
            if src.exists():
                os.replace(src, work / f"dr{rep}-{i}.db{ext}")
    cpu0 = _server_cpu(cluster)
    res = _stations(cluster, url, work, n, boards, "drain", 0.0, f"dr{rep}")
    start = min(r["t0"] for r in res)
    drain = max(r["done"] for r in res) - start
    server = _server_cpu(cluster) - cpu0
    counts = _check(url, sum(r["sent"] for r in res), n * boards)
    return {"drain_s": drain, "boards_per_s": n * boards / drain, "ops_per_s": counts["applied"] / drain,
            "station_cores": sum(r["cpu_s"] for r in res) / drain, "server_cores": server / drain,
            "left": sum(r["left"] for r in res), **counts}


def throughput(cluster: Any, work: Path, boards: int, rep: int) -> dict[str, Any]:
    """sync_once against one INSERT per row (autocommit), the same rows, the same cluster."""
    import psycopg

    from station.factory.sync import sync_once
    from station.store import RecordStore
    from station.store.central import _CENTRAL_OPS, CentralStore, _Ctx
    from station.store.outbox import Outbox, OutboxRow
    from tests.factory import lot

    db = work / f"tp{rep}.db"
    with RecordStore(db) as store:
        lot.write_batch(store, "R-TP", "TP", boards, n_points=N_POINTS)
    ours_url = cluster.create_database(f"tp_ours{rep}")
    base_url = cluster.create_database(f"tp_base{rep}")
    with Outbox(db) as ob:
        source = ob.db_uuid()
        rows = [r for r in ob.read_after(0, 10**9) if isinstance(r, OutboxRow)]
        with CentralStore(ours_url) as central:
            t = time.perf_counter()
            report = sync_once(ob, central)
            ours_s = time.perf_counter() - t
    CentralStore(base_url).close()  # the same schema
    ctx = _Ctx(source)
    n_rows = 0
    with psycopg.connect(base_url, autocommit=True) as conn:
        cur = conn.cursor()
        t = time.perf_counter()
        for r in rows:
            import uuid

            op_id = uuid.UUID(r.op_id)
            for sql, params, many in _CENTRAL_OPS[r.op](ctx, r.args, op_id):
                for p in (params if many else [params]):
                    cur.execute(sql, p)
                    n_rows += 1
            cur.execute("INSERT INTO applied_ops (op_id, source_uuid, seq, op) VALUES (%s,%s,%s,%s)",
                        (op_id, uuid.UUID(source), r.seq, r.op))
            n_rows += 1
        base_s = time.perf_counter() - t
    same = (_count(ours_url, "SELECT count(*) FROM points") == _count(base_url, "SELECT count(*) FROM points")
            and _count(ours_url, "SELECT count(*) FROM events") == _count(base_url, "SELECT count(*) FROM events"))
    return {"ops": report.sent, "rows": n_rows, "ours_s": ours_s, "base_s": base_s,
            "ours_rows_per_s": n_rows / ours_s, "base_rows_per_s": n_rows / base_s,
            "ratio": base_s / ours_s, "same_rows": same}


def _pct(xs: list[float], p: float) -> float:
    if not xs:
        return float("nan")
    k = min(len(xs) - 1, max(0, int(round(p / 100 * (len(xs) - 1)))))
    return xs[k]


def run(quick: bool = False) -> PartResult:
    sys.path.insert(0, str(ROOT))
    from tests.factory.pg_cluster import PgCluster

    t0 = time.perf_counter()
    n, boards = (4, 16) if quick else (16, 64)
    reps = 1 if quick else 3
    pace = 10.0 if quick else 20.0
    cluster = PgCluster(fsync=True, max_connections=200)
    cluster.start()
    os.environ["PGPASSFILE"] = str(cluster.pgpass)
    os.environ.pop("PGPASSWORD", None)
    lives, backs, tps = [], [], []
    try:
        with tempfile.TemporaryDirectory(prefix="bench-factory-") as tmp:
            work = Path(tmp)
            for rep in range(reps):
                lives.append(live(cluster, work, n, boards, pace, rep))
                backs.append(backlog(cluster, work, n, boards, rep))
                tps.append(throughput(cluster, work, boards, rep))
    finally:
        cluster.destroy()
    m = {k: median([r[k] for r in lives]) for k in ("p50", "p99", "max", "station_cores", "server_cores")}
    b = {k: median([r[k] for r in backs]) for k in ("boards_per_s", "ops_per_s", "drain_s", "station_cores",
                                                   "server_cores")}
    tp = {k: median([r[k] for r in tps]) for k in ("ours_rows_per_s", "base_rows_per_s", "ratio")}
    lost = max(r["missing"] for r in lives + backs)
    dup = max(r["duplicated"] for r in lives + backs)
    central_boards = min(r["results"] for r in lives + backs)
    total = n * boards
    figures = [
        Figure("factory.boards_central", central_boards, "boards", target=total, higher_is_better=True),
        Figure("factory.ops_lost", lost, "ops", target=0, higher_is_better=False),
        Figure("factory.ops_duplicated", dup, "ops", target=0, higher_is_better=False),
        Figure("factory.live.latency_p50_s", m["p50"], "s", target=10.0, higher_is_better=False),
        Figure("factory.live.latency_p99_s", m["p99"], "s", target=10.0, higher_is_better=False),
        Figure("factory.live.latency_max_s", m["max"], "s", target=10.0, higher_is_better=False),
        Figure("factory.live.station_cores", m["station_cores"], "cores"),
        Figure("factory.live.server_cores", m["server_cores"], "cores"),
        Figure("factory.backlog.boards_per_s", b["boards_per_s"], "boards/s"),
        Figure("factory.backlog.ops_per_s", b["ops_per_s"], "ops/s"),
        Figure("factory.backlog.drain_s", b["drain_s"], "s"),
        Figure("factory.backlog.station_cores", b["station_cores"], "cores"),
        Figure("factory.backlog.server_cores", b["server_cores"], "cores"),
        Figure("factory.sync_rows_per_s", tp["ours_rows_per_s"], "rows/s"),
        Figure("factory.insert_per_row_rows_per_s", tp["base_rows_per_s"], "rows/s"),
        Figure("factory.sync_over_insert_per_row", tp["ratio"], "x"),
    ]
    same = all(r["same_rows"] for r in tps)
    md = [
        f"{n} station processes x {boards} boards ({total} boards, {lives[0]['queued']:,} operations a run,"
        f" {N_POINTS} points a board), {reps} run(s) of each phase; medians.",
        "",
        table(figures),
        "",
        "| run | live p50 s | p99 s | max s | writes span s | station cores | server cores | backlog boards/s |"
        " drain s | sync rows/s | 1 INSERT/row rows/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, (lv, bl, t) in enumerate(zip(lives, backs, tps, strict=True)):
        md.append(f"| {i + 1} | {lv['p50']:.2f} | {lv['p99']:.2f} | {lv['max']:.2f} | {lv['span']:.1f} |"
                  f" {lv['station_cores']:.2f} | {lv['server_cores']:.2f} | {bl['boards_per_s']:.0f} |"
                  f" {bl['drain_s']:.2f} | {t['ours_rows_per_s']:,.0f} | {t['base_rows_per_s']:,.0f} |")
    md += [
        "",
        f"Counted in PostgreSQL after every run: results = boards ({central_boards} of {total} in the worst run),"
        f" points = boards x {N_POINTS}, applied operations = queued operations ({lost} missing, {dup} doubled"
        f" in the worst run). The one-INSERT-per-row baseline wrote the same rows (checked: {same}).",
        "",
        "What limits it: the live latency is the worker's poll interval (`records.sync_interval_s` = 1 s) plus"
        " a batch's transaction; the backlog is the server's CPU and its WAL fsyncs (one per 500-operation"
        " transaction here, one per row in the baseline), shared with 16 Python processes on 2 cores.",
    ]
    return PartResult(part="factory", title="7. Many stations: sync into one PostgreSQL",
                      command="python -m bench --only factory" + (" --quick" if quick else ""),
                      figures=figures, markdown="\n".join(md),
                      data={"live": [{k: v for k, v in r.items() if k != "latencies"} for r in lives],
                            "backlog": backs, "throughput": tps},
                      elapsed_s=time.perf_counter() - t0, quick=quick)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "worker":
        sys.exit(worker_main(sys.argv[2:]))
    from .common import main_part

    main_part(run)
