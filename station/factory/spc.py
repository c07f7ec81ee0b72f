"""Lot screening: the population of a lot's fits, and its robust outliers.

Why median and MAD (the modified z-score of Iglewicz and Hoaglin,
z = 0.6745 (x - median) / MAD): a lot's boards should scatter around one value,
and the boards worth a look are the few that do not. A mean and a standard
deviation are pulled by exactly those boards (one wild board hides itself and
flags its neighbours); the median and the median absolute deviation are not.
When more than half the lot shares one value (MAD = 0) the mean absolute
deviation stands in (z = (x - median) / (1.253314 MeanAD)), and when every
board agrees, nobody is an outlier.

Metrics are generic: a *family* turns one board's result into named figures
(``gyro.slope.low.x``), and the screening never knows what a figure means. The
built-in families are slope, intercept, residual and jump; `register_metric`
adds one, and a name that is no family is read from the result's field of that
name (any numbers in it, flattened: a ``hysteresis`` field holding
``{"gyro": {"x": ...}}`` screens as ``hysteresis.gyro.x``), so figures added to
the result later slot in by name, from the configuration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from station.errors import ConfigError
from station.model import AXES, PIECES, BoardResult, RunResult

__all__ = [
    "METRICS",
    "Distribution",
    "LotScreening",
    "Outlier",
    "modified_z",
    "register_metric",
    "screen_lot",
    "screen_runs",
]

MetricFamily = Callable[[BoardResult], Mapping[str, float | None]]


def _slope(b: BoardResult) -> dict[str, float | None]:
    return {f"{name}.slope.{piece}.{axis}": _at(getattr(s, piece).slope, i)
            for name, s in b.sensors.items() for piece in PIECES for i, axis in enumerate(AXES)}


def _intercept(b: BoardResult) -> dict[str, float | None]:
    return {f"{name}.intercept.{piece}.{axis}": _at(getattr(s, piece).intercept, i)
            for name, s in b.sensors.items() for piece in PIECES for i, axis in enumerate(AXES)}


def _residual(b: BoardResult) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for name, s in b.sensors.items():
        out[f"{name}.residual.rms"] = s.residual_rms
        out[f"{name}.residual.max"] = s.residual_max
    return out


def _jump(b: BoardResult) -> dict[str, float | None]:
    return {f"{name}.jump.{axis}": _at(s.jump, i)
            for name, s in b.sensors.items() for i, axis in enumerate(AXES)}


def _at(values: Sequence[float] | None, i: int) -> float | None:
    if values is None or i >= len(values):
        return None
    return values[i]


def _hysteresis(b: BoardResult) -> dict[str, float | None]:
    """The gap between heating and cooling curves per sensor and axis (the chamber's
    two-way sweep, station/run/hysteresis.py); a board measured one way only has none."""
    return {f"hysteresis.{c.sensor}.{c.axis}": c.value
            for c in b.checks if c.name == "hysteresis" and c.axis}


METRICS: dict[str, MetricFamily] = {
    "slope": _slope,
    "intercept": _intercept,
    "residual": _residual,
    "jump": _jump,
    "hysteresis": _hysteresis,
}
"""Metric families by name; `register_metric` adds to it."""


def register_metric(name: str, family: MetricFamily) -> None:
    """Add a family of per-board figures (names are dotted; the first two parts group a plot panel)."""
    METRICS[name] = family


def _numbers(value: Any, prefix: str) -> Iterator[tuple[str, float]]:
    if isinstance(value, bool):
        return
    if isinstance(value, int | float):
        yield prefix, float(value)
    elif isinstance(value, Mapping):
        for k, v in value.items():
            yield from _numbers(v, f"{prefix}.{k}")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            yield from _numbers(v, f"{prefix}.{AXES[i] if len(value) == 3 else i}")


def _field_family(name: str) -> MetricFamily:
    def family(b: BoardResult) -> dict[str, float | None]:
        return dict(_numbers(getattr(b, name, None), name))

    return family


def families(names: Iterable[str]) -> list[MetricFamily]:
    """The families for configured names; a name neither registered nor a result field is refused."""
    out = []
    fields = set(BoardResult.__dataclass_fields__)
    for n in names:
        if n in METRICS:
            out.append(METRICS[n])
        elif n in fields:
            out.append(_field_family(n))
        else:
            known = ", ".join(sorted(set(METRICS) | {"<a result field>"}))
            raise ConfigError(f"screening.metrics: unknown metric {n!r} (known: {known})")
    return out


# --------------------------------------------------------------------------- statistics


def modified_z(values: Sequence[float]) -> tuple[float, float, list[float]]:
    """(median, MAD, z of each value); z is 0 for everyone when the values all agree."""
    xs = sorted(values)
    n = len(xs)
    if n == 0:
        return math.nan, math.nan, []
    med = _median(xs)
    mad = _median(sorted(abs(x - med) for x in xs))
    if mad > 0:
        return med, mad, [0.6745 * (x - med) / mad for x in values]
    mean_ad = sum(abs(x - med) for x in xs) / n
    if mean_ad > 0:
        return med, mad, [(x - med) / (1.253314 * mean_ad) for x in values]
    return med, mad, [0.0 for _ in values]


def _median(xs: Sequence[float]) -> float:
    n = len(xs)
    mid = n // 2
    return xs[mid] if n % 2 else 0.5 * (xs[mid - 1] + xs[mid])


@dataclass(frozen=True)
class Member:
    """One board of the population, with where it was calibrated."""

    serial: str
    uid: str
    run_id: str
    station_id: str
    board: int
    outcome: str


@dataclass(frozen=True)
class Outlier:
    member: Member
    metric: str
    value: float
    median: float
    z: float


@dataclass(frozen=True)
class Distribution:
    metric: str
    values: tuple[float, ...]
    members: tuple[Member, ...]
    median: float
    mad: float
    z: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def group(self) -> str:
        """The plot panel: the first two parts of the name (``gyro.slope``)."""
        return ".".join(self.metric.split(".")[:2])

    @property
    def label(self) -> str:
        rest = self.metric.split(".")[2:]
        return ".".join(rest) or self.metric


@dataclass(frozen=True)
class LotScreening:
    lot: str
    threshold: float
    members: tuple[Member, ...]
    distributions: tuple[Distribution, ...]
    outliers: tuple[Outlier, ...]
    too_few: bool = False
    stations: tuple[str, ...] = field(default_factory=tuple)

    def outlier_boards(self) -> list[Member]:
        seen: dict[str, Member] = {}
        for o in self.outliers:
            seen.setdefault(o.member.uid or o.member.serial, o.member)
        return list(seen.values())

    def headline(self) -> str:
        """One line a quality engineer reads at a glance."""
        n = len(self.members)
        where = f"{n} board(s) from {len(self.stations)} station(s)"
        if n == 0:
            return f"lot {self.lot}: no fitted boards recorded"
        if self.too_few:
            return f"lot {self.lot}: {where}: too few to call outliers"
        boards = self.outlier_boards()
        if not boards:
            return f"lot {self.lot}: {where}: no outliers (|z| <= {self.threshold:g})"
        names = ", ".join(m.serial or m.uid for m in boards[:8]) + (" ..." if len(boards) > 8 else "")
        return (f"lot {self.lot}: {where}: OUTLIERS: {len(boards)} board(s), {len(self.outliers)} figure(s)"
                f" beyond |z| {self.threshold:g}: {names}")


def screen_lot(boards: Sequence[tuple[Member, BoardResult]], lot: str, *, threshold: float = 3.5,
               min_boards: int = 5, metrics: Iterable[str] = ("slope", "intercept", "residual", "jump", "hysteresis"),
               ) -> LotScreening:
    """Distributions of every metric over the population, and the boards beyond the threshold."""
    fams = families(metrics)
    table: dict[str, list[tuple[Member, float]]] = {}
    for member, b in boards:
        for fam in fams:
            for name, v in fam(b).items():
                if v is not None and math.isfinite(v):
                    table.setdefault(name, []).append((member, float(v)))
    too_few = len(boards) < min_boards
    dists, outliers = [], []
    for name in sorted(table):
        pairs = table[name]
        values = [v for _, v in pairs]
        med, mad, z = modified_z(values)
        dists.append(Distribution(name, tuple(values), tuple(m for m, _ in pairs), med, mad, tuple(z)))
        if too_few:
            continue
        for (m, v), zi in zip(pairs, z, strict=True):
            if abs(zi) > threshold:
                outliers.append(Outlier(m, name, v, med, zi))
    outliers.sort(key=lambda o: (-abs(o.z), o.member.serial, o.metric))
    return LotScreening(lot=lot, threshold=threshold, members=tuple(m for m, _ in boards),
                        distributions=tuple(dists), outliers=tuple(outliers), too_few=too_few,
                        stations=tuple(sorted({m.station_id for m, _ in boards})))


def population(runs: Sequence[RunResult]) -> list[tuple[Member, BoardResult]]:
    """Every fitted board of the runs, once: a board calibrated again counts with its latest fit."""
    latest: dict[str, tuple[str, Member, BoardResult]] = {}
    for run in runs:
        for b in run.boards:
            if not b.sensors:
                continue
            key = (b.uid or "").lower() or f"{run.info.station_id}/{run.info.run_id}/{b.board}"
            m = Member(serial=b.serial or "", uid=b.uid or "", run_id=run.info.run_id,
                       station_id=run.info.station_id, board=b.board, outcome=b.outcome.value)
            when = run.info.started
            if key not in latest or latest[key][0] <= when:
                latest[key] = (when, m, b)
    return [(m, b) for _, m, b in sorted(latest.values(), key=lambda t: (t[1].serial, t[1].uid))]


def screen_runs(runs: Sequence[RunResult], lot: str, *, threshold: float = 3.5, min_boards: int = 5,
                metrics: Iterable[str] = ("slope", "intercept", "residual", "jump", "hysteresis")) -> LotScreening:
    return screen_lot(population([r for r in runs if r.info.lot == lot]), lot, threshold=threshold,
                      min_boards=min_boards, metrics=metrics)


def screening_json(s: LotScreening) -> dict[str, Any]:
    """Strict-JSON-ready document of a screening (the report's --format json)."""
    from station.store.codec import strict

    def member(m: Member) -> dict[str, Any]:
        return {"serial": m.serial, "uid": m.uid, "run_id": m.run_id, "station_id": m.station_id,
                "board": m.board, "outcome": m.outcome}

    return strict({
        "lot": s.lot, "headline": s.headline(), "threshold": s.threshold, "boards": len(s.members),
        "stations": list(s.stations), "too_few": s.too_few,
        "distributions": [{"metric": d.metric, "n": d.n, "median": d.median, "mad": d.mad,
                           "min": min(d.values), "max": max(d.values),
                           "outliers": sum(1 for z in d.z if abs(z) > s.threshold) if not s.too_few else 0}
                          for d in s.distributions],
        "outliers": [{**member(o.member), "metric": o.metric, "value": o.value, "median": o.median,
                      "z": o.z} for o in s.outliers],
    })


def screening_csv_rows(s: LotScreening) -> list[dict[str, str]]:
    """One row per outlier figure (the report's --format csv)."""
    return [{"lot": s.lot, "serial": o.member.serial, "uid": o.member.uid, "station_id": o.member.station_id,
             "run_id": o.member.run_id, "board": str(o.member.board), "metric": o.metric,
             "value": repr(o.value), "median": repr(o.median), "z": f"{o.z:.3f}"} for o in s.outliers]


SCREENING_CSV_COLUMNS = ("lot", "serial", "uid", "station_id", "run_id", "board", "metric", "value",
                         "median", "z")


def format_screening(s: LotScreening, limit: int = 40) -> str:
    """The headline, the outliers with their figures, then the distributions (a table)."""
    lines = [s.headline(), ""]
    if s.outliers:
        lines.append(f"{'serial':<14} {'station':<12} {'metric':<26} {'value':>13} {'median':>13} {'z':>8}")
        for o in s.outliers[:limit]:
            lines.append(f"{o.member.serial or o.member.uid:<14} {o.member.station_id:<12} {o.metric:<26}"
                         f" {o.value:>13.6g} {o.median:>13.6g} {o.z:>+8.2f}")
        if len(s.outliers) > limit:
            lines.append(f"... and {len(s.outliers) - limit} more (--format json lists them all)")
        lines.append("")
    lines.append(f"{'metric':<26} {'n':>4} {'median':>13} {'MAD':>11} {'min':>13} {'max':>13} {'out':>4}")
    for d in s.distributions:
        out = 0 if s.too_few else sum(1 for z in d.z if abs(z) > s.threshold)
        lines.append(f"{d.metric:<26} {d.n:>4} {d.median:>13.6g} {d.mad:>11.4g} {min(d.values):>13.6g}"
                     f" {max(d.values):>13.6g} {out:>4}")
    return "\n".join(lines) + "\n"


def screen_local_lot(db: str | Path, lot: str, config_toml: str = "") -> LotScreening | None:
    """The lot as this station's own database knows it (the TUI's batch summary); None: no lot or db.

    The threshold and metrics are the ones the run recorded in its configuration.
    """
    from station.config import ScreeningSection, loads_config
    from station.store import RecordStore
    from station.store.query import RunQuery

    path = Path(db)
    if not lot or not path.is_file():
        return None
    cfg = ScreeningSection()
    if config_toml:
        try:
            cfg = loads_config(config_toml, "the run's configuration").screening
        except ConfigError:
            pass
    with RecordStore(path, readonly=True) as store:
        runs = store.find_runs(RunQuery(lot=lot))
    return screen_runs(runs, lot, threshold=cfg.outlier_z, min_boards=cfg.min_boards, metrics=cfg.metrics)
