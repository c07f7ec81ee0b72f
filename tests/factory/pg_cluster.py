"""A throwaway PostgreSQL cluster in a temporary directory, for the tests and the bench.

Why our own cluster and not a server that may be running: the tests stop it
mid-sync and restart it, and must never touch a database somebody uses. It
listens on 127.0.0.1 on a free port (password authentication, scram-sha-256,
so the station's credential handling is exercised for real) and on a Unix
socket in its own directory. PostgreSQL refuses to run as root, and CI runs as
root: then initdb, pg_ctl and the server run as the ``postgres`` user
(``runuser``), in a directory that user owns.
"""

from __future__ import annotations

import glob
import os
import pwd
import secrets
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

__all__ = ["PgCluster", "find_bindir"]

INSTALL_HINT = "apt-get install postgresql (Debian's server package: initdb, pg_ctl, postgres)"


def find_bindir() -> Path:
    """Where initdb and pg_ctl are: pg_config --bindir, Debian's versioned path, or PATH."""
    candidates: list[Path] = []
    try:
        out = subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            candidates.append(Path(out.stdout.strip()))
    except (OSError, subprocess.SubprocessError):
        pass
    candidates += [Path(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)]
    found = shutil.which("initdb")
    if found:
        candidates.append(Path(found).resolve().parent)
    for c in candidates:
        if (c / "initdb").exists() and (c / "pg_ctl").exists() and (c / "postgres").exists():
            return c
    raise RuntimeError(f"PostgreSQL server binaries not found (looked in {[str(c) for c in candidates]}):"
                       f" {INSTALL_HINT}")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PgCluster:
    """initdb + pg_ctl start/stop of one cluster; `url()` names a database on it (no password)."""

    def __init__(self, *, fsync: bool = False, max_connections: int = 100) -> None:
        self.bindir = find_bindir()
        self.base = Path(tempfile.mkdtemp(prefix="imucal-pg-"))
        self.data = self.base / "data"
        self.sock = self.base / "sock"
        self.sock.mkdir()
        self.log = self.base / "server.log"
        self.port = free_port()
        self.user = "postgres"
        self.password = "pw-" + secrets.token_hex(12)
        self.pgpass = self.base / "pgpass"
        self._fsync = fsync
        self._max_connections = max_connections
        self._as_postgres = os.geteuid() == 0
        if self._as_postgres:
            pw = pwd.getpwnam("postgres")
            for p in (self.base, self.sock):
                os.chown(p, pw.pw_uid, pw.pw_gid)
        pwfile = self.base / "pwfile"
        pwfile.write_text(self.password + "\n")
        if self._as_postgres:
            os.chown(pwfile, pwd.getpwnam("postgres").pw_uid, -1)
        self._run("initdb", "-D", str(self.data), "-U", self.user, "--pwfile", str(pwfile),
                  "--auth-local=trust", "--auth-host=scram-sha-256", "-E", "UTF8", "--locale=C", "-N")
        pwfile.unlink()
        self.pgpass.write_text(f"127.0.0.1:{self.port}:*:{self.user}:{self.password}\n")
        self.pgpass.chmod(0o600)
        self.running = False

    def _run(self, tool: str, *args: str, timeout: float = 120.0) -> str:
        cmd = [str(self.bindir / tool), *args]
        if self._as_postgres:
            cmd = ["runuser", "-u", "postgres", "--", *cmd]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=self.base)
        if out.returncode != 0:
            log = self.log.read_text(errors="replace")[-2000:] if self.log.exists() else ""
            raise RuntimeError(f"{tool} {' '.join(args)} failed ({out.returncode}): {out.stderr.strip()}\n{log}")
        return out.stdout

    def start(self) -> None:
        opts = (f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.sock}"
                f" -c max_connections={self._max_connections} -c fsync={'on' if self._fsync else 'off'}"
                + ("" if self._fsync else " -c synchronous_commit=off -c full_page_writes=off"))
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60", "-o", opts, "start")
        self.running = True

    def stop(self, mode: str = "fast") -> None:
        """Stop the server (``immediate``: as if the machine lost power; the data stays)."""
        if self.running:
            self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop")
            self.running = False

    def url(self, database: str = "postgres") -> str:
        return f"postgresql://{self.user}@127.0.0.1:{self.port}/{database}"

    def admin(self) -> str:
        """A conninfo over the cluster's Unix socket (trust): for creating databases in tests."""
        return f"host={self.sock} port={self.port} user={self.user} dbname=postgres"

    def create_database(self, name: str) -> str:
        import psycopg

        with psycopg.connect(self.admin(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def server_pids(self) -> list[int]:
        """The postmaster and its children (the bench adds up their CPU)."""
        pidfile = self.data / "postmaster.pid"
        try:
            master = int(pidfile.read_text().splitlines()[0])
        except (OSError, ValueError, IndexError):
            return []
        pids = [master]
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                except (OSError, ValueError, IndexError):
                    continue
                if ppid == master:
                    pids.append(int(d.name))
        return pids

    def destroy(self) -> None:
        try:
            self.stop("immediate")
        finally:
            shutil.rmtree(self.base, ignore_errors=True)


def scalar(url: str, sql: str) -> object:
    """The one value a query returns (tests and the bench count what landed)."""
    import psycopg

    with psycopg.connect(url) as conn:
        row = conn.execute(sql).fetchone()
    assert row is not None, sql
    return row[0]
