"""The PNG of a lot's screening: every metric's distribution, outliers marked in red and named.

Like the station's other plots (station/outputs/plots.py): matplotlib's Agg
backend with a ``Figure`` object (headless, thread-safe, nothing kept between
calls) rendered to a temporary file and renamed, so a half-written PNG never
sits where a report points.

One panel per metric group (``gyro.slope``, ``accel.residual``, a later
``hysteresis.gyro``), one column of dots per metric in it (``low.x`` ...), each
column scaled to its own median and MAD (the modified z-score itself), so axes
of different size share a panel and the threshold is one pair of dashed lines.
"""

from __future__ import annotations

import math
import os
import random
from pathlib import Path
from typing import IO

import matplotlib

matplotlib.use("Agg")

from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from station.factory.spc import Distribution, LotScreening  # noqa: E402
from station.outputs.exports import atomic_write  # noqa: E402

__all__ = ["screening_plot"]


def screening_plot(s: LotScreening, path: str | os.PathLike[str], dpi: int = 80) -> Path:
    groups: dict[str, list[Distribution]] = {}
    for d in s.distributions:
        groups.setdefault(d.group, []).append(d)
    n = max(1, len(groups))
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(7 * cols, 2.8 * rows + 0.6), dpi=dpi)
    colour = "tab:red" if s.outliers else "black"
    fig.suptitle(s.headline(), fontsize=10, color=colour)
    rng = random.Random(0)
    if not groups:
        ax = fig.add_subplot(1, 1, 1)
        ax.text(0.5, 0.5, "no fitted boards", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    for k, (group, dists) in enumerate(sorted(groups.items())):
        ax = fig.add_subplot(rows, cols, k + 1)
        for i, d in enumerate(dists):
            for value, z, member in zip(d.values, d.z, d.members, strict=True):
                x = i + rng.uniform(-0.18, 0.18)
                out = not s.too_few and abs(z) > s.threshold
                shown = max(-3 * s.threshold, min(3 * s.threshold, z))
                ax.plot(x, shown, "o", ms=4 if out else 2.5, color="tab:red" if out else "0.45",
                        alpha=1.0 if out else 0.6, zorder=3 if out else 2)
                if out:
                    ax.annotate(f"{member.serial or member.uid} {value:.3g}", (x, shown), fontsize=6,
                                color="tab:red", xytext=(3, 2), textcoords="offset points")
            ax.plot([i - 0.3, i + 0.3], [0, 0], "-", color="black", lw=1.2)
        for t in (s.threshold, -s.threshold):
            ax.axhline(t, color="tab:red", ls="--", lw=0.8)
        ax.set_xticks(range(len(dists)))
        ax.set_xticklabels([d.label for d in dists], fontsize=7, rotation=30)
        ax.set_title(f"{group}  (median {', '.join(f'{d.median:.3g}' for d in dists[:3])}"
                     f"{' ...' if len(dists) > 3 else ''})", fontsize=8)
        ax.set_ylabel("modified z", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.1, top=1 - 0.6 / (2.8 * rows + 0.6), hspace=0.7,
                        wspace=0.18)

    def write(f: IO[bytes]) -> None:
        FigureCanvasAgg(fig)
        fig.savefig(f, format="png", dpi=dpi, metadata={"Software": "imu-cal-station"})

    return atomic_write(path, write, what="plot")
