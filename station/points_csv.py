"""Reading a CSV of calibration points for the offline fit.

Why strict: an offline re-fit is used to audit or redo a calibration, so a
silently skipped row would change coefficients that end up in a board. Every
problem names the file, the line and the column, and nothing is guessed.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from station.errors import InputError

GYRO_COLUMNS = ("gx", "gy", "gz")
ACCEL_COLUMNS = ("ax", "ay", "az")


@dataclass(frozen=True)
class PointTable:
    """Points as arrays: temperature (n,), gyro (n, 3), accel (n, 3) or None."""

    path: str
    temperature: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray | None


def read_points(path: str | Path) -> PointTable:
    p = Path(path)
    try:
        handle = p.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot open: {exc.strerror}") from None
    with handle:
        reader = csv.reader(handle)
        try:
            header = next(reader)
        except StopIteration:
            raise InputError(f"{p}:1: empty file (expected a header with temperature,gx,gy,gz)") from None
        except csv.Error as exc:
            raise InputError(f"{p}:1: {exc}") from None
        names = [h.strip().lower() for h in header]
        required = ("temperature", *GYRO_COLUMNS)
        for col in required:
            if col not in names:
                raise InputError(f"{p}:1: missing column '{col}' (header has: {', '.join(names)})")
        has_accel = any(c in names for c in ACCEL_COLUMNS)
        if has_accel:
            for col in ACCEL_COLUMNS:
                if col not in names:
                    raise InputError(f"{p}:1: column '{col}' missing (accel needs ax, ay, az)")
        wanted = list(required) + (list(ACCEL_COLUMNS) if has_accel else [])
        index = {c: names.index(c) for c in wanted}
        rows: list[list[float]] = []
        try:
            for row in reader:
                line = reader.line_num
                if not row or all(not cell.strip() for cell in row):
                    continue
                values = []
                for col in wanted:
                    i = index[col]
                    if i >= len(row):
                        raise InputError(f"{p}:{line}: column '{col}' is missing in this row")
                    cell = row[i].strip()
                    try:
                        v = float(cell)
                    except ValueError:
                        raise InputError(
                            f"{p}:{line}: column '{col}': not a number: {cell!r}"
                        ) from None
                    if not math.isfinite(v):
                        raise InputError(f"{p}:{line}: column '{col}': not finite: {cell!r}")
                    values.append(v)
                rows.append(values)
        except csv.Error as exc:
            raise InputError(f"{p}:{reader.line_num}: {exc}") from None
    if not rows:
        raise InputError(f"{p}:2: no data rows after the header")
    arr = np.asarray(rows, dtype=np.float64)
    return PointTable(
        path=str(p),
        temperature=arr[:, 0],
        gyro=arr[:, 1:4],
        accel=arr[:, 4:7] if has_accel else None,
    )
