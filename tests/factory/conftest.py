"""A real PostgreSQL for the factory tests: one cluster per session, started and stopped here.

Missing server binaries are a failure, not a skip: CI (.ci/run) installs Debian's
``postgresql`` package, and a factory feature that was never run against a real
server is not tested.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import pytest

from tests.factory.pg_cluster import PgCluster

_names = itertools.count()


@pytest.fixture(scope="session")
def pg_cluster() -> Iterator[PgCluster]:
    cluster = PgCluster()
    cluster.start()
    try:
        yield cluster
    finally:
        cluster.destroy()


@pytest.fixture
def pg_auth(pg_cluster: PgCluster, monkeypatch: pytest.MonkeyPatch) -> PgCluster:
    """The cluster's password where libpq looks for it (PGPASSFILE), never in a URL."""
    monkeypatch.delenv("PGPASSWORD", raising=False)
    monkeypatch.setenv("PGPASSFILE", str(pg_cluster.pgpass))
    return pg_cluster


@pytest.fixture
def central_url(pg_auth: PgCluster) -> str:
    """A fresh, empty database on the session's cluster."""
    return pg_auth.create_database(f"central_{next(_names)}")
