"""What every benchmark part shares: figures, repeated timing, the machine, the output.

A *figure* is one number with its unit, the target it is judged against and
the direction of that judgement; the runner prints one line per figure

    name  value unit  target  ratio  ok|MISS

where ``ratio = value / target`` (for a "lower is better" target, ratio <= 1
is good). Timings are medians of repeated runs because the machine is shared;
each part also reports a baseline measured in the same process, so a busy
neighbour moves value and baseline together and their ratio stays put.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
#: The real recording, vendored with its licence (data/recorded/SOURCE.md).
RECORDING = ROOT / "data" / "recorded" / "imu_raw_data.csv"


@dataclass
class Figure:
    """One reported number. ``target`` None: reported for information, not judged."""

    name: str
    value: float
    unit: str
    target: float | None = None
    higher_is_better: bool = True
    note: str = ""

    @property
    def ratio(self) -> float | None:
        if self.target is None or self.target == 0 or not math.isfinite(self.value):
            return None
        return self.value / self.target

    @property
    def ok(self) -> bool | None:
        if self.target is None:
            return None
        if not math.isfinite(self.value):
            return False
        return self.value >= self.target if self.higher_is_better else self.value <= self.target

    def line(self) -> str:
        tgt = "-" if self.target is None else f"{'>=' if self.higher_is_better else '<='}{fmt(self.target)}"
        ratio = "-" if self.ratio is None else f"{self.ratio:.3g}"
        verdict = "" if self.ok is None else ("ok" if self.ok else "MISS")
        return f"{self.name}  {fmt(self.value)} {self.unit}  target {tgt}  ratio {ratio}  {verdict}".rstrip()

    def row(self) -> str:
        """One Markdown table row: figure | value | target | ratio | verdict."""
        tgt = "—" if self.target is None else f"{'≥' if self.higher_is_better else '≤'} {fmt(self.target)}"
        ratio = "—" if self.ratio is None else f"{self.ratio:.3g}"
        verdict = "" if self.ok is None else ("ok" if self.ok else "**miss**")
        return f"| `{self.name}` | {fmt(self.value)} {self.unit} | {tgt} | {ratio} | {verdict} |"


@dataclass
class PartResult:
    """What one part hands the runner: its figures, its Markdown section, raw data."""

    part: str
    title: str
    command: str
    figures: list[Figure]
    markdown: str
    data: dict[str, Any] = field(default_factory=dict)
    elapsed_s: float = 0.0
    quick: bool = False
    machine: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["figures"] = [asdict(f) for f in self.figures]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> PartResult:
        figs = [Figure(**f) for f in d.pop("figures")]
        return cls(figures=figs, **d)


def fmt(v: float) -> str:
    """Compact, readable number: 3-4 significant digits, thousands separated."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return str(v)
    if not math.isfinite(v):
        return "inf" if v > 0 else ("-inf" if v < 0 else "nan")
    a = abs(v)
    if a == 0:
        return "0"
    if float(v).is_integer() and a < 1e7:
        return f"{int(v):,}"
    if a >= 1e7 or a < 1e-3:
        return f"{v:.3e}"
    if a >= 1000:
        return f"{v:,.0f}"
    if a >= 100:
        return f"{v:.1f}"
    if a >= 10:
        return f"{v:.2f}"
    return f"{v:.3g}" if a >= 1 else f"{v:.4f}".rstrip("0").rstrip(".")


def median(xs: Sequence[float]) -> float:
    return float(statistics.median(xs))


def repeat(fn: Callable[[], Any], n: int) -> list[Any]:
    """Run ``fn`` n times, return its results (each call times itself)."""
    return [fn() for _ in range(n)]


class CpuTimer:
    """Thread CPU time and wall time of a block: ``with CpuTimer() as t: ...; t.cpu, t.wall``."""

    def __enter__(self) -> CpuTimer:
        self._w = time.perf_counter()
        self._c = time.thread_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.cpu = time.thread_time() - self._c
        self.wall = time.perf_counter() - self._w


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict[str, Any]:
    """The machine and the moment, as BENCHMARKS.md states them."""
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    return {
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "nproc": os.cpu_count(),
        "cpu": cpu_model(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": f"{platform.system()} {platform.release()} {platform.machine()}",
        "loadavg": [round(x, 2) for x in load],
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", ""),
    }


def machine_line(m: dict[str, Any]) -> str:
    return (
        f"{m['date']}; nproc {m['nproc']}, {m['cpu']}; Python {m['python']}, numpy {m['numpy']}; "
        f"{m['platform']}; load average at start {m['loadavg'][0]}"
        + (f"; OPENBLAS_CORETYPE={m['openblas_coretype']}" if m.get("openblas_coretype") else "")
    )


def table(figures: Sequence[Figure]) -> str:
    head = "| figure | value | target | ratio | |\n|---|---|---|---|---|\n"
    return head + "\n".join(f.row() for f in figures) + "\n"


def peak_rss_mib() -> float:
    """Peak resident set of this process so far, MiB (Linux: ru_maxrss is in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main_part(run: Callable[[bool], PartResult]) -> None:
    """``python -m bench.PART [--quick]``: run one part alone and print its figures and markdown."""
    import sys

    r = run("--quick" in sys.argv)
    for f in r.figures:
        print(f.line())
    print(r.markdown)
