"""The layout of a station's SQLite database, and how an older one is brought up to date.

Layout (``PRAGMA user_version`` = :data:`SCHEMA_VERSION`)::

    runs             one row per run: identity, versions, hashes, limits, start/end,
                     and ``batch``: the targets and simulation the run was made of
                     (what ``--resume`` restarts without a command line)
    boards           (run_id, board): port, transport, uid, serial, firmware
    steps            (run_id, board): the board's current state-machine step
    events           append-only log: step changes and messages, per board or run
    points           (run_id, board, attempt, idx): the journal of accepted points; attempt
                     is the board's collection attempt (1, then one more per retry from
                     zero), so every attempt's points are kept and reads take the latest
    results          (run_id, board): the latest result; ``record`` is the whole
                     BoardResult as JSON (the source load_run reads)
    results_history  earlier results of the same board, never deleted
    coefficients     (run_id, board, sensor, piece, axis): n, slope, intercept
    sensors          (run_id, board, sensor): residual rms/max, jump per axis
    checks           (run_id, board, seq): each limit check, limits as numbers
    nvm              (run_id, board): as-found / as-left JSON, written, verified
    spool_applied    ids of replayed spool lines
    meta             (key): ``db_uuid``, this database's own identity, from which the
                     factory's keys of its runs, boards and points are derived
    outbox           (seq): every operation ever applied, in order: its stable UUID,
                     its name, its JSON arguments and their CRC-32 (what sync sends)
    outbox_rejected  (seq): journal rows the version-3 migration could not queue, and why
    sync_position    (central): the last outbox seq a central database acknowledged
    sync_refused     (central, seq): outbox rows a sync refused as corrupt, and why
    certificates     (cert_id): the signed calibration certificates issued here

``coefficients``, ``sensors`` and ``checks`` are derived from the result in the
same transaction; they exist for SQL queries across boards and lots.

Why migrations are a list of SQL steps: a station on the line opens the
database its previous software version wrote; each step brings one version to
the next inside one transaction, so a crash mid-migration leaves the old
version intact, and a database newer than the station is refused.

Why the outbox is a table of this database and not a second file: the operation
and its place in the queue are written in one SQLite transaction, so nothing can
be journaled without being queued for the factory, and a crash can neither lose
nor duplicate a queued operation. Version 3 also queues what a version-2
database already holds (station/store/backfill.py), so an upgraded station's
history reaches the factory too.

Version 4 adds the attempt to the points key: before it, a board retried from zero
journaled its new points under indices the first attempt had taken, and the store
refused them (lost for a resume, never queued for the factory).
"""

from __future__ import annotations

from typing import Final

__all__ = ["MIGRATIONS", "POINTS_SQL", "RESULT_COLUMNS", "SCHEMA_SQL", "SCHEMA_VERSION", "V3_SQL"]

SCHEMA_VERSION: Final = 4

V3_SQL = """
CREATE TABLE meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE outbox (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    op_id TEXT NOT NULL UNIQUE,
    op TEXT NOT NULL,
    args TEXT NOT NULL,
    at_ns INTEGER NOT NULL,
    crc INTEGER NOT NULL
);
CREATE TABLE outbox_rejected (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    source TEXT NOT NULL,
    reason TEXT NOT NULL,
    at_ns INTEGER NOT NULL
);
CREATE TABLE sync_position (
    central TEXT PRIMARY KEY,
    url TEXT NOT NULL,
    seq INTEGER NOT NULL,
    updated_ns INTEGER NOT NULL
);
CREATE TABLE sync_refused (
    central TEXT NOT NULL,
    seq INTEGER NOT NULL,
    op_id TEXT NOT NULL,
    reason TEXT NOT NULL,
    at_ns INTEGER NOT NULL,
    PRIMARY KEY (central, seq)
);
CREATE TABLE certificates (
    cert_id TEXT PRIMARY KEY,
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    uid TEXT,
    serial TEXT,
    issued TEXT NOT NULL,
    key_id TEXT NOT NULL,
    demo INTEGER NOT NULL,
    document TEXT NOT NULL
);
"""

POINTS_SQL = """
CREATE TABLE {table} (
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    attempt INTEGER NOT NULL DEFAULT 1,
    idx INTEGER NOT NULL,
    t_us INTEGER NOT NULL,
    temperature REAL,
    gx REAL, gy REAL, gz REAL,
    ax REAL, ay REAL, az REAL,
    gyro_accepted INTEGER NOT NULL,
    accel_accepted INTEGER NOT NULL,
    PRIMARY KEY (run_id, board, attempt, idx)
) WITHOUT ROWID
"""
"""The points journal (version 4 on): keyed by the board's collection attempt, so a board
retried from zero journals its new points beside the earlier attempt's."""

POINT_COLUMNS = (
    "run_id, board, idx, t_us, temperature, gx, gy, gz, ax, ay, az, gyro_accepted, accel_accepted"
)
"""The columns of a version-3 points row (the version-4 migration copies them as attempt 1)."""

SCHEMA_SQL = """
CREATE TABLE runs (
    run_id TEXT PRIMARY KEY,
    station_id TEXT NOT NULL,
    operator TEXT NOT NULL,
    lot TEXT NOT NULL,
    software_version TEXT NOT NULL,
    git_describe TEXT NOT NULL,
    config_hash TEXT NOT NULL,
    limits_hash TEXT NOT NULL,
    started TEXT NOT NULL,
    ended TEXT,
    aborted INTEGER NOT NULL DEFAULT 0,
    config_toml TEXT NOT NULL DEFAULT '',
    limits TEXT NOT NULL DEFAULT '{}',
    paths TEXT NOT NULL DEFAULT '{}',
    batch TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE boards (
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    port TEXT NOT NULL,
    transport TEXT NOT NULL,
    uid TEXT,
    serial TEXT,
    firmware TEXT,
    updated_ns INTEGER NOT NULL,
    PRIMARY KEY (run_id, board)
);
CREATE TABLE steps (
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    step TEXT NOT NULL,
    detail TEXT NOT NULL DEFAULT '',
    updated TEXT NOT NULL,
    updated_ns INTEGER NOT NULL,
    PRIMARY KEY (run_id, board)
);
CREATE TABLE events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id TEXT NOT NULL,
    board INTEGER,
    at TEXT NOT NULL,
    at_ns INTEGER NOT NULL,
    level TEXT NOT NULL,
    message TEXT NOT NULL
);
CREATE INDEX events_run ON events (run_id, board, id);
""" + POINTS_SQL.format(table="points") + """;
CREATE TABLE results (
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    outcome TEXT NOT NULL,
    reasons TEXT NOT NULL,
    failed_step TEXT,
    marginal INTEGER NOT NULL,
    points INTEGER NOT NULL,
    rejected_windows INTEGER NOT NULL,
    record TEXT NOT NULL,
    saved TEXT NOT NULL,
    saved_ns INTEGER NOT NULL,
    PRIMARY KEY (run_id, board)
);
CREATE TABLE results_history (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    outcome TEXT NOT NULL,
    reasons TEXT NOT NULL,
    failed_step TEXT,
    marginal INTEGER NOT NULL,
    points INTEGER NOT NULL,
    rejected_windows INTEGER NOT NULL,
    record TEXT NOT NULL,
    saved TEXT NOT NULL,
    saved_ns INTEGER NOT NULL,
    superseded_ns INTEGER NOT NULL
);
CREATE TABLE coefficients (
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    sensor TEXT NOT NULL,
    piece TEXT NOT NULL,
    axis TEXT NOT NULL,
    unit TEXT NOT NULL,
    n REAL,
    solvable INTEGER NOT NULL,
    spread_c REAL,
    slope REAL,
    intercept REAL,
    PRIMARY KEY (run_id, board, sensor, piece, axis)
);
CREATE TABLE sensors (
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    sensor TEXT NOT NULL,
    unit TEXT NOT NULL,
    residual_rms REAL,
    residual_max REAL,
    jump_x REAL, jump_y REAL, jump_z REAL,
    PRIMARY KEY (run_id, board, sensor)
);
CREATE TABLE checks (
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    seq INTEGER NOT NULL,
    name TEXT NOT NULL,
    sensor TEXT NOT NULL,
    piece TEXT,
    axis TEXT,
    value REAL,
    low REAL,
    high REAL,
    unit TEXT NOT NULL,
    passed INTEGER NOT NULL,
    marginal INTEGER NOT NULL,
    PRIMARY KEY (run_id, board, seq)
);
CREATE TABLE nvm (
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    written INTEGER NOT NULL,
    verified INTEGER NOT NULL,
    sequence INTEGER,
    slot INTEGER,
    as_found TEXT NOT NULL,
    as_left TEXT NOT NULL,
    record_hex TEXT,
    post_write_residual TEXT,
    updated_ns INTEGER NOT NULL,
    PRIMARY KEY (run_id, board)
);
CREATE TABLE spool_applied (
    id TEXT PRIMARY KEY,
    applied_ns INTEGER NOT NULL
);
""" + V3_SQL


MIGRATIONS: Final[dict[int, tuple[str, ...]]] = {
    # version 1 -> 2: the run records how its batch was made (targets, simulated fleet)
    2: ("ALTER TABLE runs ADD COLUMN batch TEXT NOT NULL DEFAULT '{}'",),
    # version 2 -> 3: the outbox towards the factory's database, and certificates
    # (the store then queues the history already journaled, in the same transaction)
    3: tuple(s.strip() for s in V3_SQL.split(";") if s.strip()),
    # version 3 -> 4: the points journal carries the board's collection attempt in its key
    # (SQLite cannot change a primary key in place: the table is rebuilt, rows as attempt 1)
    4: (
        POINTS_SQL.format(table="points_v4").strip(),
        f"INSERT INTO points_v4 ({POINT_COLUMNS}, attempt) SELECT {POINT_COLUMNS}, 1 FROM points",
        "DROP TABLE points",
        "ALTER TABLE points_v4 RENAME TO points",
    ),
}
"""SQL that takes a database from version ``v - 1`` to ``v``."""

RESULT_COLUMNS = (
    "run_id, board, outcome, reasons, failed_step, marginal, points, rejected_windows, "
    "record, saved, saved_ns"
)


