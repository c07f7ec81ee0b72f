"""Worst-case stack of the mps2-an386 image from GCC's own call graph.

    python3 firmware/tools/stack.py [--build firmware/build/mps2-an386]

The port compiles every file with ``-fstack-usage -fcallgraph-info=su``: each
object has a ``.ci`` file (VCG) with one node per function carrying its frame
in bytes, and one edge per direct call. This script joins them over the files,
keeps the functions the linked image holds (``arm-none-eabi-nm``), takes the
frames of libgcc/libc functions (which have no ``.ci``) from their prologues
in ``arm-none-eabi-objdump -d`` (push, vpush, sub sp), and resolves the
indirect calls GCC marks ``__indirect_call`` through INDIRECT below: the
member called at that source line, and the functions a table or the port
stores in it. The script fails rather than guess: an indirect call through a
member not in INDIRECT, a function with no caller that is neither an entry
nor a listed target (a new table row nobody listed), recursion, or a frame
GCC calls dynamic.

Worst case = the deepest chain from Reset_Handler + the deepest interrupt
handler + its exception frame (8 words, + 4 bytes of realignment; the port's
handlers share one priority, so they do not nest; soft float: no FP context).
Prints both chains and the total; ``--json`` for bench/firmware.py.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENTRY = "Reset_Handler"
ISRS = ("SysTick_Handler", "Uart_IRQHandler", "Default_Handler")
EXCEPTION_FRAME = 32 + 4  # R0-R3, R12, LR, PC, xPSR, + alignment padding
IMAGE_DIRS = ("imucal_core_m4.dir", "imucal_mps2.dir")  # (qemu-board objects are in the latter)

# member called -> the functions stored in it in the mps2-an386 image (a
# member whose pointer the image never sets is listed with no targets).
INDIRECT: dict[str, tuple[str, ...]] = {
    # imucal_hal_t (main.c's hal)
    "uart_tx": ("hal_uart_tx",), "flash_read": ("hal_flash_read",),
    "flash_erase": ("hal_flash_erase",), "flash_program": ("hal_flash_program",),
    "now_us": ("hal_now",), "sensor_read": ("hal_sensor_read",), "reset": ("hal_reset",),
    "random": ("hal_random",), "kick": (),
    # qemu_port_t (ports/qemu-board, filled in main.c; its flash is NULL: the RAM flash)
    "link_tx": ("link_tx",), "feed_tx": ("feed_tx",), "clock_us": ("mps2_now_us",),
    "clock_ticks": ("mps2_ticks",), "restart": ("reset",), "nvm_read": (), "nvm_erase": (), "nvm_program": (),
    # imucal_frame_write's put
    "put": ("uart_put", "feed_put"),
    # imucal_board_config_t links: the UART image sets neither
    "uds_out": (), "sample_out": (),
    # imucal_uds_config_t hooks and tables (board.c, board_dids.c, board_mem.c, board_stream.c)
    "send": ("uds_send",), "relocked": ("uds_relocked",),
    "reset_requested": ("uds_reset_requested",),
    "read": ("did_identity", "did_active_session", "did_serial", "did_nvm_status", "did_slot_a",
             "did_slot_b", "did_active", "did_field_state", "did_rate_read"),
    "write": ("did_stage_write", "did_rate_write"),
    "run": ("imucal_bd_rt_stream", "rt_commit", "rt_verify", "rt_stage", "rt_check_memory"),
    "handle": ("svc_session", "svc_reset", "svc_read_did", "svc_security", "svc_write_did",
               "svc_routine", "svc_tester_present", "svc_read_memory", "svc_write_memory"),
    # imucal_nvm_commit's progress
    "progress": ("commit_progress", "field_progress"),
}


class StackError(Exception):
    """The call graph cannot be bounded as it stands (see the module docstring)."""


@dataclass
class Func:
    name: str
    frame: int = 0
    known: bool = False  # frame from a .su / .ci node (else from the prologue)
    calls: set[str] = field(default_factory=set)
    sites: list[str] = field(default_factory=list)  # indirect call sites, "file:line:col"


_NODE = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
_EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"(?: label: "([^"]*)")?')


def _short(title: str) -> str:
    return title.rsplit(":", 1)[-1] if ":" in title else title


def read_ci(files: list[Path]) -> dict[str, Func]:
    """Functions by name (statics are unique in this image; checked)."""
    funcs: dict[str, Func] = {}
    for ci in files:
        for line in ci.read_text().splitlines():
            m = _NODE.match(line)
            if m and " bytes (" in m.group(2):
                name = _short(m.group(1))
                frame_m = re.search(r"\\n(\d+) bytes \(([a-z,]+)\)", m.group(2))
                assert frame_m is not None
                if frame_m.group(2) != "static":
                    raise StackError(f"{name}: {frame_m.group(2)} stack frame")
                f = funcs.setdefault(name, Func(name))
                if f.known and f.frame != int(frame_m.group(1)):
                    raise StackError(f"two definitions of {name}")
                f.frame, f.known = int(frame_m.group(1)), True
                continue
            m = _EDGE.match(line)
            if m:
                src, dst = _short(m.group(1)), _short(m.group(2))
                f = funcs.setdefault(src, Func(src))
                if dst == "__indirect_call":
                    f.sites.append(m.group(3) or "?")
                else:
                    f.calls.add(dst)
    return funcs


def member_at(site: str) -> str:
    """The member (or function-pointer parameter) called at file:line:col."""
    path, line, col = site.rsplit(":", 2)
    text = Path(path).read_text().splitlines()[int(line) - 1][int(col) - 1:]
    m = re.match(r"[\w>.\-\s]*?(\w+)\s*\(", text)
    if not m:
        raise StackError(f"cannot read the call at {site}")
    return m.group(1)


def image_symbols(elf: Path) -> dict[str, int]:
    """Code symbols of the image and their addresses (aliases share one)."""
    out = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True,
                         check=True).stdout
    return {p[2]: int(p[0], 16) & ~1 for p in (ln.split() for ln in out.splitlines())
            if len(p) == 3 and p[1] in "tTwW"}


def prologues(elf: Path) -> dict[str, Func]:
    """Frame and direct calls of every function from the disassembly (for libgcc/libc)."""
    out = subprocess.run(["arm-none-eabi-objdump", "-d", "--no-show-raw-insn", str(elf)],
                         capture_output=True, text=True, check=True).stdout
    funcs: dict[str, Func] = {}
    cur: Func | None = None
    n_insn = 0
    for line in out.splitlines():
        m = re.match(r"^[0-9a-f]+ <([^>]+)>:$", line)
        if m:
            cur, n_insn = funcs.setdefault(m.group(1), Func(m.group(1))), 0
            continue
        if cur is None or "\t" not in line:
            continue
        n_insn += 1
        insn = line.split("\t", 1)[1].strip()
        if n_insn <= 12:
            if (m := re.match(r"(?:push|stmdb\s+sp!,)\s*\{([^}]*)\}", insn)):
                cur.frame += 4 * sum(_regs(r) for r in m.group(1).split(","))
            elif (m := re.match(r"vpush\s*\{([^}]*)\}", insn)):
                cur.frame += 8 * sum(_regs(r) for r in m.group(1).split(","))
            elif (m := re.match(r"sub(?:\.w)?\s+sp,\s*(?:sp,\s*)?#(\d+)", insn)):
                cur.frame += int(m.group(1))
        if (m := re.match(r"(?:bl|b\.w|b)\s+[0-9a-f]+ <([^>+]+)>", insn)):
            if m.group(1) != cur.name:
                cur.calls.add(m.group(1))
    return funcs


def _regs(spec: str) -> int:
    spec = spec.strip()
    if "-" in spec:
        lo, hi = (int(re.sub(r"\D", "", s)) for s in spec.split("-"))
        return hi - lo + 1
    return 1


def graph(build: Path, indirect: dict[str, tuple[str, ...]] | None = None) -> dict[str, Func]:
    """The image's call graph, indirect calls resolved through ``indirect`` (INDIRECT)."""
    indirect = INDIRECT if indirect is None else indirect
    elf = build / "imucal_mps2.elf"
    cis = [p for d in IMAGE_DIRS for p in (build / "CMakeFiles" / d).rglob("*.ci")]
    if not elf.exists() or not cis:
        raise StackError(f"no imucal_mps2.elf or .ci files under {build} (build the port first)")
    present = image_symbols(elf)
    funcs = {n: f for n, f in read_ci(cis).items() if n in present}
    asm = prologues(elf)
    by_addr: dict[int, list[str]] = {}
    for name, addr in present.items():
        by_addr.setdefault(addr, []).append(name)
    for name in list(asm):  # objdump labels one name per address: add the aliases
        for alias in by_addr.get(present.get(name, -1), []):
            asm.setdefault(alias, asm[name])
    for f in funcs.values():
        for site in f.sites:
            member = member_at(site)
            if member not in indirect:
                raise StackError(f"{f.name} calls through '{member}' at {site}: not in INDIRECT")
            f.calls.update(indirect[member])
    # libgcc / libc, and anything else without a .ci node: from the disassembly
    todo = [c for f in funcs.values() for c in f.calls]
    while todo:
        name = todo.pop()
        if name in funcs:
            continue
        if name not in asm:
            raise StackError(f"{name} is called but not in the image")
        funcs[name] = asm[name]
        todo.extend(asm[name].calls)
    for f in funcs.values():
        missing = [c for c in f.calls if c not in funcs]
        if missing:
            raise StackError(f"{f.name} calls {missing}, not in the image")
    called = {c for f in funcs.values() for c in f.calls}
    targets = {t for ts in indirect.values() for t in ts}
    for name, f in funcs.items():
        if f.known and name not in called and name not in targets and name not in (ENTRY, *ISRS):
            raise StackError(f"{name} has no caller: an entry or an indirect target not in INDIRECT")
    return funcs


def deepest(funcs: dict[str, Func], root: str) -> tuple[int, list[str]]:
    """The largest sum of frames on a call chain from root, and that chain."""
    memo: dict[str, tuple[int, list[str]]] = {}
    on_path: list[str] = []

    def walk(name: str) -> tuple[int, list[str]]:
        if name in memo:
            return memo[name]
        if name in on_path:
            raise StackError("recursion: " + " -> ".join(on_path[on_path.index(name):] + [name]))
        on_path.append(name)
        f = funcs[name]
        best: tuple[int, list[str]] = (0, [])
        for c in sorted(f.calls):
            best = max(best, walk(c), key=lambda x: x[0])
        on_path.pop()
        memo[name] = (f.frame + best[0], [name, *best[1]])
        return memo[name]

    return walk(root)


# The core's entry points a port calls: their deepest chains (below the
# port's own frames) say what each path needs, whichever one is the worst.
BOARD_ENTRIES = ("imucal_board_init", "imucal_board_rx", "imucal_board_poll")


def measure(build: Path) -> dict[str, object]:
    """Both chains and the worst case (see the module docstring), and the deepest chain
    below each of BOARD_ENTRIES."""
    funcs = graph(build)
    main_bytes, main_chain = deepest(funcs, ENTRY)
    isr = max((deepest(funcs, n) for n in ISRS if n in funcs), key=lambda x: x[0])
    entries = {}
    for name in BOARD_ENTRIES:
        if name in funcs:
            n_bytes, chain = deepest(funcs, name)
            entries[name] = {"bytes": n_bytes, "chain": [(n, funcs[n].frame) for n in chain]}
    return {
        "main": {"bytes": main_bytes, "chain": [(n, funcs[n].frame) for n in main_chain]},
        "isr": {"bytes": isr[0] + EXCEPTION_FRAME,
                "chain": [(n, funcs[n].frame) for n in isr[1]]},
        "total": main_bytes + isr[0] + EXCEPTION_FRAME,
        "entries": entries,
        "from_prologue": sorted(n for n, f in funcs.items() if not f.known),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", type=Path, default=ROOT / "build" / "mps2-an386")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        res = measure(args.build)
    except StackError as exc:
        sys.exit(f"stack: {exc}")
    if args.json:
        print(json.dumps(res))
        return 0
    for key, title in (("main", "deepest chain from " + ENTRY),
                       ("isr", f"deepest interrupt (+{EXCEPTION_FRAME} B exception frame)")):
        part = res[key]
        assert isinstance(part, dict)
        print(f"{title}: {part['bytes']} B")
        for name, frame in part["chain"]:
            print(f"  {frame:5d}  {name}")
    print(f"worst case: {res['total']} B")
    return 0


if __name__ == "__main__":
    sys.exit(main())
