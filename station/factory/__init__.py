"""The factory: many stations' records in one PostgreSQL, lot screening, signed certificates.

Layering: above the store (it reads a station's outbox and writes the central
store), below the batch and the command line::

    cli / tui -> batch -> factory (sync, spc, certificate) -> store -> model

Modules: `sync` (the outbox to PostgreSQL, by hand or in a background worker),
`spc` (a lot's distributions and robust outliers), `spc_plot` (their PNG),
`certificate` (Ed25519-signed calibration certificates), `signing` (the key).
The guide is docs/factory.md.
"""
