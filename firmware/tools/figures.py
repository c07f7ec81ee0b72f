"""Measure the firmware's figures on Cortex-M4: code size by module, RAM, instructions.

    python3 firmware/tools/figures.py [--build firmware/build]

Builds the mps2-an386 and netduinoplus2 images with the project's CMake, reads
code size from arm-none-eabi-size (the core's objects at -Os, and every linked
image) and the UART image's link map (its text by origin: core objects after
--gc-sections, port, libgcc, libc), the worst-case stack (stack.py), and
runs the bench images (bench.c) in `qemu-system-arm -M mps2-an386 -icount
shift=0`, where one guest instruction is one nanosecond of virtual time and
SysTick counts the 25 MHz SYSCLK in virtual time: instructions = ticks x 40
(the bench checks this factor on a loop of known length). Prints Markdown.
Needs cmake, gcc-arm-none-eabi, libnewlib-arm-none-eabi, qemu-system-arm.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from pathlib import Path

from stack import StackError, measure  # firmware/tools/stack.py

ROOT = Path(__file__).resolve().parents[1]
MODULES = ["crc", "framing", "sha256", "hmac", "fmath", "nvm", "estimator", "field", "uds", "board",
           "board_dids", "board_mem", "board_stream", "board_field", "selftest", "isotp", "can"]
INSNS_PER_TICK = 40  # 1 ns per instruction (-icount shift=0), SysTick at 25 MHz


def run(cmd: list[str], timeout: float = 600.0) -> str:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{proc.stdout}{proc.stderr}")
    return proc.stdout


def sizes(build: Path) -> list[tuple[str, int, int, int]]:
    objdir = build / "mps2-an386" / "CMakeFiles" / "imucal_core_m4.dir"
    out = []
    for m in MODULES:
        obj = next(objdir.rglob(f"{m}.c.obj"))
        line = run(["arm-none-eabi-size", str(obj)]).splitlines()[1].split()
        out.append((m, int(line[0]), int(line[1]), int(line[2])))
    return out


def image_size(elf: Path) -> tuple[int, int, int]:
    line = run(["arm-none-eabi-size", str(elf)]).splitlines()[1].split()
    return int(line[0]), int(line[1]), int(line[2])


TEXT_SECTIONS = (".vectors", ".text", ".ARM.exidx")  # what arm-none-eabi-size counts as text here
_OUT_SECTION = re.compile(r"^(\.\S+)(?:\s+0x[0-9a-f]+\s+0x[0-9a-f]+)?")
_INPUT = re.compile(r"^ (\S+)?\s+0x[0-9a-f]+\s+0x([0-9a-f]+)(?:\s+(\S+))?\s*$")


def text_by_origin(map_file: Path) -> dict[str, int]:
    """The image's text bytes by where they come from, from its link map: ``core:<module>``
    (libimucal_core_*.a, after --gc-sections), ``port:<file>``, ``libgcc:<member>``,
    ``libc:<member>`` and ``fill`` (alignment between input sections)."""
    text = map_file.read_text().split("Linker script and memory map", 1)[1]
    out: dict[str, int] = {}
    current = ""
    pending = False  # an input section's name stood alone on the previous line
    for line in text.splitlines():
        m = _OUT_SECTION.match(line)
        if m:
            current = m.group(1)
            continue
        if current not in TEXT_SECTIONS:
            continue
        m = _INPUT.match(line)
        if m is None:
            pending = bool(re.match(r"^ \S+\s*$", line))
            continue
        if m.group(1) is None and not pending and m.group(3) is not None:
            continue  # a symbol line inside a section: "  0xaddr   name"
        pending = False
        size, origin = int(m.group(2), 16), m.group(3) or ""
        if (m.group(1) or "").startswith("*fill*") or not origin:
            key = "fill"
        elif (lib := re.search(r"libimucal_core\w*\.a\((\w+)\.c\.obj\)", origin)):
            key = "core:" + lib.group(1)
        elif (lib := re.search(r"(libgcc|libc)(?:_nano)?\.a\((?:lib_a-)?([\w.]+?)(?:\.o)?\)", origin)):
            key = f"{lib.group(1)}:{lib.group(2)}"
        else:
            key = "port:" + Path(origin).name.removesuffix(".obj")
        if size:
            out[key] = out.get(key, 0) + size
    return out


def group(parts: dict[str, int], name: str) -> dict[str, int]:
    """The entries of text_by_origin under one origin, by member."""
    return {k.split(":", 1)[1]: v for k, v in parts.items() if k.startswith(name + ":")}


def listing(members: dict[str, int]) -> str:
    return ", ".join(f"{n} {v}" for n, v in sorted(members.items(), key=lambda x: -x[1]))


IMAGES = (("mps2-an386/imucal_mps2.elf", "UART image, mps2-an386 (QEMU)"),
          ("netduinoplus2/imucal_netduino.elf", "netduinoplus2 QEMU image (RAM flash)"),
          ("netduinoplus2/imucal_netduino_f4flash.elf", "netduinoplus2 silicon image (F4 flash driver)"))


def noinit_size(elf: Path) -> int:
    """Bytes of the .noinit section (arm-none-eabi-size counts them in bss), 0 without one."""
    for line in run(["arm-none-eabi-size", "-A", str(elf)]).splitlines():
        parts = line.split()
        if parts and parts[0] == ".noinit":
            return int(parts[1])
    return 0


def print_images(build: Path, objects: list[tuple[str, int, int, int]]) -> None:
    """Every image's text/data/bss, and where the UART image's text comes from."""
    print("## Images, Cortex-M4 (arm-none-eabi-size; bss includes .noinit)\n")
    print("| image | text | data | bss | of bss: .noinit |\n|---|---|---|---|---|")
    for rel, title in IMAGES:
        t, d, b = image_size(build / rel)
        print(f"| {title} (`{Path(rel).name}`) | {t} | {d} | {b} | {noinit_size(build / rel)} |")
    elf = build / IMAGES[0][0]
    parts = text_by_origin(elf.with_suffix(".map"))
    total = image_size(elf)[0]
    core, port, libgcc, libc = (group(parts, g) for g in ("core", "port", "libgcc", "libc"))
    obj = {m: t for m, t, _, _ in objects}
    linked_obj = sum(obj.get(m, 0) for m in core)
    print("\n## UART image text against the core (link map of imucal_mps2.elf)\n")
    print("| part | text |\n|---|---|")
    print(f"| core objects linked ({len(core)}), after --gc-sections | {sum(core.values())} |")
    print(f"| … the same objects unlinked (their text in the core total) | {linked_obj} |")
    absent = [m for m in MODULES if m not in core]
    print(f"| core modules not linked ({', '.join(absent) or 'none'}): object text | "
          f"{sum(obj.get(m, 0) for m in absent)} |")
    print(f"| port ({listing(port)}) | {sum(port.values())} |")
    print(f"| libgcc: soft double and 64-bit division ({listing(libgcc)}) | {sum(libgcc.values())} |")
    print(f"| libc ({listing(libc)}) | {sum(libc.values())} |")
    print(f"| alignment fill | {parts.get('fill', 0)} |")
    print(f"| **sum** (arm-none-eabi-size text: {total}) | **{sum(parts.values())}** |\n")
    print("| core module | object text | linked text |\n|---|---|---|")
    for m in MODULES:
        if m in core:
            print(f"| {m} | {obj.get(m, 0)} | {core[m]} |")
    extra = sorted(set(core) - set(MODULES))
    for m in extra:
        print(f"| {m} (not in the core total) | | {core[m]} |")
    print()


# imucal_board_t's parts: their sizeof on the target, each from an array of that size that
# arm-none-eabi-gcc lays out and arm-none-eabi-nm measures (bench.c reports the whole board).
BOARD_PARTS = (
    ("receive buffer and state (rx)", "sizeof(B->rx)"),
    ("response buffer, type byte + one response (tx; also scratch)", "sizeof(B->tx)"),
    ("staged record (stage)", "sizeof(B->stage)"),
    ("v1.1 staging buffer (buffer)", "sizeof(B->buffer)"),
    ("active calibration (comp)", "sizeof(B->comp)"),
    ("field loop: live gyro state and one window (field)", "sizeof(B->field)"),
    ("pushed-reading FIFO (push_r, push_t)", "sizeof(B->push_r) + sizeof(B->push_t)"),
    ("fit scratch of run_record (fit_state)", "sizeof(B->fit_state)"),
    ("identity (identity)", "sizeof(B->identity)"),
    ("UDS server and its config (uds, uds_cfg)", "sizeof(B->uds) + sizeof(B->uds_cfg)"),
    ("**imucal_board_t**", "sizeof(imucal_board_t)"),
)
# What a port allocates besides the board (can.h's link for a CAN port, the retained block).
PORT_OBJECTS = (
    ("imucal_can_link_t (a CAN port's link: ISO-TP receive and send buffers, state)",
     "sizeof(imucal_can_link_t)"),
    ("imucal_retained_t (RAM that survives a reset, .noinit)", "sizeof(imucal_retained_t)"),
)


def board_parts(build: Path, table: tuple[tuple[str, str], ...] = BOARD_PARTS) -> list[tuple[str, int]]:
    """sizeof of each entry of table, compiled for the M4 as the core is (-Os, soft float)."""
    src = build / "board_parts.c"
    obj = src.with_suffix(".o")
    lines = ['#include "imucal/board.h"', '#include "imucal/can.h"', "#define B ((imucal_board_t *)0)"]
    lines += [f"char imucal_part_{i}[{expr}];" for i, (_, expr) in enumerate(table)]
    src.write_text("\n".join(lines) + "\n")
    run(["arm-none-eabi-gcc", "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=soft", "-Os", "-std=c99",
         "-fno-common", "-I", str(ROOT / "include"), "-c", str(src), "-o", str(obj)])
    got = {}
    for line in run(["arm-none-eabi-nm", "-S", str(obj)]).splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[3].startswith("imucal_part_"):
            got[int(parts[3].removeprefix("imucal_part_"))] = int(parts[1], 16)
    return [(title, got[i]) for i, (title, _) in enumerate(table)]


def bench(elf: Path, timeout_s: float = 120.0) -> dict[str, tuple[int, int]]:
    out_file = elf.with_suffix(".out")
    out_file.unlink(missing_ok=True)
    proc = subprocess.Popen(["qemu-system-arm", "-M", "mps2-an386", "-display", "none",
                             "-monitor", "none", "-icount", "shift=0", "-kernel", str(elf),
                             "-serial", f"file:{out_file}"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if out_file.exists() and "done" in out_file.read_text():
                break
            time.sleep(0.2)
        else:
            sys.exit(f"{elf.name}: no 'done' within {timeout_s} s")
    finally:
        proc.kill()
        proc.wait()
    res = {}
    for line in out_file.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3:
            res[parts[0]] = (int(parts[1]), int(parts[2]))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", type=Path, default=ROOT / "build")
    args = ap.parse_args()
    run(["cmake", "-S", str(ROOT), "-B", str(args.build), "-DIMUCAL_ARM=ON"])
    for target in ("mps2_an386", "netduinoplus2"):
        run(["cmake", "--build", str(args.build), "--target", target, "-j", "2"])
    arm = args.build / "mps2-an386"
    print("## Code size, Cortex-M4, arm-none-eabi-gcc -Os (bytes)\n")
    print("| module | text | data | bss |\n|---|---|---|---|")
    tot = [0, 0, 0]
    objects = sizes(args.build)
    for m, t, d, b in objects:
        print(f"| {m} | {t} | {d} | {b} |")
        tot = [tot[0] + t, tot[1] + d, tot[2] + b]
    print(f"| **core total** | **{tot[0]}** | {tot[1]} | {tot[2]} |")
    t, d, b = image_size(arm / "imucal_mps2.elf")
    origin = text_by_origin(arm / "imucal_mps2.map")
    lib = sum(group(origin, "libgcc").values()) + sum(group(origin, "libc").values())
    print(f"| whole image (core + port + libgcc/libc, --gc-sections) | {t} | {d} | {b} |")
    print(f"| of which libgcc soft-double + libc | {lib} | | |\n")
    print_images(args.build, objects)
    try:
        st = measure(arm)
    except StackError as exc:
        sys.exit(f"stack: {exc}")
    print("## Stack, imucal_mps2 (-fstack-usage -fcallgraph-info=su, firmware/tools/stack.py)\n")
    print("| frame | bytes |\n|---|---|")
    for key in ("main", "isr"):
        part = st[key]
        assert isinstance(part, dict)
        print(" → ".join(f"{n} {b}" for n, b in part["chain"]).join(("| ", f" | {part['bytes']} |")))
    print(f"| **worst case** (main chain + interrupt + exception frame) | **{st['total']}** |\n")
    print("| deepest chain below the board's entry point | bytes |\n|---|---|")
    entries = st["entries"]
    assert isinstance(entries, dict)
    for part in entries.values():
        print(" → ".join(f"{n} {b}" for n, b in part["chain"]).join(("| ", f" | {part['bytes']} |")))
    print()
    for name, elf in (("soft float (-mfloat-abi=soft)", "imucal_bench.elf"),
                      ("M4F FPU (-mfloat-abi=hard -mfpu=fpv4-sp-d16)", "imucal_bench_fpu.elf")):
        r = bench(arm / elf)
        calib = r["calib_400000_insns"][0] * INSNS_PER_TICK
        print(f"## Instructions, {name} (qemu -icount shift=0; calibration loop: {calib} "
              "counted for 400000)\n")
        print("| operation | instructions per call |\n|---|---|")
        for key in ("update_f64", "update_f64_decay", "update_f64_gated_out", "update_f32",
                    "update_f32_decay", "fit_weighted", "fit_ols", "fit_hinge",
                    "sample_compensate_encode", "uds_read_identity_framed", "security_key_hmac"):
            ticks, n = r[key]
            print(f"| {key} | {ticks * INSNS_PER_TICK / n:,.1f} |")
        print()
    print("## RAM (bytes, sizeof on the target)\n")
    print("| object | bytes |\n|---|---|")
    for key in ("sizeof_state_2_sensors", "sizeof_board", "sizeof_rx", "sizeof_comp",
                "sizeof_uds"):
        print(f"| {key.removeprefix('sizeof_')} | {r[key][0]} |")
    parts = board_parts(args.build)
    if parts[-1][1] != r["sizeof_board"][0]:
        sys.exit(f"sizeof(imucal_board_t): {parts[-1][1]} compiled here, {r['sizeof_board'][0]} in bench")
    print("\n## imucal_board_t by part (bytes, sizeof on the M4)\n")
    print("| part | bytes |\n|---|---|")
    for title, n in parts:
        print(f"| {title} | {n} |")
    print(f"| the rest (config pointers, counters, stream and request state, padding) | "
          f"{parts[-1][1] - sum(n for _, n in parts[:-1])} |")
    print("\n| besides the board | bytes |\n|---|---|")
    for title, n in board_parts(args.build, PORT_OBJECTS):
        print(f"| {title} | {n} |")


if __name__ == "__main__":
    main()
