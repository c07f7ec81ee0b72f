"""Part 10: the board firmware in C on Cortex-M4: code size, RAM, instructions.

Runs ``firmware/tools/figures.py`` (it builds the mps2-an386 images with the
project's CMake, reads ``arm-none-eabi-size`` of every core object and runs the
bench image in ``qemu-system-arm -M mps2-an386 -icount shift=0``, where one
guest instruction is one nanosecond of virtual time: instructions = SysTick
ticks x 40, checked on a calibration loop of 400,000 instructions). The counts
are exact: they do not depend on this machine's load. Needs cmake,
gcc-arm-none-eabi, libnewlib-arm-none-eabi and qemu-system-arm (.ci/run
installs them).

    python -m bench --only firmware
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time

from .common import ROOT, Figure, PartResult, main_part

ANCHORS = (
    "Against the anchors: PX4's onboard thermal calibration keeps more than 60 floats per "
    "sensor, ArduPilot's a 4×4 double matrix plus vectors; this state is 35 doubles per "
    "sensor (560 B for gyro + accel). The M4F's FPU is single precision only, so the f64 "
    "update costs the same with or without it; f32 is far cheaper on the FPU but misses "
    "SPEC §11's slope requirement, so the record stays f64."
)

STACK = (
    "The stack figure is the deepest chain of GCC's own call graph (`-fstack-usage "
    "-fcallgraph-info=su`, indirect calls through the board's tables, libgcc frames from "
    "their prologues) plus the deepest interrupt and its exception frame; the table below it "
    "gives the deepest chain under each entry point a port calls (init with the numerics "
    "self-test, a request, the poll with a field write-back or a reboot in place), to which a "
    "port adds its own frames. No chain holds an estimator state and the fit's working set on "
    "the stack together: the fit solves in the caller's `imucal_fit_t`, `run_record` decodes "
    "into the board's `fit_state`, the self-test fits its compiled-in state "
    "(firmware/README.md, Memory)."
)


def _cell(md: str, row: str, col: int = 1) -> float:
    m = re.search(r"^\| " + re.escape(row) + r" \|(.*)$", md, re.M)
    if m is None:
        return float("nan")
    cells = [c.strip().strip("*").replace(",", "") for c in m.group(1).split("|")]
    return float(cells[col - 1])


def figures_of(md: str) -> list[Figure]:
    """The judged figures out of figures.py's Markdown (the first table of each kind is the
    soft-float build, the one the goals are about)."""
    ram = md[md.find("RAM (bytes, sizeof"):]
    return [
        Figure("firmware.core_text_bytes", _cell(md, "**core total**"), "B", 24 * 1024,
               higher_is_better=False, note="framing, UDS, NVM, estimator, field, HMAC at -Os"),
        Figure("firmware.image_text_bytes", _cell(md, "whole image (core + port + libgcc/libc, --gc-sections)"),
               "B", 24 * 1024, higher_is_better=False),
        Figure("firmware.stack_worst_bytes",
               _cell(md, "**worst case** (main chain + interrupt + exception frame)"), "B", 1024,
               higher_is_better=False, note="deepest call chain, firmware/tools/stack.py"),
        Figure("firmware.state_bytes", _cell(ram, "state_2_sensors"), "B", 560, higher_is_better=False),
        Figure("firmware.update_f64_instructions", _cell(md, "update_f64"), "instructions", 3000,
               higher_is_better=False),
        Figure("firmware.update_f64_decay_instructions", _cell(md, "update_f64_decay"), "instructions"),
        Figure("firmware.fit_weighted_instructions", _cell(md, "fit_weighted"), "instructions"),
        Figure("firmware.board_ram_bytes", _cell(ram, "board"), "B", note="sizeof the board object"),
    ]


def run(quick: bool = False) -> PartResult:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-fw-") as build:
        proc = subprocess.run([sys.executable, str(ROOT / "firmware" / "tools" / "figures.py"),
                               "--build", build], capture_output=True, text=True, timeout=1800,
                              check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"firmware/tools/figures.py failed: {proc.stdout[-2000:]}{proc.stderr[-2000:]}")
    md = proc.stdout.replace("## ", "### ")
    figs = figures_of(md)
    return PartResult(part="firmware", title="10. Board firmware on Cortex-M4",
                      command="python -m bench --only firmware", figures=figs,
                      markdown=ANCHORS + "\n\n" + STACK + "\n\n" + md, data={"markdown": proc.stdout},
                      elapsed_s=time.perf_counter() - t0, quick=quick)


if __name__ == "__main__":
    main_part(run)
