"""firmware/tools/stack.py, the worst-case stack figure of the M4 image.

On the real mps2-an386 build: the call graph is complete (every indirect call
and every function reached only through a pointer is in its table), the chain
it reports is a chain of real calls whose frames are what GCC wrote in the
``.su`` files, and it refuses a table that misses a pointer. On small graphs:
it picks the deepest chain and refuses recursion. The worst case stays within
issue 21's goal (1 KiB), and figures.py's reading of the link map accounts for
every byte of the image's text.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

from .qemu import build_image

ROOT = Path(__file__).resolve().parents[2]


def _load(name: str, file: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, ROOT / "firmware/tools" / file)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look the module up
    spec.loader.exec_module(mod)
    return mod


stack = _load("imucal_stack", "stack.py")
sys.modules.setdefault("stack", stack)  # figures.py imports it by that name
figures = _load("imucal_figures", "figures.py")


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_image(tmp_path_factory.mktemp("imucal-arm-stack")).parent


def su_frames(build: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in stack.IMAGE_DIRS:
        for su in (build / "CMakeFiles" / d).rglob("*.su"):
            for line in su.read_text().splitlines():
                where, size, _kind = line.split("\t")
                out[where.rsplit(":", 1)[1]] = int(size)
    return out


def test_worst_chain_is_real_calls_with_gcc_frames(build: Path) -> None:
    funcs = stack.graph(build)
    res = stack.measure(build)
    su = su_frames(build)
    main = res["main"]
    chain = [name for name, _ in main["chain"]]
    assert chain[0] == stack.ENTRY
    for caller, callee in zip(chain, chain[1:], strict=False):
        assert callee in funcs[caller].calls, (caller, callee)
    for name, frame in main["chain"]:
        if funcs[name].known:
            assert su[name] == frame, name
    assert main["bytes"] == sum(frame for _, frame in main["chain"])
    assert res["total"] == main["bytes"] + res["isr"]["bytes"]
    assert res["isr"]["bytes"] >= stack.EXCEPTION_FRAME
    # the board's handlers are reached only through its tables, and they are
    for name in ("did_field_state", "rt_commit", "svc_read_memory", "commit_progress"):
        assert any(name in f.calls for f in funcs.values()), name


def test_a_pointer_missing_from_the_table_is_refused(build: Path) -> None:
    no_progress = {k: v for k, v in stack.INDIRECT.items() if k != "progress"}
    with pytest.raises(stack.StackError, match="'progress'"):
        stack.graph(build, no_progress)
    no_row = dict(stack.INDIRECT)
    no_row["read"] = tuple(t for t in stack.INDIRECT["read"] if t != "did_serial")
    with pytest.raises(stack.StackError, match="did_serial has no caller"):
        stack.graph(build, no_row)


def test_deepest_takes_the_largest_sum_and_refuses_recursion() -> None:
    F = stack.Func
    g = {"r": F("r", 8, True, {"a", "b"}), "a": F("a", 100, True, {"c"}),
         "b": F("b", 16, True, {"c", "d"}), "c": F("c", 40, True), "d": F("d", 200, True)}
    assert stack.deepest(g, "r") == (224, ["r", "b", "d"])
    g["c"].calls.add("r")
    with pytest.raises(stack.StackError, match="recursion"):
        stack.deepest(g, "r")


def test_the_worst_case_meets_the_goal_and_each_entry_chain_is_real(build: Path) -> None:
    """Issue 21: worst-case stack <= 1 KiB on the M4 image. A frame that grows back
    (a working array in the fit, a decoded state in the boot path) fails here."""
    funcs = stack.graph(build)
    res = stack.measure(build)
    assert res["total"] <= 1024, res["main"]["chain"]
    assert set(res["entries"]) == set(stack.BOARD_ENTRIES)
    for name, part in res["entries"].items():
        chain = [n for n, _ in part["chain"]]
        assert chain[0] == name
        for caller, callee in zip(chain, chain[1:], strict=False):
            assert callee in funcs[caller].calls, (caller, callee)
        assert part["bytes"] == sum(frame for _, frame in part["chain"])
        assert part["bytes"] <= res["main"]["bytes"]  # under the port's frames, never more


def test_the_link_map_accounts_for_all_of_the_image_text(build: Path) -> None:
    parts = figures.text_by_origin(build / "imucal_mps2.map")
    text, _data, _bss = figures.image_size(build / "imucal_mps2.elf")
    assert sum(parts.values()) == text
    core = figures.group(parts, "core")
    assert {"estimator", "board", "uds", "nvm"} <= set(core)
    assert "isotp" not in core and "can" not in core  # the UART image links no CAN
    assert figures.group(parts, "libgcc") and figures.group(parts, "port")
