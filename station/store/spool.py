"""The spool: where a write goes when the database cannot take it, so no record is lost.

Why a file of JSON lines beside (or away from) the database: the users' first
complaint about peer tools is a result lost because a disk write or an upload
failed. When a write fails (disk full, a read-only or vanished file system, a
locked database) the operation is appended here, fsync'd, *before* the caller
hears of the failure; the store applies the lines once the database works
again. Each line carries an id that the store records in the same transaction
that applies it, so a replay that is interrupted and repeated applies every
line exactly once; each line also carries its time, so a late replay never
overwrites a newer step or result with an older one.

This module only keeps the file: append a line, read the lines, keep the ones
that were not applied. What a line means is the store's business.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["Spool", "fsync_dir"]


class Spool:
    """An append-only file of JSON lines, written durably one line at a time."""

    def __init__(self, path: Path) -> None:
        self.path = path

    @classmethod
    def beside(cls, db: Path, spool: str | os.PathLike[str] | None = None) -> Spool:
        """The spool of a database: ``<db>.spool.jsonl``, or in a directory / at a path given."""
        if spool is None:
            return cls(db.with_name(db.name + ".spool.jsonl"))
        sp = Path(spool)
        is_file = sp.suffix == ".jsonl" and not sp.is_dir()
        return cls(sp if is_file else sp / (db.name + ".spool.jsonl"))

    def exists(self) -> bool:
        return self.path.exists()

    def append(self, line: str) -> None:
        """Append one line and make it durable (raises OSError when that is impossible)."""
        path = self.path
        path.parent.mkdir(parents=True, exist_ok=True)
        new = not path.exists()
        with path.open("a+b") as f:
            if f.tell() > 0:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":  # a torn line from a crash: do not glue onto it
                    f.write(b"\n")
            f.write(line.encode("utf-8") + b"\n")
            f.flush()
            os.fsync(f.fileno())
        if new:
            fsync_dir(path.parent)

    def lines(self) -> list[bytes]:
        """Every non-empty line in order; [] when there is no spool (raises OSError otherwise)."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return []
        return [line for line in raw.split(b"\n") if line.strip()]

    def pending(self) -> int:
        return len(self.lines())

    def keep(self, kept: list[bytes]) -> None:
        """Replace the spool by the lines not applied (none: remove it), atomically."""
        path = self.path
        if kept:
            tmp = path.with_name(path.name + ".tmp")
            with tmp.open("wb") as f:
                f.write(b"\n".join(kept) + b"\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        elif path.exists():
            path.unlink()
        fsync_dir(path.parent)


def fsync_dir(directory: Path) -> None:
    """Make a new file's name durable too (best effort: not every platform allows it)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
