-- Central schema 2: signed calibration certificates (station/factory/certificate.py).
CREATE TABLE certificates (
    cert_id uuid PRIMARY KEY,
    board_key uuid NOT NULL,
    run_key uuid NOT NULL,
    uid text,
    serial text,
    lot text NOT NULL,
    station_id text NOT NULL,
    issued text NOT NULL,
    key_id text NOT NULL,
    demo boolean NOT NULL,
    document text NOT NULL
);
CREATE INDEX certificates_serial ON certificates (serial);
CREATE INDEX certificates_uid ON certificates (uid);
