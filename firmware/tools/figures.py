"""Measure the firmware's figures on Cortex-M4: code size by module, RAM, instructions.

    python3 firmware/tools/figures.py [--build firmware/build]

Builds the mps2-an386 images with the project's CMake, reads code size from
arm-none-eabi-size (the core's objects at -Os, and the linked image), and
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
           "board_dids", "board_mem", "board_stream", "board_field", "selftest", "isotp", "can",
           "uart_link"]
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


def libgcc_text(map_file: Path) -> int:
    """Bytes of .text the image takes from libgcc (soft double) and libc (memcpy & co)."""
    total = 0
    pat = re.compile(r"^\s+\.text\S*\s+0x[0-9a-f]+\s+0x([0-9a-f]+)\s+\S*(libgcc|libc_nano|libc)\.a")
    text = map_file.read_text().split("Linker script and memory map", 1)[1]
    for line in text.splitlines():
        m = pat.match(line)
        if m:
            total += int(m.group(1), 16)
    return total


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
    run(["cmake", "--build", str(args.build), "--target", "mps2_an386", "-j", "2"])
    arm = args.build / "mps2-an386"
    print("## Code size, Cortex-M4, arm-none-eabi-gcc -Os (bytes)\n")
    print("| module | text | data | bss |\n|---|---|---|---|")
    tot = [0, 0, 0]
    for m, t, d, b in sizes(args.build):
        print(f"| {m} | {t} | {d} | {b} |")
        tot = [tot[0] + t, tot[1] + d, tot[2] + b]
    print(f"| **core total** | **{tot[0]}** | {tot[1]} | {tot[2]} |")
    t, d, b = image_size(arm / "imucal_mps2.elf")
    lib = libgcc_text(arm / "imucal_mps2.map")
    print(f"| whole image (core + port + libgcc/libc, --gc-sections) | {t} | {d} | {b} |")
    print(f"| of which libgcc soft-double + libc | {lib} | | |\n")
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
    for key in ("sizeof_state_2_sensors", "sizeof_board", "sizeof_rx", "sizeof_uart_link",
                "sizeof_comp", "sizeof_uds"):
        print(f"| {key.removeprefix('sizeof_')} | {r[key][0]} |")


if __name__ == "__main__":
    main()
