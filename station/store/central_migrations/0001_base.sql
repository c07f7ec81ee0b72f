-- Central schema 1: every station's runs, boards, steps, events, points, NVM and results.
-- Keys are UUIDs the stations derive from their own database's identity, so records of
-- different stations never collide and a record sent twice lands once.
CREATE TABLE central_meta (
    key text PRIMARY KEY,
    value text NOT NULL
);
INSERT INTO central_meta (key, value) VALUES ('central_id', gen_random_uuid()::text);

CREATE TABLE sources (
    source_uuid uuid PRIMARY KEY,
    station_id text NOT NULL DEFAULT '',
    first_seen timestamptz NOT NULL DEFAULT now(),
    last_seen timestamptz NOT NULL DEFAULT now(),
    last_seq bigint NOT NULL DEFAULT 0
);

CREATE TABLE applied_ops (
    op_id uuid PRIMARY KEY,
    source_uuid uuid NOT NULL,
    seq bigint NOT NULL,
    op text NOT NULL,
    applied_at timestamptz NOT NULL DEFAULT now()
);
CREATE INDEX applied_ops_source ON applied_ops (source_uuid, seq);

CREATE TABLE runs (
    run_key uuid PRIMARY KEY,
    source_uuid uuid NOT NULL,
    run_id text NOT NULL,
    station_id text NOT NULL,
    operator text NOT NULL,
    lot text NOT NULL,
    software_version text NOT NULL,
    git_describe text NOT NULL,
    config_hash text NOT NULL,
    limits_hash text NOT NULL,
    started text NOT NULL,
    started_at timestamptz,
    ended text,
    aborted boolean NOT NULL DEFAULT false,
    config_toml text NOT NULL DEFAULT '',
    limits text NOT NULL DEFAULT '{}',
    batch text NOT NULL DEFAULT '{}',
    paths text NOT NULL DEFAULT '{}'
);
CREATE INDEX runs_lot ON runs (lot, started_at);
CREATE INDEX runs_station ON runs (station_id, started_at);
CREATE INDEX runs_started ON runs (started_at);

CREATE TABLE boards (
    board_key uuid PRIMARY KEY,
    run_key uuid NOT NULL,
    board integer NOT NULL,
    port text NOT NULL,
    transport text NOT NULL,
    uid text,
    serial text,
    firmware text,
    updated_ns bigint NOT NULL
);
CREATE INDEX boards_run ON boards (run_key, board);
CREATE INDEX boards_serial ON boards (serial);
CREATE INDEX boards_uid ON boards (uid);

CREATE TABLE steps (
    board_key uuid PRIMARY KEY,
    run_key uuid NOT NULL,
    board integer NOT NULL,
    step text NOT NULL,
    detail text NOT NULL,
    updated text NOT NULL,
    updated_ns bigint NOT NULL
);

CREATE TABLE events (
    op_id uuid PRIMARY KEY,
    run_key uuid NOT NULL,
    board integer,
    at text NOT NULL,
    at_ns bigint NOT NULL,
    level text NOT NULL,
    message text NOT NULL
);
CREATE INDEX events_run ON events (run_key, at_ns);

CREATE TABLE points (
    board_key uuid NOT NULL,
    idx integer NOT NULL,
    run_key uuid NOT NULL,
    board integer NOT NULL,
    t_us bigint NOT NULL,
    temperature double precision,
    gx double precision, gy double precision, gz double precision,
    ax double precision, ay double precision, az double precision,
    gyro_accepted boolean NOT NULL,
    accel_accepted boolean NOT NULL,
    PRIMARY KEY (board_key, idx)
);

CREATE TABLE results (
    board_key uuid PRIMARY KEY,
    run_key uuid NOT NULL,
    board integer NOT NULL,
    op_id uuid NOT NULL,
    outcome text NOT NULL,
    reasons text NOT NULL,
    failed_step text,
    marginal boolean NOT NULL,
    points integer NOT NULL,
    rejected_windows integer NOT NULL,
    record text NOT NULL,
    saved text NOT NULL,
    saved_ns bigint NOT NULL
);
CREATE INDEX results_run ON results (run_key);

CREATE TABLE results_history (
    op_id uuid PRIMARY KEY,
    board_key uuid NOT NULL,
    run_key uuid NOT NULL,
    board integer NOT NULL,
    outcome text NOT NULL,
    record text NOT NULL,
    saved text NOT NULL,
    saved_ns bigint NOT NULL,
    superseded_ns bigint NOT NULL
);

CREATE TABLE coefficients (
    board_key uuid NOT NULL,
    sensor text NOT NULL,
    piece text NOT NULL,
    axis text NOT NULL,
    run_key uuid NOT NULL,
    unit text NOT NULL,
    n double precision,
    solvable boolean NOT NULL,
    spread_c double precision,
    slope double precision,
    intercept double precision,
    saved_ns bigint NOT NULL,
    PRIMARY KEY (board_key, sensor, piece, axis)
);

CREATE TABLE sensors (
    board_key uuid NOT NULL,
    sensor text NOT NULL,
    run_key uuid NOT NULL,
    unit text NOT NULL,
    residual_rms double precision,
    residual_max double precision,
    jump_x double precision, jump_y double precision, jump_z double precision,
    saved_ns bigint NOT NULL,
    PRIMARY KEY (board_key, sensor)
);

CREATE TABLE nvm (
    board_key uuid PRIMARY KEY,
    run_key uuid NOT NULL,
    board integer NOT NULL,
    written boolean NOT NULL,
    verified boolean NOT NULL,
    sequence bigint,
    slot integer,
    as_found text NOT NULL,
    as_left text NOT NULL,
    record_hex text,
    post_write_residual text,
    updated_ns bigint NOT NULL
);
