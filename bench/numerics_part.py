"""Part 4: the stored-state error study (SPEC §11), run through ``bench.numerics`` and kept current.

``bench/numerics.py`` is the study itself (and ``python -m bench.numerics
--markdown`` prints the SPEC §11 table); this wrapper turns its result into
the runner's figures: per layout, the worst relative slope error from the
stored state in the factory and the field scenarios, against SPEC §11's
1e-4.
"""

from __future__ import annotations

import time

import numpy as np

from . import numerics
from .common import Figure, PartResult, table


def run(quick: bool = False) -> PartResult:
    t0 = time.perf_counter()
    seeds = 4 if quick else 8
    field_steps = 8000 if quick else 28000
    res, info = numerics.study(seeds, field_steps)
    figs: list[Figure] = []
    for name, sc in res.items():
        worst = max(float(np.max(sc["factory"])), float(np.max(sc["field"])))
        chosen = name == "f64_centred"  # layout 1 (SPEC §7, §11); the others are the rejected alternatives
        figs.append(Figure(f"numerics.{name}.worst_rel_slope_error", worst, "",
                           numerics.TARGET if chosen else None, higher_is_better=False,
                           note="layout 1: max over seeds, factory and field" if chosen
                           else "alternative, judged against 1e-4 in the table below"))
    rows = ["| layout | factory median | factory max | field median | field max | max / 1e-4 | meets |",
            "|---|---|---|---|---|---|---|"]
    for name, sc in res.items():
        worst = max(float(np.max(sc["factory"])), float(np.max(sc["field"])))
        rows.append(f"| `{name}` | {numerics.fmt(float(np.median(sc['factory'])))} | "
                    f"{numerics.fmt(float(np.max(sc['factory'])))} | {numerics.fmt(float(np.median(sc['field'])))} | "
                    f"{numerics.fmt(float(np.max(sc['field'])))} | {numerics.fmt(worst / numerics.TARGET)} | "
                    f"{'yes' if worst <= numerics.TARGET else '**no**'} |")
    acc = min(i["field_accepted_min"] for i in info.values())
    dec = min(i["field_decays_min"] for i in info.values())
    md = (
        f"{seeds} seeds, field life {field_steps:,} candidate windows per board (>= {acc:,} accepted points, "
        f">= {dec} decays of the high piece); master seed 20240611. Layout 1 (SPEC §11) is `f64_centred`.\n\n"
        + table(figs) + "\n" + "\n".join(rows) + "\n"
        + ("\nQuick run: fewer seeds and a shorter field life than SPEC §11's table; the full run matches it.\n"
           if quick else "\nSame study, seeds and sizes as SPEC §11's table (`python -m bench.numerics --markdown`).\n")
    )
    return PartResult(part="numerics", title="4. Numerics of the stored state",
                      command="python -m bench --only numerics" + (" --quick" if quick else ""),
                      figures=figs, markdown=md,
                      data={n: {k: v.tolist() for k, v in sc.items()} for n, sc in res.items()},
                      elapsed_s=time.perf_counter() - t0, quick=quick)
