"""The layout of a station's SQLite database, and how an older one is brought up to date.

Layout (``PRAGMA user_version`` = :data:`SCHEMA_VERSION`)::

    runs             one row per run: identity, versions, hashes, limits, start/end,
                     and ``batch``: the targets and simulation the run was made of
                     (what ``--resume`` restarts without a command line)
    boards           (run_id, board): port, transport, uid, serial, firmware
    steps            (run_id, board): the board's current state-machine step
    events           append-only log: step changes and messages, per board or run
    points           (run_id, board, idx): the journal of accepted points
    results          (run_id, board): the latest result; ``record`` is the whole
                     BoardResult as JSON (the source load_run reads)
    results_history  earlier results of the same board, never deleted
    coefficients     (run_id, board, sensor, piece, axis): n, slope, intercept
    sensors          (run_id, board, sensor): residual rms/max, jump per axis
    checks           (run_id, board, seq): each limit check, limits as numbers
    nvm              (run_id, board): as-found / as-left JSON, written, verified
    spool_applied    ids of replayed spool lines

``coefficients``, ``sensors`` and ``checks`` are derived from the result in the
same transaction; they exist for SQL queries across boards and lots.

Why migrations are a list of SQL steps: a station on the line opens the
database its previous software version wrote; each step brings one version to
the next inside one transaction, so a crash mid-migration leaves the old
version intact, and a database newer than the station is refused.
"""

from __future__ import annotations

from typing import Final

__all__ = ["MIGRATIONS", "RESULT_COLUMNS", "SCHEMA_SQL", "SCHEMA_VERSION"]

SCHEMA_VERSION: Final = 2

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
CREATE TABLE points (
    run_id TEXT NOT NULL,
    board INTEGER NOT NULL,
    idx INTEGER NOT NULL,
    t_us INTEGER NOT NULL,
    temperature REAL,
    gx REAL, gy REAL, gz REAL,
    ax REAL, ay REAL, az REAL,
    gyro_accepted INTEGER NOT NULL,
    accel_accepted INTEGER NOT NULL,
    PRIMARY KEY (run_id, board, idx)
) WITHOUT ROWID;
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
"""

MIGRATIONS: Final[dict[int, tuple[str, ...]]] = {
    # version 1 -> 2: the run records how its batch was made (targets, simulated fleet)
    2: ("ALTER TABLE runs ADD COLUMN batch TEXT NOT NULL DEFAULT '{}'",),
}
"""SQL that takes a database from version ``v - 1`` to ``v``."""

RESULT_COLUMNS = (
    "run_id, board, outcome, reasons, failed_step, marginal, points, rejected_windows, "
    "record, saved, saved_ns"
)


